"""Plot the Voronoi partition of a run directory (what ``vorslam plot`` draws).

    python examples/plot_partition.py RUN_DIR [--truth SIM_DIR] [--out partition.png]
"""

from __future__ import annotations

import argparse

from vorslam.io.runs import read_run_maps, read_sim_truth
from vorslam.plot.partition import partition_figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--truth")
    parser.add_argument("--out", default="partition.png")
    args = parser.parse_args()
    maps = read_run_maps(args.run_dir)
    truth = read_sim_truth(args.truth) if args.truth else None
    figure = partition_figure(maps, truth)
    figure.savefig(args.out, dpi=150)
    print(f"partition drawn to {args.out}")


if __name__ == "__main__":
    main()
