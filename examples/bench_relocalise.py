"""Cost of one global relocalisation attempt (:func:`vorslam.relocalise.relocalise_global`).

For each simulated world a map is made of the first ``--map-scans`` scans of a run (seed
0) at their true poses (voxelled as the pipeline's dense map is), and ``--attempts`` scans
of another run (seed 1: other range noise, the same path), spread over the mapped stretch,
are each searched for over the whole map at every heading, with the default settings
(``backend.relocalise_global_*``); ``tiled`` repeats the office floor's map on a 4 × 4
grid (120 m × 64 m) to show the ``max_cells`` cap at work. Prints per world the map's
size, the attempts, the CPU time per attempt (median, 95th percentile, max; ms, one
thread) and the outcomes. The window search (:func:`vorslam.relocalise.relocalise`,
±3 m, ±1 rad) on the same scans from their true poses is timed beside it.

    OPENBLAS_NUM_THREADS=1 python examples/bench_relocalise.py --attempts 20
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import numpy as np

from vorslam.backend.config import BackendConfig
from vorslam.geometry import transform_points
from vorslam.loops.closer import voxel_subsample
from vorslam.loops.config import LoopConfig
from vorslam.relocalise import GlobalSearch, Relocalisation, relocalise, relocalise_global
from vorslam.sim.simulate import simulate
from vorslam.sim.world import load_world

WORLDS = Path(__file__).resolve().parents[1] / "data" / "worlds"


def settings() -> GlobalSearch:
    """The global search's settings from the back end's defaults."""
    return GlobalSearch.from_backend(BackendConfig())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map-scans", type=int, default=150)
    parser.add_argument("--attempts", type=int, default=20)
    parser.add_argument("--worlds", nargs="+",
                        default=["loop", "office_loop", "arched_corridor", "tiled"])
    args = parser.parse_args()
    loops = LoopConfig()
    search = settings()
    print("| world | map (m) | map points | attempts | global ms median / p95 / max "
          "| window ms median | global outcomes |")
    print("|---|---|---|---|---|---|---|")
    for name in args.worlds:
        world = load_world(WORLDS / f"{'office_loop' if name == 'tiled' else name}.geojson")
        run = simulate(world, 0, steps=args.map_scans)
        other = simulate(world, 1, steps=args.map_scans)
        points = np.concatenate([transform_points(run.poses_true[k],
                                                  run.scans[k].points_robot())
                                 for k in range(args.map_scans)])
        points = voxel_subsample(points, loops.submap_voxel)
        poses = run.poses_true[:args.map_scans, :2]
        if name == "tiled":
            shifts = [np.array([32.0 * i, 17.0 * j]) for i in range(4) for j in range(4)]
            points = np.concatenate([points + s for s in shifts])
            poses = np.concatenate([poses + s for s in shifts])
        extent = points.max(axis=0) - points.min(axis=0)
        times, window_times, outcomes = [], [], Counter()
        for k in np.linspace(0, args.map_scans - 1, args.attempts).astype(int).tolist():
            scan = other.scans[k].points_robot()
            start = time.process_time()
            found = relocalise_global(scan, points, poses, loops, search)
            times.append(time.process_time() - start)
            if isinstance(found, Relocalisation):
                error = np.hypot(*(found.pose[:2] - run.poses_true[k, :2]))
                outcomes["found within 0.1 m" if error < 0.1 else "found elsewhere"] += 1
            else:
                outcomes[found.reason] += 1
            start = time.process_time()
            relocalise(scan, points, run.poses_true[k], np.array([3.0, 3.0, 1.0]), loops)
            window_times.append(time.process_time() - start)
        ms = 1000.0 * np.array(times)
        print(f"| {name} | {extent[0]:.0f} × {extent[1]:.0f} | {len(points)} | {len(times)} | "
              f"{np.median(ms):.0f} / {np.percentile(ms, 95):.0f} / {ms.max():.0f} | "
              f"{1000.0 * np.median(window_times):.0f} | "
              f"{', '.join(f'{k} {v}' for k, v in sorted(outcomes.items()))} |")


if __name__ == "__main__":
    main()
