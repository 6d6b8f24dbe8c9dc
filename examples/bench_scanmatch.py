"""Scan-matching speed: one refinement-sized match, and one laser-odometry step on real logs.

1. A refinement-sized match (docs/method.md step 6): a source of ~100 points against a target of
   ~800 (a simulated cluttered cell seen from two poses), the source 3 cm and 1 degree
   off. Timed three ways: the front door ``scanmatch.match`` (target built inside), the
   target build alone, and ``match_target`` against a target already built and used once
   (its local lines cached: several sources or guesses against one target).
2. One laser-odometry step (``vorslam.odometry.LaserOdometry``) on the Intel and MIT CSAIL
   logs: median and p95 per scan, and how often the multi-start heading search ran.

Both with kiss-icp on one thread (the default) and on all threads. Medians over
``--repeat`` passes; printed as a markdown table.

    python examples/bench_scanmatch.py
    python examples/bench_scanmatch.py --scans 400 --repeat 300
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from scanmatch import ICPConfig, Target, match, match_target
from scanmatch.synthetic import CELLS, scan, scan_world
from vorslam.geometry import relative
from vorslam.io.logs import open_log
from vorslam.odometry import LaserOdometry, LaserOdometryConfig

DATA = Path(os.environ.get("VORSLAM_SHARED_DATA",
                          Path(__file__).resolve().parents[1].parent / "shared" / "data"))
LOGS = {"intel": DATA / "intel" / "intel-910scans-odom.clf",
        "mit-csail": DATA / "mit-csail" / "mit-csail.clf.gz"}


def refinement_case(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(source (100, 2), target (800, 2), initial guess (3,))`` of a refinement match."""
    rng = np.random.default_rng(seed)
    walls, sensor = CELLS["cluttered"]
    target = np.vstack((scan_world(walls, sensor, rng),
                        scan_world(walls, sensor + [0.4, -0.3, 0.5], rng)))
    target = target[rng.choice(len(target), size=800, replace=False)]
    true_pose = sensor + np.array([0.03, -0.02, np.radians(1.0)])
    source = scan(walls, true_pose, rng)
    source = source[np.linspace(0, len(source) - 1, 100).astype(int)]
    return source, target, sensor


def median_ms(function, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def bench_refinement(threads: int, repeat: int) -> dict[str, float]:
    source, target_points, guess = refinement_case()
    config = ICPConfig(max_threads=threads)
    warm = Target.from_points(target_points, config)
    match_target(source, warm, guess, config)  # fills the target's line cache
    return {
        "front door match (build + match)": median_ms(
            lambda: match(source, target_points, guess, config), repeat),
        "target build alone": median_ms(lambda: Target.from_points(target_points, config),
                                        repeat),
        "match on a warm target": median_ms(
            lambda: match_target(source, warm, guess, config), repeat),
    }


def bench_odometry(scans: list, threads: int) -> dict[str, float]:
    odometry = LaserOdometry(dataclasses.replace(LaserOdometryConfig(), max_threads=threads))
    times, previous = [], None
    for item in scans:
        increment = None
        if previous is not None and item.odometry is not None:
            increment = relative(previous.odometry, item.odometry)
        start = time.perf_counter()
        odometry.step(item.points_robot(), increment, item.laser_pose[:2])
        times.append(time.perf_counter() - start)
        previous = item
    ms = 1e3 * np.array(times[1:])
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
            "multistart": odometry.multistart_steps / len(scans)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=200, help="passes per refinement timing")
    parser.add_argument("--scans", type=int, default=0,
                        help="first scans of each log (0 = all)")
    args = parser.parse_args()

    print("| refinement match, 100 vs 800 points | 1 thread (ms) | all threads (ms) |")
    print("|---|---|---|")
    one, every = bench_refinement(1, args.repeat), bench_refinement(0, args.repeat)
    for name in one:
        print(f"| {name} | {one[name]:.3f} | {every[name]:.3f} |")

    print()
    print("| laser odometry step | scans | threads | median (ms) | p95 (ms) | multi-start |")
    print("|---|---|---|---|---|---|")
    for name, path in LOGS.items():
        if not path.exists():
            print(f"| {name} | (missing: {path}) | | | | |")
            continue
        scans = list(open_log(path))
        if args.scans:
            scans = scans[: args.scans]
        for threads, label in ((1, "1"), (0, "all")):
            result = bench_odometry(scans, threads)
            print(f"| {name} | {len(scans)} | {label} | {result['median']:.2f} | "
                  f"{result['p95']:.2f} | {100 * result['multistart']:.0f} % |")


if __name__ == "__main__":
    main()
