"""Options shared by several commands: log reading (docs/method.md section 5) and configuration."""

from __future__ import annotations

import argparse
import math

from vorslam.io.options import LogOptions


def pose_triplet(text: str) -> tuple[float, float, float]:
    """``X,Y,THETA`` (m, m, rad) as three finite floats (argparse type)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,THETA (m, m, rad), got {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,THETA (m, m, "
                                         f"rad), got {text!r}")
    return values  # type: ignore[return-value]


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def add_log_options(parser: argparse.ArgumentParser) -> None:
    """Add the log-reading options every command that reads a log accepts."""
    group = parser.add_argument_group("reading the log")
    group.add_argument("--lenient", action="store_true",
                       help="skip and count malformed lines instead of stopping at the first")
    group.add_argument("--time-from-index", type=_positive, metavar="PERIOD",
                       help="stamp scan k with k*PERIOD seconds (for logs whose timestamps "
                            "are all zero or constant)")
    group.add_argument("--laser-pose", type=pose_triplet, metavar="X,Y,THETA",
                       help="laser pose on the robot (m, m, rad), overriding the log's")
    group.add_argument("--max-range", type=_positive, metavar="R",
                       help="sensor maximum range (m), overriding the log's; readings at or "
                            "above it are 'no return'")
    group.add_argument("--scan-topic", metavar="TOPIC",
                       help="ROS bags: the sensor_msgs/LaserScan topic (default: the only one)")
    group.add_argument("--odom-topic", metavar="TOPIC",
                       help="ROS bags: the nav_msgs/Odometry topic (default: the only one, if "
                            "the bag has exactly one; 'none': no odometry)")
    group.add_argument("--fix-topic", metavar="TOPIC",
                       help="ROS bags: the sensor_msgs/NavSatFix topic of GPS fixes (default: "
                            "the only one, if the bag has exactly one; 'none': no fixes)")
    defaults = LogOptions()
    group.add_argument("--wheel-radius", type=_positive, metavar="M",
                       help=f"URG-04LX mines logs: wheel radius (default {defaults.wheel_radius})")
    group.add_argument("--half-axle", type=_positive, metavar="M",
                       help=f"URG-04LX mines logs: half the wheel distance (default "
                            f"{defaults.half_axle})")
    group.add_argument("--ticks-per-degree", type=_positive, metavar="T",
                       help="URG-04LX mines logs: encoder ticks per wheel degree (default "
                            f"{defaults.ticks_per_degree:.4g})")


def log_options(args: argparse.Namespace) -> LogOptions:
    """The :class:`LogOptions` given on the command line."""
    defaults = LogOptions()

    def given(name: str, default: float) -> float:
        value = getattr(args, name, None)
        return default if value is None else value

    return LogOptions(
        wheel_radius=given("wheel_radius", defaults.wheel_radius),
        half_axle=given("half_axle", defaults.half_axle),
        ticks_per_degree=given("ticks_per_degree", defaults.ticks_per_degree),
        lenient=bool(getattr(args, "lenient", False)),
        time_from_index=getattr(args, "time_from_index", None),
        laser_pose=getattr(args, "laser_pose", None),
        max_range=getattr(args, "max_range", None),
        scan_topic=getattr(args, "scan_topic", None),
        odom_topic=getattr(args, "odom_topic", None),
        fix_topic=getattr(args, "fix_topic", None),
    )


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE|paper`` and repeatable ``--set section.key=value``."""
    group = parser.add_argument_group("configuration")
    group.add_argument("--config", metavar="FILE|paper",
                       help="a TOML configuration file, or a preset name (default, paper)")
    group.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                       help="override one parameter (repeatable); see 'vorslam config --dump'")


def config_from_args(args: argparse.Namespace):  # -> vorslam.config.Config
    """The configuration given by ``--config`` and ``--set``."""
    from vorslam.config import resolve_config

    return resolve_config(getattr(args, "config", None), list(getattr(args, "set", []) or []))
