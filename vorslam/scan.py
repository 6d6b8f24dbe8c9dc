"""The laser scan as every reader delivers it and the SLAM pipeline consumes it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vorslam.geometry import transform_points


@dataclass(frozen=True, eq=False)
class Scan:
    """One laser scan with its odometry.

    Attributes:
        index: 0-based index of the scan in its log (the ``step`` of every output file).
        timestamp: scan time, s (CARMEN: the ``ipc_timestamp``).
        stamp: the timestamp exactly as written in the log, so outputs keep all its digits.
        angles: ``(N,)`` beam angles in the laser frame, rad.
        ranges: ``(N,)`` measured ranges, m (meaningless where ``valid`` is False).
        valid: ``(N,)`` True where the beam returned a point (inside the sensor's limits).
        odometry: ``(3,)`` robot pose ``(x, y, theta)`` in the odometry frame (m, rad), or None.
        laser_pose: ``(3,)`` laser pose on the robot (m, rad).
        max_range: the sensor's maximum range, m (readings at or above it are "no return").
        min_range: the sensor's minimum range, m.
        sensor: the sensor model name the log implies (``"urg04lx"`` or ``"sick"``).
    """

    index: int
    timestamp: float
    angles: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    odometry: np.ndarray | None = None
    laser_pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    max_range: float = 4.0
    min_range: float = 0.02
    sensor: str = "urg04lx"
    stamp: str = ""

    def __post_init__(self) -> None:
        n = len(self.ranges)
        if len(self.angles) != n or len(self.valid) != n:
            raise ValueError(
                f"scan {self.index}: angles ({len(self.angles)}), ranges ({n}) and "
                f"valid ({len(self.valid)}) must have the same length"
            )
        if not self.stamp:
            object.__setattr__(self, "stamp", repr(float(self.timestamp)))

    @property
    def num_beams(self) -> int:
        """Number of beams, valid or not."""
        return len(self.ranges)

    def points_laser(self) -> np.ndarray:
        """The valid returns as ``(M, 2)`` points in the laser frame, m."""
        r = self.ranges[self.valid]
        a = self.angles[self.valid]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))

    def points_robot(self) -> np.ndarray:
        """The valid returns as ``(M, 2)`` points in the robot frame, m."""
        return transform_points(self.laser_pose, self.points_laser())

    def with_ranges(self, ranges: np.ndarray, valid: np.ndarray) -> Scan:
        """A copy with other ranges and validity (for noise studies and robustness tests)."""
        return Scan(
            index=self.index, timestamp=self.timestamp, angles=self.angles, ranges=ranges,
            valid=valid, odometry=self.odometry, laser_pose=self.laser_pose,
            max_range=self.max_range, min_range=self.min_range, sensor=self.sensor,
            stamp=self.stamp,
        )
