"""Before/after speed of the SLAM step: two source trees timed on the same logs, interleaved.

Each tree runs ``vorslam bench LOG --json`` (the whole pipeline in memory, no result files)
in a fresh process, ``--repeat`` times, the two trees alternating (or, with
``--parallel``, side by side on the two cores) so that a change in the machine's load hits
both alike; every timing is on the process's CPU time (the stage
timers' clock is switched to it in both trees). Per stage the script prints the median
over the repeats of the stage's cost per scan (its total over the scans processed, in ms;
``predict`` includes ``odometry``, ``association`` includes ``shape_check``), the
process's CPU time per scan and the real-time factor on CPU time (log duration / process
CPU time, one core: BLAS and kiss-icp single-threaded), with the ratio before / after,
and the load average (1 min) at the start and the end.

Usage::

    git worktree add /tmp/before <commit>          # or: git archive <commit> | tar -x -C DIR
    python examples/bench_speed.py --before /tmp/before --log intel.log.gz --stop-after 2000
    python examples/bench_speed.py --before /tmp/before --log a.clf --log b.clf.gz --repeat 3
    python examples/bench_speed.py --before /tmp/before --log a.clf --loop-split  # + loop parts
    vorslam run intel.log.gz -o run --stop-after 7000 --save s7000.npz   # a late window:
    python examples/bench_speed.py --before /tmp/before --log intel.log.gz \\
        --resume s7000.npz --stop-after 8000
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


LOOP_PARTS = (
    # (label, module, attribute): the parts of the loop stage --loop-split times.
    ("loops.candidates", "vorslam.loops.closer", "LoopCloser._candidates"),
    ("loops.submap", "vorslam.loops.closer", "LoopCloser._submap"),
    ("loops.submap", "vorslam.loops.closer", "LoopCloser._cached_submap"),
    ("loops.field", "vorslam.loops.closer", "LikelihoodField"),
    ("loops.search", "vorslam.loops.closer", "correlative_search"),
    ("loops.icp", "vorslam.loops.closer", "match_target"),
)
"""What ``--loop-split`` times inside the loop stage (``loops.icp`` also holds the
keyframe-to-keyframe registrations; a name a tree lacks is left out, and a tree calls
only one of the two submap builders from its registration)."""


def time_loop_parts(totals: dict[str, float]) -> None:
    """Wrap the :data:`LOOP_PARTS` of the tree being timed so that their CPU time adds up
    in ``totals`` (s); only the closer's module bindings are wrapped."""
    import importlib
    import time

    for label, module_name, attribute in LOOP_PARTS:
        owner = importlib.import_module(module_name)
        *path, name = attribute.split(".")
        for part in path:
            owner = getattr(owner, part, None)
        if owner is None or not hasattr(owner, name):
            continue
        original = getattr(owner, name)

        def timed(*args, _original=original, _label=label, **kwargs):
            started = time.process_time()
            try:
                return _original(*args, **kwargs)
            finally:
                totals[_label] = totals.get(_label, 0.0) + time.process_time() - started

        setattr(owner, name, timed)
        totals.setdefault(label, 0.0)


def child(log: str, stop_after: int | None, resume: str | None, overrides: list[str],
          loop_split: bool = False) -> None:
    """The timed run, in a fresh process whose ``vorslam`` is the tree being timed: the
    pipeline over ``log`` (from a saved state with ``resume``: the scans after it), every
    clock on the process's CPU time; prints the result as JSON (with ``loop_split``, the
    parts of the loop stage as extra stages)."""
    import time

    # Every timer of the run on the process's CPU time, in both trees alike (an older tree
    # times its stages on the wall clock, which a loaded machine inflates).
    time.perf_counter = time.process_time
    if loop_split:
        import contextlib
        import io

        parts: dict[str, float] = {}
        time_loop_parts(parts)
        captured = io.StringIO()
        with contextlib.redirect_stdout(captured):
            child(log, stop_after, resume, overrides)
        text = captured.getvalue()
        result = json.loads(text[text.index("{"):])
        result["stages"].update({label: {"total_s": total} for label, total in parts.items()})
        print(json.dumps(result))
        return
    if resume is None:
        from vorslam.cli.main import main

        main(["bench", log, "--json",
              *(["--stop-after", str(stop_after)] if stop_after is not None else []),
              *(item for kv in overrides for item in ("--set", kv))])
        return
    from vorslam.config import config_from_toml
    from vorslam.io.logs import open_log
    from vorslam.io.options import LogOptions
    from vorslam.runner import make_slam
    from vorslam.state import load_state
    from vorslam.threads import single_threaded_blas

    saved = load_state(resume)
    slam = make_slam(config_from_toml(saved.config_toml, resume), simulated=False)
    slam.load_state_dict(saved.slam)
    scans = []
    for scan in open_log(log, LogOptions()):
        if stop_after is not None and scan.index >= stop_after:
            break
        if scan.index > slam.last_index:
            scans.append(scan)
    with single_threaded_blas():
        started = time.process_time()
        for scan in scans:
            slam.step(scan)
        cpu = time.process_time() - started
    duration = scans[-1].timestamp - scans[0].timestamp if scans else 0.0
    print(json.dumps({"scans": len(scans), "cpu_s": cpu, "log_duration_s": duration,
                      "features": slam.num_features,
                      "real_time_factor_cpu": duration / cpu if cpu > 0 else float("nan"),
                      "stages": {**slam.timer.summary(), "step": {"total_s": cpu}}}))


