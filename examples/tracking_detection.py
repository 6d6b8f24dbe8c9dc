"""Tracking-loss detection on simulated blackouts and kidnaps: is the loss found, at its scan,
and nothing on the undisturbed runs?

For each world and seed, three runs of the same path: undisturbed, a blackout (no scans
for ``--blackout`` s from t = 15 s) and a kidnap (at scan 75 the robot is carried 2 m
forward and turned 45°). Each run's scans go through laser odometry (with the wheel
odometry as its guess) and the tracking monitor (:mod:`vorslam.tracking`), as
``vorslam run`` does with ``pipeline.predict_source = "scanmatch"``. Prints a Markdown
table: per world and condition, on how many seeds the expected loss was reported at the
right scan, and how many other losses were reported.

    python examples/tracking_detection.py --seeds 10 --steps 150
    python examples/tracking_detection.py --log ../shared/data/intel/intel-910scans-odom.clf

With ``--log`` (repeatable) it runs on those logs instead and lists their losses.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from vorslam.geometry import relative
from vorslam.odometry import LaserOdometry
from vorslam.sim.simulate import Kidnap, TimeWindow, simulate
from vorslam.sim.world import load_world
from vorslam.tracking import KIDNAP, SCAN_GAP, TrackingMonitor

WORLDS = Path(__file__).resolve().parents[1] / "data" / "worlds"


def losses_of(scans) -> list:
    """The tracking losses of a run's scans (laser odometry guessed by wheel odometry)."""
    odometry = LaserOdometry()
    monitor = TrackingMonitor()
    previous = None
    for scan in scans:
        wheel = (None if previous is None or scan.odometry is None
                 else relative(previous, scan.odometry))
        previous = scan.odometry
        points = scan.points_robot()
        step = odometry.step(points, wheel, scan.laser_pose[:2])
        monitor.update(scan.index, scan.timestamp, len(points), step, wheel)
    return monitor.losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--blackout", type=float, default=10.0, help="seconds")
    parser.add_argument("--log", action="append", default=[], help="a real log instead")
    args = parser.parse_args()
    if args.log:
        from vorslam.io import open_log

        for path in args.log:
            losses = losses_of(open_log(path))
            print(f"{path}: {len(losses)} losses")
            for loss in losses:
                print(f"  scan {loss.step} (decided at {loss.detected_step}): {loss.reason}: "
                      f"{loss.detail}")
        return
    kidnap = Kidnap(75, (2.0, 0.0, math.radians(45.0)))
    print("| world | condition | expected loss found at its scan | other losses |")
    print("|---|---|---|---|")
    for name in ("arched_corridor", "loop"):
        world = load_world(WORLDS / f"{name}.geojson")
        rows = {"undisturbed": [0, 0], f"blackout {args.blackout:g} s": [0, 0],
                "kidnap 2 m / 45°": [0, 0]}
        for seed in range(args.seeds):
            plain = simulate(world, seed, steps=args.steps)
            rows["undisturbed"][1] += len(losses_of(plain.scans))
            dark = simulate(world, seed, steps=args.steps,
                            blackouts=[TimeWindow(15.0, args.blackout)])
            after = int(np.flatnonzero(dark.timestamps >= 15.0 + args.blackout - 1e-9)[0])
            found = losses_of(dark.scans)
            hit = [loss for loss in found if (loss.reason, loss.step) == (SCAN_GAP, after)]
            rows[f"blackout {args.blackout:g} s"][0] += bool(hit)
            rows[f"blackout {args.blackout:g} s"][1] += len(found) - len(hit)
            carried = simulate(world, seed, steps=args.steps, kidnaps=[kidnap])
            found = losses_of(carried.scans)
            hit = [loss for loss in found if (loss.reason, loss.step) == (KIDNAP, kidnap.step)]
            rows["kidnap 2 m / 45°"][0] += bool(hit)
            rows["kidnap 2 m / 45°"][1] += len(found) - len(hit)
        for condition, (hits, others) in rows.items():
            expected = "-" if condition == "undisturbed" else f"{hits}/{args.seeds}"
            print(f"| {name} | {condition} | {expected} | {others} |")


if __name__ == "__main__":
    main()
