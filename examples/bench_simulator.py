"""Benchmark: scans simulated per second on the arched corridor.

Median of 5 runs of 200 scans each (ray casting, range noise, odometry; no file writing),
plus the corridor's dimensions, corner count, path length and step count.

    python examples/bench_simulator.py [--runs 5] [--scans 200]
"""

from __future__ import annotations

import argparse
import statistics
import time

from vorslam.sim.simulate import simulate
from vorslam.sim.worlds import standard_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--scans", type=int, default=200)
    args = parser.parse_args()

    world = standard_world("arched_corridor")
    rates = []
    for run in range(args.runs):
        start = time.perf_counter()
        simulate(world, run, steps=args.scans)
        rates.append(args.scans / (time.perf_counter() - start))
    full = simulate(world, 1)

    xmin, ymin, xmax, ymax = world.walls.bounds
    print(f"world: {world.name} ({world.source})")
    print(f"  walls' extent: {xmax - xmin:.1f} m x {ymax - ymin:.1f} m, "
          f"{len(world.edges)} wall edges")
    kinds = {k: int((world.corners.kind == k).sum()) for k in ("concave", "convex")}
    print(f"  true corners: {len(world.corners)} ({kinds['concave']} concave, "
          f"{kinds['convex']} convex)")
    print(f"  path: {world.path_length:.1f} m at {world.speed} m/step, {world.laps} lap(s) "
          f"-> {len(full)} scans, {full.distance_driven:.1f} m driven")
    print(f"simulation speed, {args.runs} runs of {args.scans} scans: median "
          f"{statistics.median(rates):.0f} scans/s (min {min(rates):.0f}, max {max(rates):.0f})")


if __name__ == "__main__":
    main()
