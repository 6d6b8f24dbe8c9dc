"""Corner extraction time per scan, and corners per scan, on laser logs.

For every log given (any format ``vorslam`` reads; ``sim:WORLD`` simulates the default
run of ``data/worlds/WORLD.geojson`` in memory instead), the scans are read once into
memory and extracted ``--repeat`` times; the time of a scan is its median over the
passes. Prints a markdown table: beams, scans, median and p95 ms per scan, corners per
scan (median, mean). ``vorslam bench LOG --stage segmentation`` times the same stage.

    python examples/bench_segmentation.py ../shared/data/urg04lx-mines/exp1.dat \\
        ../shared/data/intel/intel-910scans-odom.clf ../shared/data/mit-csail/mit-csail.clf.gz \\
        sim:arched_corridor
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from segmentation import extract
from vorslam.config import resolve_config
from vorslam.io.logs import open_log

WORLDS = Path(__file__).resolve().parents[1] / "data" / "worlds"


def load_scans(source: str) -> list:
    """The scans of a log file, or of a simulated run for ``sim:WORLD``."""
    if source.startswith("sim:"):
        from vorslam.sim.simulate import simulate
        from vorslam.sim.world import load_world

        return simulate(load_world(WORLDS / f"{source[4:]}.geojson"), 0).scans
    return list(open_log(source))


def measure(scans: list, config, repeat: int) -> dict[str, float]:
    """Median-over-passes time per scan (ms) and corners per scan."""
    times = np.empty((repeat, len(scans)))
    corners = np.empty(len(scans))
    for p in range(repeat):
        for k, scan in enumerate(scans):
            start = time.perf_counter()
            found = extract(scan, config)
            times[p, k] = time.perf_counter() - start
            corners[k] = len(found.corners)
    per_scan = np.median(times, axis=0) * 1e3
    return {"median_ms": float(np.median(per_scan)), "p95_ms": float(np.percentile(per_scan, 95)),
            "corners_median": float(np.median(corners)), "corners_mean": float(corners.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", metavar="LOG", help="log files or sim:WORLD")
    parser.add_argument("--repeat", type=int, default=3, help="passes over the scans")
    parser.add_argument("--config", help="a TOML configuration file or preset")
    args = parser.parse_args()
    config = resolve_config(args.config).segmentation
    print("| log | beams | scans | median ms | p95 ms | corners/scan median | mean |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for source in args.logs:
        scans = load_scans(source)
        row = measure(scans, config, max(args.repeat, 1))
        beams = int(np.median([len(s.ranges) for s in scans]))
        print(f"| {Path(source).name} | {beams} | {len(scans)} | {row['median_ms']:.3f} | "
              f"{row['p95_ms']:.3f} | {row['corners_median']:g} | {row['corners_mean']:.2f} |")


if __name__ == "__main__":
    main()
