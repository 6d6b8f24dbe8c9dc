"""Options every log reader accepts (docs/method.md section 5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vorslam.errors import ConfigError


@dataclass(frozen=True)
class LogOptions:
    """How to read a log.

    Attributes:
        lenient: skip and count malformed lines instead of raising at the first one.
        time_from_index: if set, stamp scan k with ``k * time_from_index`` seconds
            (for logs whose timestamps are all zero or constant).
        laser_pose: ``(x, y, theta)`` of the laser on the robot (m, rad), overriding the log's.
        max_range: the sensor's maximum range (m), overriding the log's; readings at or
            above it are "no return".
        scan_topic: ROS bags: the ``sensor_msgs/LaserScan`` topic (default: the only one).
        odom_topic: ROS bags: the ``nav_msgs/Odometry`` topic (default: the bag's only
            one; ``"none"``: no odometry).
        fix_topic: ROS bags: the ``sensor_msgs/NavSatFix`` topic of GPS fixes (default:
            the bag's only one; ``"none"``: no fixes).
        wheel_radius: URG-04LX "mines" logs: wheel radius, m.
        half_axle: URG-04LX "mines" logs: half the distance between the wheels, m.
        ticks_per_degree: URG-04LX "mines" logs: encoder ticks per wheel degree. The data's
            README gives degrees = ticks × 180 / 2000 together with BreezySLAM's wheel
            formulas, which double both the distance (R (φl + φr) instead of its half) and
            the turn; with the physical formulas that is 2000 / 360 ticks per degree, and
            scan matching on the log agrees (it measured 1.9× the motion of 2000 / 180).
    """

    lenient: bool = False
    time_from_index: float | None = None
    laser_pose: tuple[float, float, float] | None = None
    max_range: float | None = None
    scan_topic: str | None = None
    odom_topic: str | None = None
    fix_topic: str | None = None
    wheel_radius: float = 0.077
    half_axle: float = 0.165
    ticks_per_degree: float = 2000.0 / 360.0

    def __post_init__(self) -> None:
        if self.laser_pose is not None and not (
                len(self.laser_pose) == 3 and np.isfinite(np.asarray(self.laser_pose,
                                                                     dtype=float)).all()):
            raise ConfigError("laser_pose", f"expected three finite numbers (x, y, theta), "
                                            f"got {self.laser_pose!r}")

    def laser_pose_array(self) -> np.ndarray | None:
        """The laser-pose override as a ``(3,)`` array, or None."""
        return None if self.laser_pose is None else np.asarray(self.laser_pose, dtype=float)
