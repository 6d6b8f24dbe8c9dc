"""``vorslam plot RUN_DIR``: draw the Voronoi partition with local maps and the trajectory."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plot", help="draw the Voronoi partition, local maps and trajectory of a run",
        description="Draw the Voronoi cells of the final features (outlines), the features "
                    "with their bisector arrows and ids, the local-map points in world "
                    "coordinates coloured by cell, and the estimated trajectory; with --truth "
                    "also the true trajectory and corners. Reads features.csv, "
                    "trajectory.tum, local_maps.npz and cells.geojson (computed from the "
                    "features when absent).")
    parser.add_argument("run_dir", metavar="RUN_DIR", help="output directory of 'vorslam run'")
    parser.add_argument("--truth", metavar="SIM_DIR",
                        help="output directory of 'vorslam simulate' (groundtruth.tum, "
                             "corners.csv) to draw the ground truth")
    parser.add_argument("-o", "--output", metavar="FILE",
                        help="image file; the suffix picks the format (.png, .svg, .pdf); "
                             "without one, FILE.png and FILE.svg are written "
                             "(default: RUN_DIR/partition.png and RUN_DIR/partition.svg)")
    parser.add_argument("--no-ids", action="store_true", help="do not label features")
    parser.add_argument("--dpi", type=int, default=200, help="resolution of raster images")
    # --vsvb (the paper's Fig. 7) goes here: a flag whose figure is drawn beside the
    # partition in run() below (see the marked place there).
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vorslam.io.maps import read_run_maps, read_sim_truth
    from vorslam.plot.partition import output_paths, partition_figure, save_figure

    run_dir = Path(args.run_dir)
    maps = read_run_maps(run_dir)
    for name in maps.missing:
        note = "cells computed from the features" if name == "cells.geojson" else "not drawn"
        print(f"vorslam plot: note: {run_dir / name} not found ({note})", file=sys.stderr)
    truth = read_sim_truth(args.truth) if args.truth else None

    target = Path(args.output) if args.output else run_dir / "partition"
    figures = [(partition_figure(maps, truth, show_ids=not args.no_ids), output_paths(target))]
    # --vsvb: append (figure, paths) of the VS/VB curves here, e.g. next to `target` as
    # `<stem>_vsvb.png` / `.svg`.
    for figure, paths in figures:
        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
        for path in save_figure(figure, paths, dpi=args.dpi):
            print(path)
    return 0
