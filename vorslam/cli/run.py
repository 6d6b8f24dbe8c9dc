"""``vorslam run LOG -o DIR``: SLAM over a whole log, writing the DESIGN section 5 files."""

from __future__ import annotations

import argparse
import sys
import time

from vorslam.cli.common import add_config_options, add_log_options, config_from_args, log_options
from vorslam.methods import USER_METHODS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run", help="run SLAM over a log and write trajectory, map and summary files",
        description="Run SLAM over LOG (CARMEN .clf/.log/.gfs.log[.gz], URG-04LX .dat, "
                    "ROS bag) and write trajectory.tum, pose_covariance.csv, features.csv, "
                    "associations.csv, local_maps.npz, cells.geojson, map.pgm/map.yaml, "
                    "config.toml and summary.json into DIR. Ctrl-C or SIGTERM stops the run "
                    "and still writes what was finished.")
    parser.add_argument("log", metavar="LOG", help="the laser log")
    parser.add_argument("-o", "--output", required=True, metavar="DIR",
                        help="folder for the result files (created if missing)")
    parser.add_argument("--method", choices=USER_METHODS,
                        help="association method (default: the configuration's, vorslam)")
    refine = parser.add_mutually_exclusive_group()
    refine.add_argument("--refine", dest="refine", action="store_true", default=None,
                        help="turn the ICP refinement of corner observations on")
    refine.add_argument("--no-refine", dest="refine", action="store_false",
                        help="turn the ICP refinement of corner observations off")
    parser.add_argument("--stop-after", type=int, metavar="N",
                        help="stop after the first N scans of the log")
    state = parser.add_argument_group("saved states")
    state.add_argument("--save", metavar="STATE",
                       help="write the whole filter and map state to STATE at the end "
                            "(a versioned .npz, written atomically)")
    continuing = state.add_mutually_exclusive_group()
    continuing.add_argument("--resume", metavar="STATE",
                            help="continue from STATE: skip the scans it processed, use its "
                                 "configuration; the outputs cover the whole log")
    continuing.add_argument("--localize", metavar="STATE",
                            help="localization only on the map of STATE: no new features, "
                                 "no local-map growth (the log must start where the mapping "
                                 "run started)")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    add_config_options(parser)
    add_log_options(parser)
    parser.set_defaults(func=run)


class ProgressLine:
    """A one-line progress display on stderr (scans/s, features), refreshed twice a second."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._last = 0.0

    def __call__(self, progress) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.5:
            return
        self._last = now
        rate = progress.scans / progress.elapsed_s if progress.elapsed_s > 0 else 0.0
        sys.stderr.write(f"\r  {progress.scans} scans  {rate:6.1f} scans/s  "
                         f"{progress.features} features  {progress.loops} loops"
                         + (f"  tracking lost {progress.tracking_losses}x"
                            if progress.tracking_losses else "") + "   ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run(args: argparse.Namespace) -> int:
    from vorslam.config import with_overrides
    from vorslam.errors import VorSLAMError
    from vorslam.runner import run_log

    if (args.resume or args.localize) and (args.config or args.set or args.method
                                           or args.refine is not None):
        raise VorSLAMError("--resume/--localize use the configuration saved in the state: "
                           "drop --config, --set, --method and --refine")
    config = config_from_args(args)
    overrides = {}
    if args.method:
        overrides["pipeline.method"] = args.method
    if args.refine is not None:
        overrides["refine.enabled"] = args.refine
    if overrides:
        config = with_overrides(config, overrides)
    if args.stop_after is not None and args.stop_after < 0:
        print("vorslam run: error: --stop-after must be >= 0", file=sys.stderr)
        return 2
    progress = ProgressLine(not args.quiet)
    try:
        result = run_log(args.log, args.output, config, log_options(args),
                         stop_after=args.stop_after, progress=progress, save=args.save,
                         resume=args.resume, localize=args.localize)
    finally:
        progress.close()
    summary = result.summary
    rtf = summary.get("real_time_factor")
    state = "interrupted after" if summary["interrupted"] else "processed"
    print(f"{state} {summary['scans']} scans, {summary['features']} features, "
          f"{summary['wall_time_s']:.1f} s"
          + (f" (real-time factor {rtf:.1f})" if rtf else ""))
    loops = summary.get("loops") or {}
    backend = summary.get("backend") or {}
    if loops.get("events"):
        print(f"{loops['events']} loop closures")
    if backend.get("kind") == "graph":
        print("trajectory.tum: the factor graph's final answer; trajectory_online.tum: "
              "the estimate at each scan")
    losses = summary.get("tracking_losses") or []
    if losses:
        where = ", ".join(f"scan {loss['step']} ({loss['reason']})" for loss in losses[:5])
        more = f" and {len(losses) - 5} more" if len(losses) > 5 else ""
        print(f"tracking lost {len(losses)} time(s): {where}{more} (summary.json, "
              "tracking_losses)")
    bad = (summary.get("log_stats") or {}).get("bad_lines", 0)
    if bad:
        print(f"--lenient: {bad} bad lines skipped (each with its line in summary.json, "
              "log_stats)")
    print(f"results in {result.out_dir}/")
    if args.save:
        print(f"state saved to {args.save}")
    return 130 if summary["interrupted"] else 0
