"""``vorslam bench LOG``: per-stage timings (median, p95) and the real-time factor."""

from __future__ import annotations

import argparse
import json

from vorslam.cli.common import add_config_options, add_log_options, config_from_args, log_options
from vorslam.methods import USER_METHODS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench", help="time the pipeline per stage on a log (median, p95, real-time factor)",
        description="Run the pipeline over LOG in memory (no result files) and print per-stage "
                    "timings and the real-time factor; --stage times one stage alone.")
    parser.add_argument("log", metavar="LOG", help="the laser log")
    parser.add_argument("--stage", metavar="NAME",
                        help="time one stage alone: read, segmentation")
    parser.add_argument("--method", choices=USER_METHODS,
                        help="association method of the full pipeline")
    parser.add_argument("--stop-after", type=int, metavar="N", help="only the first N scans")
    parser.add_argument("--window", type=int, metavar="N",
                        help="also print every stage's total per N scans (does a stage grow "
                             "with the map?)")
    parser.add_argument("--repeat", type=int, default=3, metavar="R",
                        help="--stage: passes over the scans (median per scan; default 3)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    add_config_options(parser)
    add_log_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vorslam.bench import STANDALONE_STAGES, bench_pipeline, bench_stage
    from vorslam.config import with_overrides
    from vorslam.errors import VorSLAMError

    config = config_from_args(args)
    if args.method:
        config = with_overrides(config, {"pipeline.method": args.method})
    if args.stage:
        if args.stage not in STANDALONE_STAGES:
            raise VorSLAMError(f"unknown stage {args.stage!r}; stages that run alone: "
                               + ", ".join(STANDALONE_STAGES))
        result = bench_stage(args.log, args.stage, config, log_options(args), args.stop_after,
                             max(args.repeat, 1))
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            beams = f" ({result['beams']} beams)" if "beams" in result else ""
            print(f"{args.stage}: median {result['median_ms']:.3f} ms, p95 "
                  f"{result['p95_ms']:.3f} ms per scan over {result['scans']} scans{beams}")
        return 0
    result = bench_pipeline(args.log, config, log_options(args), args.stop_after, args.window)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{result['scans']} scans, {result['features']} features, wall {result['wall_s']:.2f} s, "
          f"log {result['log_duration_s']:.1f} s, real-time factor "
          f"{result['real_time_factor']:.1f} (CPU {result['cpu_s']:.2f} s: "
          f"{result['real_time_factor_cpu']:.1f} on the process's CPU time, all threads)")
    print(f"{'stage':16s} {'calls':>7s} {'median ms':>10s} {'p95 ms':>9s} {'total s':>8s}")
    for stage, s in result["stages"].items():
        print(f"{stage:16s} {s['calls']:7d} {s['median_ms']:10.3f} {s['p95_ms']:9.3f} "
              f"{s['total_s']:8.2f}")
    if args.window:
        names = [n for n in result["stages"] if n not in ("read", "step")]
        print(f"\nper {args.window} scans, ms per scan:")
        print(f"{'scans':>11s} {'feat':>5s} {'cpu':>6s} " + " ".join(f"{n[:9]:>9s}" for n in names))
        for w in result["windows"]:
            per = 1e3 / max(w["scans"], 1)
            print(f"{w['first_scan']:5d}-{w['first_scan'] + w['scans']:<5d} {w['features']:5d} "
                  f"{w['cpu_s'] * per:6.2f} "
                  + " ".join(f"{w['stages_s'].get(n, 0.0) * per:9.2f}" for n in names))
    return 0
