"""What every estimator's front end shares (the EKF pipeline and the particle filters):
the per-corner decisions of ``associations.csv``, the row and step records, the stage
timer, the corner extraction of a scan and the pending-motion rule. Kept apart from
:mod:`vorslam.pipeline` so that the particle filters do not depend on the EKF's SLAM
class."""

from __future__ import annotations

import time
from array import array
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

import segmentation
from vorslam.association import Observations
from vorslam.ekf import motion_noise
from vorslam.geometry import compose, compose_with_covariance
from vorslam.scan import Scan

# Per-observation decisions (docs/method.md section 5, associations.csv).
MATCHED = "matched"
NEW = "new"
REJECTED = "rejected"
# A corner whose gate holds two or more features that pass every check and that the joint
# test cannot tell apart: neither matched nor made a feature (decided by a later scan).
DEFERRED = "deferred"
RETRACTED = "retracted"  # set at the end of a run, by the final solve (associations.csv)

@dataclass
class FeatureInfo:
    """What the map knows of a feature besides its EKF estimate."""

    kind: str
    angle: float
    angle_var: float
    created: int
    last_seen: int
    observations: int = 1
    label: int = -1  # oracle association only: the true corner it was made from

    # The fused angle's std never drops below this: the walls seen from different places
    # are not independent measurements of one angle (partial views, different wall parts).
    ANGLE_STD_FLOOR = float(np.deg2rad(2.0))

    def fuse_angle(self, angle: float, angle_var: float) -> None:
        """Fold one observed opening angle into the descriptor (inverse-variance mean)."""
        floor = self.ANGLE_STD_FLOOR**2
        var_obs = max(angle_var, floor)
        gain = self.angle_var / (self.angle_var + var_obs)
        self.angle += gain * (angle - self.angle)
        self.angle_var = max((1.0 - gain) * self.angle_var, floor)


@dataclass
class AssociationRow:
    """The final decision on one observed corner (one row of ``associations.csv``)."""

    obs: int
    z: np.ndarray  # (3,) robot frame
    kind: str
    angle: float
    nn: int = -1
    chosen: int = -1
    decision: str = REJECTED
    d2: float = float("nan")
    vs: float = float("nan")
    vb: float = float("nan")
    check: str = ""
    reason: str = ""
    extra: dict[str, float] = field(default_factory=dict)


@dataclass
class StepRecord:
    """What one step did (robot pose after the step, world frame)."""

    index: int
    timestamp: float
    stamp: str
    pose: np.ndarray
    pose_covariance: np.ndarray
    skipped: bool
    associations: list[AssociationRow] = field(default_factory=list)
    features: int = 0


class StageTimer:
    """Durations per named stage (s), for the summary's median and p95: wall clock by
    default, or any other ``clock`` (``time.process_time``: the process's CPU time, which
    a shared machine's load does not inflate)."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        # array('d'): 8 bytes a duration rather than 32 for a list of floats (11 stages
        # per scan: 4.8 -> 1.2 MB on the whole Intel log).
        self.durations: dict[str, array] = defaultdict(lambda: array("d"))
        self.clock = clock

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = self.clock()
        try:
            yield
        finally:
            self.durations[stage].append(self.clock() - start)

    def summary(self) -> dict[str, dict[str, float]]:
        """Per stage: calls, median and p95 in ms, total in s."""
        out = {}
        for stage, values in self.durations.items():
            arr = np.asarray(values)
            out[stage] = {"calls": int(arr.size), "median_ms": float(np.median(arr) * 1e3),
                          "p95_ms": float(np.percentile(arr, 95) * 1e3),
                          "total_s": float(arr.sum())}
        return out


def extract_observations(scan: Scan, config) -> tuple[np.ndarray, Observations]:
    """docs/method.md step 2 (package segmentation): the scan's usable points ``(N, 2)`` and its
    corners as :class:`Observations`, both in the robot frame; ``config`` is the
    segmentation section."""
    extraction = segmentation.extract(scan, config)
    corners = extraction.corners
    if len(corners) == 0:
        return extraction.points, Observations.empty()
    # The opening angle is the difference of the two walls' directions: its variance is
    # the sum of theirs (disjoint points, independent fits).
    alpha_var = extraction.segments.cov[:, 1, 1]
    angle_var = alpha_var[corners.segments[:, 0]] + alpha_var[corners.segments[:, 1]]
    return extraction.points, Observations(corners.features, corners.cov,
                                           corners.kind.astype("<U7"), corners.angle,
                                           angle_var)


def take_pending_motion(pending: np.ndarray, pending_cov: np.ndarray, increment: np.ndarray,
                        covariance: np.ndarray | None, config, simulated: bool,
                        laser_odometry: bool) -> tuple[np.ndarray, np.ndarray, bool]:
    """Add one scan's motion ``increment`` ``(3,)`` (and, from laser odometry, its
    covariance) to the motion pending since the last processed scan (that scan's robot
    frame); returns the pending motion, its covariance and whether the robot moved enough
    (``pipeline.min_translation`` / ``min_rotation``) for the scan to be processed. When it
    did, the covariance is the prediction's noise: the chained laser-odometry covariance,
    or the motion model's (:func:`vorslam.ekf.motion_noise`)."""
    if covariance is None:
        pending = compose(pending, increment)
    else:
        pending, pending_cov = compose_with_covariance(pending, pending_cov, increment,
                                                       covariance)
    cfg = config.pipeline
    if (np.hypot(pending[0], pending[1]) < cfg.min_translation
            and abs(pending[2]) < cfg.min_rotation):
        return pending, pending_cov, False
    if not laser_odometry:
        pending_cov = motion_noise(config.ekf, pending, simulated)
    return pending, pending_cov, True


Oracle = Callable[[int, np.ndarray], np.ndarray]
"""Simulator truth for tests: ``oracle(scan_index, corners_robot (m, 2)) -> labels (m,)``,
the true corner id of every observed corner or -1."""
