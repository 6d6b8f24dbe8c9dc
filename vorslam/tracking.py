"""Tracking-loss detection: when the scans stop tying the robot to the map.

A SLAM run loses track when the scans no longer constrain where the robot is relative to
the map built so far: the laser odometry fails scan after scan (too few points in range,
too few inliers, a registration that slid away), the sensor falls silent while the robot
moves, or the robot is carried somewhere else (a "kidnap"). Zhang et al. ("Map
construction and recovery method based on RTK-aided monocular vision", Navigation
Positioning and Timing, 2020) keep the map made before such a loss and start a new one;
this module only decides *when*. :class:`TrackingMonitor` is fed one scan at a time and
reports a :class:`TrackingLoss` for:

``odometry_failed``
    ``max_failed_scans`` scans in a row whose laser odometry failed
    (:attr:`vorslam.odometry.OdometryResult.failed`: every start failed or was implausible)
    or that have fewer than ``min_points`` points. Reported at the first scan of the run.
``scan_gap``
    a scan more than ``max_scan_gap`` s after the previous one, and more than
    ``scan_gap_ratio`` times the median period of the last ``gap_window`` scans (real logs
    are often thinned to one scan per metre, seconds apart), while the wheel odometry moved
    at least ``gap_min_motion`` m (a robot that stood still lost nothing). Reported at the
    first scan after the gap; with the relative test on, not before three periods are known.
``kidnap``
    the registration contradicts the prediction far beyond both their covariances: the
    difference ``d`` between the registered pose and the wheel-odometry guess, with
    ``S`` the registration's covariance (scaled as the laser odometry scales it; a
    degenerate direction left free) plus the guess's, has ``dᵀ S⁻¹ d > kidnap_chi2`` on
    scans in a row, ``kidnap_confirm_scans`` of which are *confirming*: ``d`` at least
    ``kidnap_min_offset_xy`` or ``kidnap_min_offset_theta`` (a real log's odometry can jump
    by more than its covariance says, not by a kidnap's metres and tens of degrees) and a
    registration good in itself (converged or slid far from its start, at least
    ``kidnap_min_inlier_ratio`` of the points paired: a poor one contradicts the odometry
    by chance). Reported at the first contradicting scan of the run.

After a loss the monitor is *lost* until a scan registers again (or, without laser
odometry, has enough points); while lost it reports no further ``odometry_failed`` or
``kidnap`` (they are the same loss), but a gap is always reported. Each test is off when
its threshold is 0. Pure: no I/O; the same scans give the same reports.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from vorslam.geometry import compose, inverse, relative, rotation
from vorslam.odometry import (
    UNCONSTRAINED_VARIANCE,
    LaserOdometryConfig,
    OdometryResult,
    guess_covariance,
)
from vorslam.params import param

ODOMETRY_FAILED = "odometry_failed"
SCAN_GAP = "scan_gap"
KIDNAP = "kidnap"
REASONS = (ODOMETRY_FAILED, SCAN_GAP, KIDNAP)

_GAP_HISTORY = 3
"""Periods seen before the relative gap test judges (the first scans of a thinned log are
seconds apart too)."""

_TRUSTED_OUTCOMES = (None, "degenerate", "large_correction")
"""Registration outcomes whose pose is worth testing against the prediction: converged (a
degenerate one along the directions it constrains), or slid far from its start — what a
scan taken somewhere else than predicted does."""


@dataclass(frozen=True)
class TrackingConfig:
    """Tracking-loss detection: laser odometry failing, scan gaps, kidnaps."""

    enabled: bool = param(True, unit="", doc="detect tracking losses (beyond the paper)")
    max_failed_scans: int = param(
        10, unit="scans", min=0,
        doc="a loss after this many scans in a row whose laser odometry failed or that had "
            "too few points (0 = off; the simulated loop world has runs of 5)")
    min_points: int = param(
        20, unit="points", min=0,
        doc="a scan with fewer points counts as a failed scan (the laser odometry's own "
            "min_points)")
    max_scan_gap: float = param(
        1.0, unit="s", min=0.0,
        doc="a loss when a scan comes more than this after the previous one ... (0 = off)")
    scan_gap_ratio: float = param(
        5.0, unit="", min=0.0,
        doc="... and more than this times the median period of the recent scans (thinned "
            "logs keep one scan per metre, seconds apart; 0 = no relative test)")
    gap_window: int = param(20, unit="scans", min=1,
                            doc="the median period is taken over this many recent scans")
    gap_min_motion: float = param(
        0.5, unit="m", min=0.0,
        doc="... and the wheel odometry moved at least this far during the gap (a robot "
            "standing still lost nothing; logs without odometry: always)")
    kidnap_chi2: float = param(
        30.66, unit="", min=0.0,
        doc="a kidnap when the registration differs from the wheel-odometry guess by a "
            "chi-square(3) above this (30.66: probability 1e-6; undisturbed simulated runs "
            "stay below 4, the Intel log below 21; 0 = off) ...")
    kidnap_min_offset_xy: float = param(
        1.0, unit="m", min=0.0,
        doc="... and by at least this much translation ...")
    kidnap_min_offset_theta: float = param(
        math.radians(20.0), unit="rad", min=0.0,
        doc="... or this much heading (beyond what wheel odometry errs by in a step: the "
            "MIT CSAIL log's odometry jumps up to 19 deg and 0.63 m, which the chi-square "
            "alone calls kidnaps) ...")
    kidnap_confirm_scans: int = param(
        2, unit="scans", min=1,
        doc="... on this many scans in a row (a carried robot stays off the map; a wrong "
            "registration seldom repeats)")
    kidnap_min_inlier_ratio: float = param(
        0.5, unit="", min=0.0, max=1.0,
        doc="only registrations pairing at least this fraction of the scan are tested (the "
            "Freiburg campus log's contradicting ones pair 14-49 %)")


@dataclass(frozen=True)
class TrackingLoss:
    """One tracking loss.

    Attributes:
        step: index of the scan where tracking was lost (the first failed scan, the first
            scan after the gap, the first contradicting scan).
        timestamp: that scan's timestamp, s.
        reason: ``odometry_failed``, ``scan_gap`` or ``kidnap``.
        detected_step: index of the scan at which the loss was decided (>= ``step``).
        detail: one line for people.
        statistic: the number the test compared (failed scans, gap s, chi-square).
    """

    step: int
    timestamp: float
    reason: str
    detected_step: int
    detail: str
    statistic: float

    def as_dict(self) -> dict:
        """For ``summary.json``."""
        return {"step": int(self.step), "timestamp": float(self.timestamp),
                "reason": self.reason, "detected_step": int(self.detected_step),
                "detail": self.detail}


def registration_innovation(result: OdometryResult, wheel_increment: np.ndarray,
                            config: LaserOdometryConfig) -> tuple[float, np.ndarray] | None:
    """``(chi2, d)``: the registered pose against the wheel-odometry guess of one laser
    odometry step. ``d (3,)`` is the registered pose seen from the guess (m, m, rad, the
    guess's frame); ``chi2 = dᵀ S⁻¹ d`` with ``S`` the registration's covariance times
    ``config.covariance_scale`` (its weakest direction left free when degenerate, as the
    laser odometry does) plus the guess's (:func:`vorslam.odometry.guess_covariance`).
    None when there is no registration or it has no covariance."""
    registration = result.registration
    if registration is None or not np.isfinite(registration.covariance).all():
        return None
    wheel_increment = np.asarray(wheel_increment, dtype=float)
    previous = compose(result.pose, inverse(result.increment))
    guess = compose(previous, wheel_increment)
    d = relative(guess, registration.pose)
    frame = np.eye(3)
    frame[:2, :2] = rotation(-guess[2])
    covariance = config.covariance_scale * frame @ registration.covariance @ frame.T
    if registration.degenerate:
        _, directions = np.linalg.eigh(covariance)
        weak = directions[:, -1]
        covariance = covariance + UNCONSTRAINED_VARIANCE * np.outer(weak, weak)
    innovation = 0.5 * (covariance + covariance.T) + guess_covariance(config, wheel_increment)
    return float(d @ np.linalg.solve(innovation, d)), d


class TrackingMonitor:
    """Feed it every scan (:meth:`update`); it says when tracking was lost.

    Args:
        config: the detection thresholds.
        odometry_config: the laser odometry's parameters (the guess covariance and the
            covariance scale of the kidnap test).
    """

    def __init__(self, config: TrackingConfig | None = None,
                 odometry_config: LaserOdometryConfig | None = None) -> None:
        self.config = config if config is not None else TrackingConfig()
        self.odometry_config = (odometry_config if odometry_config is not None
                                else LaserOdometryConfig())
        self.losses: list[TrackingLoss] = []
        self.lost = False
        self._last_timestamp: float | None = None
        self._periods: deque[float] = deque(maxlen=self.config.gap_window)
        self._failed_run: list[tuple[int, float, str]] = []
        self._kidnap_run: list[tuple[int, float, float, np.ndarray, bool]] = []

    def update(
        self,
        step: int,
        timestamp: float,
        num_points: int,
        odometry: OdometryResult | None = None,
        wheel_increment: np.ndarray | None = None,
    ) -> TrackingLoss | None:
        """Take one scan and return the loss it reveals, if any.

        Args:
            step: the scan's index.
            timestamp: its timestamp, s.
            num_points: its valid points.
            odometry: its laser-odometry step, or None when laser odometry does not run.
            wheel_increment: ``(3,)`` wheel-odometry motion since the previous scan
                (previous robot frame, m, rad), or None when the log has none.
        """
        cfg = self.config
        if not cfg.enabled:
            return None
        loss = self._gap(step, timestamp, wheel_increment)
        failed = num_points < cfg.min_points or (odometry is not None and odometry.failed)
        registered = not failed and (odometry is None or odometry.registration is not None)
        if loss is None:
            loss = self._kidnap(step, timestamp, odometry, wheel_increment)
        if loss is None:
            loss = self._failures(step, timestamp, failed, odometry, num_points)
        if loss is not None:
            self.lost = True
            self.losses.append(loss)
        elif registered and self.lost:
            self.lost = False
        return loss

    # ------------------------------------------------------------------ saving

    def state_dict(self) -> dict[str, np.ndarray]:
        """The monitor's whole state as plain arrays (for ``--save``)."""
        losses = self.losses
        failed = self._failed_run
        kidnap = self._kidnap_run
        return {
            "loss_steps": np.array([[x.step, x.detected_step] for x in losses],
                                   dtype=np.int64).reshape(-1, 2),
            "loss_numbers": np.array([[x.timestamp, x.statistic] for x in losses],
                                     dtype=float).reshape(-1, 2),
            "loss_text": np.array([[x.reason, x.detail] for x in losses],
                                  dtype=str).reshape(-1, 2),
            "lost": np.array(self.lost),
            "last_timestamp": np.array(np.nan if self._last_timestamp is None
                                       else self._last_timestamp),
            "periods": np.array(self._periods, dtype=float),
            "failed_steps": np.array([f[0] for f in failed], dtype=np.int64),
            "failed_times": np.array([f[1] for f in failed], dtype=float),
            "failed_why": np.array([f[2] for f in failed], dtype=str),
            "kidnap_steps": np.array([k[0] for k in kidnap], dtype=np.int64),
            "kidnap_numbers": np.array([[k[1], k[2], *k[3]] for k in kidnap],
                                       dtype=float).reshape(-1, 5),
            "kidnap_trusted": np.array([k[4] for k in kidnap], dtype=bool),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Continue from a :meth:`state_dict` (the configuration stays this monitor's)."""
        self.losses = [
            TrackingLoss(int(steps[0]), float(numbers[0]), str(text[0]), int(steps[1]),
                         str(text[1]), float(numbers[1]))
            for steps, numbers, text in zip(state["loss_steps"], state["loss_numbers"],
                                            state["loss_text"], strict=True)]
        self.lost = bool(state["lost"])
        last = float(state["last_timestamp"])
        self._last_timestamp = None if math.isnan(last) else last
        self._periods = deque((float(v) for v in state["periods"]),
                              maxlen=self.config.gap_window)
        self._failed_run = [(int(a), float(b), str(c)) for a, b, c in zip(
            state["failed_steps"], state["failed_times"], state["failed_why"], strict=True)]
        self._kidnap_run = [
            (int(a), float(n[0]), float(n[1]), np.array(n[2:5]), bool(t)) for a, n, t in zip(
                state["kidnap_steps"], state["kidnap_numbers"], state["kidnap_trusted"],
                strict=True)]

    # ------------------------------------------------------------------ the tests

    def _gap(self, step: int, timestamp: float, wheel: np.ndarray | None) -> TrackingLoss | None:
        cfg = self.config
        previous, self._last_timestamp = self._last_timestamp, timestamp
        if previous is None or not timestamp > previous:
            return None  # the first scan, or a clock that does not move (no gap to see)
        gap = timestamp - previous
        median = float(np.median(self._periods)) if self._periods else None
        self._periods.append(gap)
        if not cfg.max_scan_gap > 0 or gap <= cfg.max_scan_gap:
            return None
        if cfg.scan_gap_ratio > 0:
            if len(self._periods) <= min(_GAP_HISTORY, cfg.gap_window):
                return None  # too few periods yet to know the log's own rhythm
            if gap <= cfg.scan_gap_ratio * median:
                return None
        moved = None if wheel is None else math.hypot(float(wheel[0]), float(wheel[1]))
        if moved is not None and moved < cfg.gap_min_motion:
            return None
        self._failed_run.clear()
        self._kidnap_run.clear()
        period = "" if median is None else f", median period {median:.3g} s"
        motion = "" if moved is None else f", the odometry moved {moved:.2f} m"
        return TrackingLoss(step, timestamp, SCAN_GAP, step,
                            f"{gap:.3g} s without scans{period}{motion}", gap)

    def _kidnap(self, step: int, timestamp: float, odometry: OdometryResult | None,
                wheel: np.ndarray | None) -> TrackingLoss | None:
        cfg = self.config
        tested = None
        if cfg.kidnap_chi2 > 0 and odometry is not None and wheel is not None:
            tested = registration_innovation(odometry, wheel, self.odometry_config)
        if tested is None or not tested[0] > cfg.kidnap_chi2:
            self._kidnap_run.clear()
            return None
        registration = odometry.registration
        confirms = (self._large(tested[1]) and registration.failure in _TRUSTED_OUTCOMES
                    and registration.inlier_ratio >= cfg.kidnap_min_inlier_ratio)
        self._kidnap_run.append((step, timestamp, tested[0], tested[1], confirms))
        confirming = [entry for entry in self._kidnap_run if entry[4]]
        if len(confirming) < cfg.kidnap_confirm_scans or self.lost:
            return None
        # Contradicting scans too poor or too small to confirm a kidnap (a registration that
        # slid halfway) still say where it began.
        first_step, first_time = self._kidnap_run[0][:2]
        _, _, chi2, d, _ = confirming[0]
        run = len(self._kidnap_run)
        self._kidnap_run.clear()
        self._failed_run.clear()
        return TrackingLoss(
            first_step, first_time, KIDNAP, step,
            f"the scan contradicts the odometry by ({d[0]:.2f} m, {d[1]:.2f} m, "
            f"{math.degrees(d[2]):.1f} deg): chi-square {chi2:.1f} > {cfg.kidnap_chi2:g}, "
            f"{run} scans in a row", chi2)

    def _large(self, d: np.ndarray) -> bool:
        """Whether a registration ``d`` (3,) off the guess is as far off as a kidnap."""
        cfg = self.config
        return (math.hypot(float(d[0]), float(d[1])) >= cfg.kidnap_min_offset_xy
                or abs(float(d[2])) >= cfg.kidnap_min_offset_theta)

    def _failures(self, step: int, timestamp: float, failed: bool,
                  odometry: OdometryResult | None, num_points: int) -> TrackingLoss | None:
        cfg = self.config
        if not failed:
            self._failed_run.clear()
            return None
        if num_points < cfg.min_points:
            why = "too_few_points"
        elif odometry is not None and odometry.registration is not None:
            # a usable outcome (converged, degenerate) failed only by differing from the guess
            failure = odometry.registration.failure
            why = "implausible" if failure in (None, "degenerate") else failure
        else:
            why = "failed"
        self._failed_run.append((step, timestamp, why))
        if not cfg.max_failed_scans or len(self._failed_run) < cfg.max_failed_scans or self.lost:
            return None
        first_step, first_time, _ = self._failed_run[0]
        counts: dict[str, int] = {}
        for _, _, reason in self._failed_run:
            counts[reason] = counts.get(reason, 0) + 1
        reasons = ", ".join(f"{k} x{v}" for k, v in sorted(counts.items()))
        run = len(self._failed_run)
        self._failed_run.clear()
        return TrackingLoss(first_step, first_time, ODOMETRY_FAILED, step,
                            f"laser odometry failed on {run} scans in a row ({reasons})",
                            float(run))
