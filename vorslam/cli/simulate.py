"""``vorslam simulate``: drive a world's path with a simulated URG-04LX and noisy odometry,
and write the log with its ground truth (docs/method.md section 5)."""

from __future__ import annotations

import argparse
import math

from vorslam.cli.common import pose_triplet


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _numbers(text: str, count: int, what: str) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def _window(text: str):
    """``T0:SECONDS`` as a :class:`~vorslam.sim.simulate.TimeWindow`."""
    from vorslam.sim.simulate import TimeWindow

    start, sep, duration = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return TimeWindow(float(start), float(duration))
    except ValueError as problem:
        detail = f" ({problem})" if str(problem) else ""
        raise argparse.ArgumentTypeError(
            f"expected T0:SECONDS (start >= 0 s, duration > 0 s), got {text!r}{detail}") from None


def _kidnap(text: str):
    """``STEP:DX,DY,DTHETA`` as a :class:`~vorslam.sim.simulate.Kidnap`."""
    from vorslam.sim.simulate import Kidnap

    step, sep, offset = text.partition(":")
    if not sep or not step.strip().isdigit() or int(step) < 1:
        raise argparse.ArgumentTypeError(
            f"expected STEP:DX,DY,DTHETA with an integer STEP >= 1, got {text!r}")
    return Kidnap(int(step), tuple(_numbers(offset, 3, "STEP:DX,DY,DTHETA (m, m, rad)")))


def _fix_model(text: str) -> tuple[float, float]:
    """``RATE:SIGMA`` (Hz, m)."""
    rate, sep, sigma = text.partition(":")
    values = _numbers(f"{rate},{sigma}", 2, "RATE:SIGMA (Hz > 0, m >= 0)") if sep else []
    if not values or values[0] <= 0 or values[1] < 0:
        raise argparse.ArgumentTypeError(f"expected RATE:SIGMA (Hz > 0, m >= 0), got {text!r}")
    return values[0], values[1]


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
    parser.add_argument("--blackout", type=_window, action="append", default=[],
                        metavar="T0:SECONDS",
                        help="no scans from T0 s after the start for SECONDS s (the robot "
                             "keeps moving, the odometry keeps integrating and ODOM lines go "
                             "on); may be given more than once")
    parser.add_argument("--kidnap", type=_kidnap, action="append", default=[],
                        metavar="STEP:DX,DY,DTHETA",
                        help="at drive step STEP (the scan index without blackouts) carry "
                             "the robot by DX, DY, DTHETA in its own frame (m, m, rad), "
                             "unseen by the odometry; it then drives back to its path. The "
                             "ground truth has it. May be given more than once")
    parser.add_argument("--fixes", type=_fix_model, metavar="RATE:SIGMA",
                        help="also write DIR/fixes.txt: the true position at RATE Hz plus "
                             "Gaussian noise of SIGMA m per coordinate ('t x y sigma', world "
                             "frame; from its own random stream of --seed)")
    parser.add_argument("--fix-outage", type=_window, action="append", default=[],
                        metavar="T0:SECONDS",
                        help="no fixes from T0 s for SECONDS s; may be given more than once")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vorslam.errors import VorSLAMError
    from vorslam.sim.motion import odometry_noise
    from vorslam.sim.simulate import FixModel, simulate, write_simulation
    from vorslam.sim.world import load_world

    noise = odometry_noise(args.odometry_noise)
    if args.fix_outage and args.fixes is None:
        raise VorSLAMError("--fix-outage needs --fixes RATE:SIGMA")
    fixes = None if args.fixes is None else FixModel(*args.fixes, outages=args.fix_outage)
    world = load_world(args.world)
    simulation = simulate(world, args.seed, steps=args.steps, noise=noise,
                          laser_pose=args.laser_pose, range_noise=not args.no_range_noise,
                          blackouts=args.blackout, kidnaps=args.kidnap, fixes=fixes)
    paths = write_simulation(simulation, args.output)
    print(f"simulated {len(simulation)} scans in {world.name} ({simulation.distance_driven:.1f} m "
          f"driven, {len(simulation.corners)} true corners, seed {args.seed}, odometry noise "
          f"'{noise.name}')")
    dropped = (simulation.steps_driven or len(simulation)) - len(simulation)
    if args.blackout:
        print(f"blackouts: {dropped} scans dropped")
    for kidnap in simulation.kidnaps:
        print(f"kidnap at step {kidnap.step}: carried by {list(kidnap.offset)} (m, m, rad)")
    if simulation.fixes is not None:
        print(f"fixes: {len(simulation.fixes)} at {fixes.rate:g} Hz, sigma {fixes.sigma:g} m")
    for path in paths.values():
        print(f"wrote {path}")
    return 0
