"""Long-log memory benchmark: the Intel log driven N times in a row.

The streaming claim: a run's memory does not grow with the log's length except for the
map (features and their local maps). This script concatenates the Intel log
(``intel-910scans-odom.clf``, 910 FLASER scans) ``N`` times into a temporary log — the
timestamps shifted so they keep increasing, the odometry continued (each repetition is
moved rigidly so that it starts where the previous one ended) — runs ``vorslam run`` on it
in a fresh process per size, and prints a markdown table of the peak resident memory
(``summary.json``'s ``peak_memory_mb``, ``getrusage`` of the run's own process), the
map's size and the wall time, and the memory growth between the smallest and the largest
size.

Usage::

    python examples/bench_long_log.py                      # --repeat 5 20, method nn
    python examples/bench_long_log.py --repeat 5 10
    python examples/bench_long_log.py --repeat 5 10 --vorslam-repeat 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vorslam.geometry import compose, inverse

REPO = Path(__file__).resolve().parents[1]
DEFAULT_LOG = (Path(os.environ.get("VORSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
               / "intel" / "intel-910scans-odom.clf")
FLASER_TRAILER = 9  # x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp


def _flaser_lines(path: Path) -> list[list[str]]:
    """The token lists of the FLASER lines of ``path`` (other lines are not needed: the
    Intel log holds only FLASER scans and comments)."""
    with open(path, encoding="ascii") as log:
        return [line.split() for line in log if line.startswith("FLASER ")]


def concatenate(source: Path, target: Path, repeat: int) -> int:
    """Write ``source``'s FLASER scans ``repeat`` times into ``target``; returns the scans.

    Repetition ``r`` is shifted in time by ``r × (duration + median scan period)`` and its
    poses (the laser pose and the odometry, both in the odometry frame) are moved by the
    rigid transform that puts its first odometry pose on the previous repetition's last,
    so the odometry runs on without a jump (the scans, of course, jump back to the
    building's start).
    """
    lines = _flaser_lines(source)
    if not lines:
        raise SystemExit(f"{source}: no FLASER lines")
    n_of = [int(t[1]) for t in lines]
    stamps = np.array([float(t[2 + n + 6]) for t, n in zip(lines, n_of, strict=True)])
    odometry = np.array([[float(v) for v in t[2 + n + 3:2 + n + 6]]
                         for t, n in zip(lines, n_of, strict=True)])
    period = float(np.median(np.diff(stamps)))
    shift = stamps[-1] - stamps[0] + period
    transform = np.zeros(3)  # odometry frame of repetition r -> of repetition 0
    with open(target, "w", encoding="ascii") as out:
        out.write(f"# the Intel log {repeat} times in a row (examples/bench_long_log.py)\n")
        for r in range(repeat):
            if r > 0:
                end = compose(transform, odometry[-1])
                transform = compose(end, inverse(odometry[0]))
            for tokens, n in zip(lines, n_of, strict=True):
                fields = list(tokens)
                for start in (2 + n, 2 + n + 3):  # laser pose, odometry pose
                    pose = compose(transform, np.array([float(v) for v in
                                                        fields[start:start + 3]]))
                    fields[start:start + 3] = [repr(float(v)) for v in pose]
                for at in (2 + n + 6, 2 + n + 8):  # ipc and logger timestamps
                    fields[at] = f"{float(fields[at]) + r * shift:.6f}"
                out.write(" ".join(fields) + "\n")
    return repeat * len(lines)


def run_once(log: Path, out: Path, method: str, extra: list[str]) -> dict:
    """``vorslam run`` in a fresh process (its peak memory is its own); the summary."""
    env = {**os.environ, "MPLBACKEND": "Agg"}
    command = [sys.executable, "-m", "vorslam", "run", str(log), "-o", str(out),
               "--method", method, "--quiet", *extra]
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"vorslam run failed ({done.returncode}):\n{done.stderr}")
    summary = json.loads((out / "summary.json").read_text())
    summary["process_wall_s"] = wall
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--log", type=Path, default=DEFAULT_LOG, help="the log to repeat")
    parser.add_argument("--repeat", type=int, nargs="+", default=[5, 20], metavar="N",
                        help="repetition counts to run (default 5 20)")
    parser.add_argument("--method", default="nn", help="method of the long runs (default nn)")
    parser.add_argument("--vorslam-repeat", type=int, metavar="N",
                        help="also run --method vorslam on N repetitions")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="configuration override passed to every run")
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="keep the logs and run folders in DIR")
    args = parser.parse_args(argv)
    if not args.log.is_file():
        print(f"log not found: {args.log}", file=sys.stderr)
        return 1
    extra = [item for kv in args.set for item in ("--set", kv)]
    runs = [(args.method, r) for r in sorted(set(args.repeat))]
    if args.vorslam_repeat:
        runs.append(("vorslam", args.vorslam_repeat))

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_long_log_") as scratch:
        base = args.keep or Path(scratch)
        base.mkdir(parents=True, exist_ok=True)
        for method, repeat in runs:
            log = base / f"intel-x{repeat}.clf"
            if not log.is_file():
                scans = concatenate(args.log, log, repeat)
            else:
                scans = sum(1 for line in open(log, encoding="ascii")
                            if line.startswith("FLASER "))
            print(f"running {method} on {repeat} x intel ({scans} scans) ...", file=sys.stderr)
            summary = run_once(log, base / f"run-{method}-x{repeat}", method, extra)
            rows.append({
                "method": method, "repeat": repeat, "scans": summary["scans"],
                "features": summary["features"],
                "local_map_mb": summary["local_maps"]["memory_mb"],
                "voxels": summary["local_maps"]["voxels"],
                "peak_rss_mb": summary["peak_memory_mb"],
                "wall_s": summary["process_wall_s"],
                "ms_per_scan": 1000 * summary["wall_time_s"] / max(summary["scans"], 1),
            })

    print("| method | repeat | scans | features | local-map voxels | local-map MB "
          "| peak RSS MB | wall s | ms/scan |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['method']} | {row['repeat']} | {row['scans']} | {row['features']} "
              f"| {row['voxels']} | {row['local_map_mb']:.2f} | {row['peak_rss_mb']:.1f} "
              f"| {row['wall_s']:.1f} | {row['ms_per_scan']:.1f} |")
    long_runs = [r for r in rows if r["method"] == args.method]
    if len(long_runs) >= 2:
        small, large = long_runs[0], long_runs[-1]
        extra_scans = large["scans"] - small["scans"]
        growth = large["peak_rss_mb"] - small["peak_rss_mb"]
        map_growth = large["local_map_mb"] - small["local_map_mb"]
        per_1000 = 1000 * growth / extra_scans if extra_scans else math.nan
        print()
        print(f"peak RSS growth {small['repeat']}x -> {large['repeat']}x: {growth:+.1f} MB "
              f"({per_1000:+.2f} MB per 1000 scans); local maps {map_growth:+.2f} MB, "
              f"features {large['features'] - small['features']:+d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
