"""Process a laser log with the Python API and plot the map.

    python examples/process_log.py LOG [--out map.png] [--method vorslam] [--stop-after N]

Steps a :class:`vorslam.SLAM` through the log scan by scan (what ``vorslam run`` does,
without the files), then draws the features, their local maps and the trajectory.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import vorslam


def map_figure(log_name: str, method: str, poses: np.ndarray, table: dict,
               points_world: np.ndarray):  # -> matplotlib.figure.Figure
    """The map of a run: local-map points ``(N, 2)``, the trajectory ``(T, 3)`` and the
    features of ``table`` (``SLAM.feature_table()``), all in the world frame (m)."""
    from matplotlib.figure import Figure

    from vorslam.plot.style import kind_colour, kind_marker

    fig = Figure(figsize=(8, 6), layout="constrained")
    ax = fig.add_subplot()
    points = np.asarray(points_world, dtype=float).reshape(-1, 2)
    ax.scatter(points[:, 0], points[:, 1], s=0.5, c="0.5", label="local-map points")
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    ax.plot(poses[:, 0], poses[:, 1], "-", color="tab:green", lw=1,
            label="robot trajectory (as estimated scan by scan)")
    kinds = np.asarray(table["kind"])
    for kind in ("concave", "convex"):
        mine = np.asarray(table["features"]).reshape(-1, 3)[kinds == kind]
        ax.scatter(mine[:, 0], mine[:, 1], s=14, marker=kind_marker(kind),
                   color=kind_colour(kind), edgecolors="black", linewidths=0.4,
                   label=f"{kind} corner features ({len(mine)})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (world frame)")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{log_name}: {method}, {len(poses)} scans, {len(table['ids'])} features")
    # below the map, where it hides nothing
    fig.legend(loc="outside lower center", ncols=2, fontsize=7, frameon=False)
    return fig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("--out", default="map.png")
    parser.add_argument("--method", default="vorslam")
    parser.add_argument("--stop-after", type=int)
    args = parser.parse_args()

    config = vorslam.with_overrides(vorslam.preset("default"),
                                    {"pipeline.method": args.method})
    reader = vorslam.open_log(args.log)
    slam = vorslam.SLAM(config, simulated=reader.meta.simulated)
    poses = []
    for scan in reader:
        if args.stop_after is not None and scan.index >= args.stop_after:
            break
        record = slam.step(scan)
        poses.append(record.pose)
    slam.finish()
    table = slam.feature_table()
    points, _ = slam.local_maps.all_world_points(table["features"], table["ids"])
    print(f"{len(poses)} scans, {len(table['ids'])} features, {len(points)} local-map points")

    fig = map_figure(Path(args.log).name, args.method, np.array(poses), table, points)
    fig.savefig(args.out, dpi=150)
    print(f"map drawn to {args.out}")


if __name__ == "__main__":
    main()
