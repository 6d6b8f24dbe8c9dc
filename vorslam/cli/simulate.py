"""``vorslam simulate``: drive a world's path with a simulated URG-04LX and noisy odometry,
and write the log with its ground truth (docs/method.md section 5)."""

from __future__ import annotations

import argparse

from vorslam.cli.common import pose_triplet


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate", help="simulate a laser log with ground truth in a world file",
        description="Drive the path of WORLD with a simulated Hokuyo URG-04LX (240 deg, 683 "
                    "beams, 0.02-4 m, sigma 10 mm / 1 %) and noisy wheel odometry, and write "
                    "DIR/log.clf (CARMEN ROBOTLASER1 + ODOM), DIR/groundtruth.tum (true pose "
                    "per scan), DIR/corners.csv (true corners) and DIR/simulation.json "
                    "(the parameters used). Scans are 0.2 s apart from t = 0.")
    parser.add_argument("world", metavar="WORLD.geojson", help="the world file")
    parser.add_argument("-o", "--output", required=True, metavar="DIR",
                        help="output folder (created if needed)")
    parser.add_argument("--steps", type=_positive_int, metavar="N",
                        help="number of scans, overriding the path's laps (the robot keeps "
                             "driving the path as long as needed)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the random generator (default 0); the same seed gives "
                             "the same log, byte for byte")
    parser.add_argument("--odometry-noise", default="default", metavar="PROFILE",
                        help="odometry noise per step: 'default' (10 mm, 10 mm, 1 deg), "
                             "'paper' (10 mm, 10 mm, 4 deg), 'slip' (paper plus wheel-slip "
                             "episodes: the corridor as hard as the paper's), 'none', or "
                             "SX,SY,STH_DEG (m, m, deg)")
    parser.add_argument("--laser-pose", type=pose_triplet, default=(0.0, 0.0, 0.0),
                        metavar="X,Y,THETA",
                        help="laser pose on the robot (m, m, rad; default 0,0,0)")
    parser.add_argument("--no-range-noise", action="store_true",
                        help="exact ranges (still quantised to 1 mm)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vorslam.sim.motion import odometry_noise
    from vorslam.sim.simulate import simulate, write_simulation
    from vorslam.sim.world import load_world

    noise = odometry_noise(args.odometry_noise)
    world = load_world(args.world)
    simulation = simulate(world, args.seed, steps=args.steps, noise=noise,
                          laser_pose=args.laser_pose, range_noise=not args.no_range_noise)
    paths = write_simulation(simulation, args.output)
    print(f"simulated {len(simulation)} scans in {world.name} ({simulation.distance_driven:.1f} m "
          f"driven, {len(simulation.corners)} true corners, seed {args.seed}, odometry noise "
          f"'{noise.name}')")
    for path in paths.values():
        print(f"wrote {path}")
    return 0
