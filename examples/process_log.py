"""Process a laser log with the Python API and plot the map.

    python examples/process_log.py LOG [--out map.png] [--method vorslam] [--stop-after N]

Steps a :class:`vorslam.SLAM` through the log scan by scan (what ``vorslam run`` does,
without the files), then draws the features, their local maps and the trajectory.
"""

from __future__ import annotations

import argparse

import numpy as np

import vorslam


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

    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 6))
    ax = fig.add_subplot()
    ax.scatter(points[:, 0], points[:, 1], s=0.5, c="0.5", label="local maps")
    poses = np.array(poses)
    ax.plot(poses[:, 0], poses[:, 1], "r-", lw=1, label="trajectory")
    ax.scatter(table["features"][:, 0], table["features"][:, 1], s=12, c="b", label="corners")
    ax.set_aspect("equal")
    ax.legend()
    fig.savefig(args.out, dpi=150)
    print(f"map drawn to {args.out}")


if __name__ == "__main__":
    main()
