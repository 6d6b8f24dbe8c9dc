"""``vorslam perturb LOG -o NEW_LOG --seed S``: noisy odometry for a corrected log."""

from __future__ import annotations

import argparse

from vorslam.cli.common import add_log_options, log_options


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "perturb", help="add motion-proportional odometry noise to a corrected log",
        description="Copy the scans of LOG (whose odometry is a corrected trajectory, e.g. "
                    "the GMapping-corrected logs) to NEW_LOG with motion-proportional noise on "
                    "the odometry, and write the corrected trajectory as NEW.reference.tum "
                    "for 'vorslam eval --reference'.")
    parser.add_argument("log", metavar="LOG")
    parser.add_argument("-o", "--output", required=True, metavar="NEW_LOG",
                        help="the perturbed CARMEN log to write (.gz compresses)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--per-metre", type=float, metavar="M_PER_M",
                        help="translation std per metre travelled (default 0.05)")
    parser.add_argument("--per-metre-theta", type=float, metavar="DEG_PER_M",
                        help="heading std per metre travelled, degrees (default 1.5)")
    add_log_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import math

    import numpy as np

    from vorslam.sim.perturb import ProportionalNoise, perturb_log

    noise = ProportionalNoise()
    if args.per_metre is not None:
        noise = dataclasses.replace(noise, per_metre=args.per_metre)
    if args.per_metre_theta is not None:
        noise = dataclasses.replace(noise, per_metre_theta=math.radians(args.per_metre_theta))
    result = perturb_log(args.log, args.output, np.random.default_rng(args.seed), noise,
                         log_options(args))
    print(f"wrote {result.log} ({result.scans} scans) and the reference {result.reference}")
    if result.skipped_no_odometry:
        print(f"left out {result.skipped_no_odometry} scans without odometry")
    return 0
