"""``vorslam plot RUN_DIR``: draw the Voronoi partition with local maps and the trajectory."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plot", help="draw the Voronoi partition, local maps and trajectory of a run",
        description="Draw the Voronoi cells of the final features (outlines), the features "
                    "with their bisector arrows and ids, the local-map points in world "
                    "coordinates coloured by cell, and the run's final trajectory "
                    "(trajectory.tum); with --truth also the true trajectory and corners. A "
                    "long map (a corridor) is cut into panels of one scale; ids are written "
                    "where they do not run into each other (all of them with --ids). Reads "
                    "features.csv, trajectory.tum, local_maps.npz and cells.geojson "
                    "(computed from the features when absent).")
    parser.add_argument("run_dir", metavar="RUN_DIR", help="output directory of 'vorslam run'")
    parser.add_argument("--truth", metavar="SIM_DIR",
                        help="output directory of 'vorslam simulate' (groundtruth.tum, "
                             "corners.csv) to draw the ground truth")
    parser.add_argument("-o", "--output", metavar="FILE",
                        help="image file; the suffix picks the format (.png, .svg, .pdf); "
                             "without one, FILE.png and FILE.svg are written "
                             "(default: RUN_DIR/partition.png and RUN_DIR/partition.svg)")
    ids = parser.add_mutually_exclusive_group()
    ids.add_argument("--ids", action="store_true",
                     help="label every feature, also where the labels overlap (default: "
                          "only the labels that do not run into another)")
    ids.add_argument("--no-ids", action="store_true", help="do not label features")
    parser.add_argument("--dpi", type=int, default=200, help="resolution of raster images")
    parser.add_argument("--vsvb", action="store_true",
                        help="also draw the paper's Fig. 7: VS and 0.5·VB (and the ICP "
                             "outlier fraction) over the steps with their thresholds, the "
                             "steps where NN's proposal was wrong marked with what the run "
                             "did with it: accepted, deferred or caught (needs --truth), "
                             "to <FILE>_vsvb.png/.svg")
    parser.set_defaults(func=run)


def vsvb(run_dir: Path, truth_dir: str | None):
    """The Fig. 7 figure of a run directory (thresholds from its config.toml)."""
    import tomllib

    from vorslam.io.results import floats, ints, read_csv_columns
    from vorslam.plot.vsvb import vsvb_figure

    cols = read_csv_columns(run_dir / "associations.csv")
    thresholds = {}
    config_path = run_dir / "config.toml"
    if config_path.is_file():
        shape = tomllib.loads(config_path.read_text()).get("shape", {})
        thresholds = {k: float(shape[k]) for k in ("vs_max", "vb_max", "icp_outlier_max")
                      if k in shape}
    wrong: list[int] = []
    outcomes = None
    if truth_dir:
        from vorslam.cli.eval import evaluate_run_truth

        result = evaluate_run_truth(run_dir, truth_dir).association
        association = result.as_dict() if result is not None else {}
        wrong = association.get("nn_wrong_steps", [])
        outcomes = {name: association.get(f"nn_wrong_{name}_steps", [])
                    for name in ("accepted", "deferred", "retracted", "caught")}
    icp = floats(cols["icp_outlier"]) if "icp_outlier" in cols else np.full(len(cols["step"]),
                                                                             np.nan)
    return vsvb_figure(ints(cols["step"]), floats(cols["vs"]), floats(cols["vb"]), icp,
                       thresholds, wrong, outcomes=outcomes)


def run(args: argparse.Namespace) -> int:
    from vorslam.io.runs import read_run_maps, read_sim_truth
    from vorslam.plot.partition import output_paths, partition_figure, save_figure

    run_dir = Path(args.run_dir)
    maps = read_run_maps(run_dir)
    for name in maps.missing:
        note = "cells computed from the features" if name == "cells.geojson" else "not drawn"
        print(f"vorslam plot: note: {run_dir / name} not found ({note})", file=sys.stderr)
    truth = read_sim_truth(args.truth) if args.truth else None

    target = Path(args.output) if args.output else run_dir / "partition"
    ids = "all" if args.ids else "none" if args.no_ids else "legible"
    figures = [(partition_figure(maps, truth, ids=ids), output_paths(target))]
    if args.vsvb:
        stem = target.with_suffix("") if target.suffix else target
        vsvb_target = stem.with_name(stem.name + "_vsvb" + target.suffix)
        figures.append((vsvb(run_dir, args.truth), output_paths(vsvb_target)))
    for figure, paths in figures:
        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
        for path in save_figure(figure, paths, dpi=args.dpi):
            print(path)
    return 0