def start(tree: Path, log: Path, stop_after: int | None, resume: Path | None,
          overrides: list[str], loop_split: bool = False) -> subprocess.Popen:
    """Start one timed run of the source tree ``tree`` in a fresh process (:func:`child`)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": "1",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    command = [sys.executable, str(Path(__file__).resolve()), "--child", "--log", str(log)]
    command += ["--stop-after", str(stop_after)] if stop_after is not None else []
    command += ["--resume", str(resume)] if resume is not None else []
    command += [item for kv in overrides for item in ("--set", kv)]
    command += ["--loop-split"] if loop_split else []
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=tree)


def finish(tree: Path, process: subprocess.Popen) -> dict:
    """Wait for a run started by :func:`start`; its result."""
    out, err = process.communicate()
    if process.returncode != 0:
        raise SystemExit(f"{tree}: the timed run failed ({process.returncode}):\n{err}")
    return json.loads(out[out.index("{"):])


def load() -> float:
    """The 1-minute load average (nan where the system has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def table(log: Path, runs: dict[str, list[dict]]) -> str:
    """The markdown table of one log: per stage, the medians before and after, the ratio."""
    before, after = runs["before"], runs["after"]
    stages = [s for s in after[0]["stages"] if s != "step"]
    scans = after[0]["scans"]

    def per_scan(results: list[dict], stage: str) -> float:
        return float(np.median([1e3 * r["stages"].get(stage, {}).get("total_s", 0.0)
                                / max(r["scans"], 1) for r in results]))

    lines = [f"#### {log.name}: {scans} scans, {after[0]['log_duration_s']:.0f} s of log, "
             f"{after[0]['features']} features (median of {len(after)} runs each)", "",
             "| stage | before ms/scan | after ms/scan | before / after |",
             "|---|---:|---:|---:|"]
    for stage in [*stages, "step"]:
        b, a = per_scan(before, stage), per_scan(after, stage)
        ratio = b / a if a > 0 else float("nan")
        lines.append(f"| {stage} | {b:.2f} | {a:.2f} | {ratio:.2f} |")
    cpu_b = float(np.median([1e3 * r["cpu_s"] / r["scans"] for r in before]))
    cpu_a = float(np.median([1e3 * r["cpu_s"] / r["scans"] for r in after]))
    rtf_b = float(np.median([r["real_time_factor_cpu"] for r in before]))
    rtf_a = float(np.median([r["real_time_factor_cpu"] for r in after]))
    lines += [f"| **process CPU** | {cpu_b:.2f} | {cpu_a:.2f} | {cpu_b / cpu_a:.2f} |",
              f"| **real-time factor (CPU)** | {rtf_b:.1f}× | {rtf_a:.1f}× | "
              f"{rtf_a / rtf_b:.2f} |"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--after", type=Path, default=REPO,
                        help="the source tree to compare (default: this one)")
    parser.add_argument("--log", type=Path, action="append", required=True,
                        help="a log to time (repeatable)")
    parser.add_argument("--stop-after", type=int, metavar="N", help="only the first N scans")
    parser.add_argument("--repeat", type=int, default=3, help="runs per tree and log (3)")
    parser.add_argument("--resume", type=Path, metavar="STATE",
                        help="time the scans after a state saved by 'vorslam run --save' "
                             "(a late window of a long log; its configuration is used)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="configuration override passed to every run (not with --resume)")
    parser.add_argument("--parallel", action="store_true",
                        help="run the two trees at the same time (one core each), so that "
                             "the machine's other load hits both alike")
    parser.add_argument("--loop-split", action="store_true",
                        help="also time the parts of the loop stage (candidates, submap, "
                             "likelihood field, correlative search, ICP) in both trees")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--before", type=Path, help="the baseline source tree (required)")
    args = parser.parse_args(argv)
    if args.child:
        child(str(args.log[0]), args.stop_after, None if args.resume is None
              else str(args.resume), args.set, args.loop_split)
        return 0
    if args.before is None:
        parser.error("--before is required")
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    for name, tree in trees.items():
        if not (tree / "vorslam" / "__init__.py").is_file():
            print(f"--{name} {tree}: not a VorSLAM source tree", file=sys.stderr)
            return 1
    print(f"load average at start: {load():.2f} (on {os.cpu_count()} cores)")
    out = []
    for log in args.log:
        runs: dict[str, list[dict]] = {"before": [], "after": []}
        for r in range(args.repeat):
            order = ("before", "after") if r % 2 == 0 else ("after", "before")
            if args.parallel:
                # Both at once, one per core: whatever else loads the machine loads both.
                started = {name: start(trees[name], log, args.stop_after, args.resume,
                                       args.set, args.loop_split) for name in order}
                done = {name: finish(trees[name], started[name]) for name in order}
            else:
                done = {name: finish(trees[name], start(trees[name], log, args.stop_after,
                                                        args.resume, args.set,
                                                        args.loop_split))
                        for name in order}
            for name in order:
                result = done[name]
                runs[name].append(result)
                print(f"{log.name} {name} #{r + 1}: CPU {result['cpu_s']:.1f} s, "
                      f"RTF {result['real_time_factor_cpu']:.1f} (load {load():.2f})",
                      file=sys.stderr, flush=True)
        out.append(table(log, runs))
    print("\n\n".join(out))
    print(f"\nload average at the end: {load():.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
