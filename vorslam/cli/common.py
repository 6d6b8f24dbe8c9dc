"""Options shared by several commands: log reading (DESIGN section 5) and configuration."""

from __future__ import annotations

import argparse

from vorslam.io.options import LogOptions


def _pose_triplet(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,THETA (m, m, rad), got {text!r}")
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
    group.add_argument("--laser-pose", type=_pose_triplet, metavar="X,Y,THETA",
                       help="laser pose on the robot (m, m, rad), overriding the log's")
    group.add_argument("--max-range", type=_positive, metavar="R",
                       help="sensor maximum range (m), overriding the log's; readings at or "
                            "above it are 'no return'")
    group.add_argument("--scan-topic", metavar="TOPIC",
                       help="ROS bags: the sensor_msgs/LaserScan topic (default: the only one)")
    group.add_argument("--odom-topic", metavar="TOPIC",
                       help="ROS bags: the nav_msgs/Odometry topic (default: no odometry)")


def log_options(args: argparse.Namespace) -> LogOptions:
    """The :class:`LogOptions` given on the command line."""
    return LogOptions(
        lenient=bool(getattr(args, "lenient", False)),
        time_from_index=getattr(args, "time_from_index", None),
        laser_pose=getattr(args, "laser_pose", None),
        max_range=getattr(args, "max_range", None),
        scan_topic=getattr(args, "scan_topic", None),
        odom_topic=getattr(args, "odom_topic", None),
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
