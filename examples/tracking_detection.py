"""Tracking-loss detection on simulated blackouts and kidnaps: is the loss found, at its scan,
and nothing on the undisturbed runs?

For each world and seed, four runs of the same path: undisturbed, a blackout (no scans
for ``--blackout`` s from t = 15 s), a kidnap (at scan 75 the robot is carried 2 m
forward and turned 45°), and both (the kidnap 5 s after the blackout ends). Each run's
scans go through laser odometry (with the wheel odometry as its guess) and the tracking
monitor (:mod:`vorslam.tracking`), as ``vorslam run`` does with
``pipeline.predict_source = "scanmatch"``. Prints a Markdown table: per world and
condition, on how many seeds the expected losses were reported at their scans with their
reason, on how many within two scans with any reason, and how many other losses were
reported.

    python examples/tracking_detection.py --seeds 10 --steps 200
    python examples/tracking_detection.py --log ../shared/data/intel/intel-910scans-odom.clf

With ``--log`` (repeatable) it runs on those logs instead and lists their losses.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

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
    parser.add_argument("--steps", type=int, default=200)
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
    offset = (2.0, 0.0, math.radians(45.0))
    dark_label = f"blackout {args.blackout:g} s"
    print("| world | condition | expected losses found at their scans | ... or within 2 scans, "
          "any reason | other losses |")
    print("|---|---|---|---|---|")
    for name in ("arched_corridor", "loop"):
        world = load_world(WORLDS / f"{name}.geojson")
        conditions = {
            "undisturbed": {},
            dark_label: {"blackouts": [TimeWindow(15.0, args.blackout)]},
            "kidnap 2 m / 45°": {"kidnaps": [Kidnap(75, offset)]},
            # the kidnap 5 s after the blackout ends, on a map rebuilt since
            f"{dark_label}, then kidnap": {
                "blackouts": [TimeWindow(15.0, args.blackout)],
                "kidnaps": [Kidnap(int(round((20.0 + args.blackout) / 0.2)), offset)]},
        }
        for condition, disturbances in conditions.items():
            hits = near = others = 0
            for seed in range(args.seeds):
                run = simulate(world, seed, steps=args.steps, **disturbances)
                expected = set()
                index = {round(scan.timestamp, 6): scan.index for scan in run.scans}
                for window in disturbances.get("blackouts", []):
                    first = min(t for t in index if t >= window.start + window.duration - 1e-9)
                    expected.add((SCAN_GAP, index[first]))
                for kidnap in disturbances.get("kidnaps", []):
                    expected.add((KIDNAP, index[round(kidnap.step * 0.2, 6)]))
                found = {(loss.reason, loss.step) for loss in losses_of(run.scans)}
                hits += expected <= found
                close = {e for e in expected
                         if any(0 <= step - e[1] <= 2 for _, step in found)}
                near += close == expected
                others += sum(1 for _, step in found
                              if not any(0 <= step - e[1] <= 2 for e in expected))
            if condition == "undisturbed":
                print(f"| {name} | {condition} | - | - | {others} |")
            else:
                print(f"| {name} | {condition} | {hits}/{args.seeds} | {near}/{args.seeds} | "
                      f"{others} |")

if __name__ == "__main__":
    main()
