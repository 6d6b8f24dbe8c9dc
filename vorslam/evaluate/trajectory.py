"""Trajectory error: SE(2)-aligned ATE, robot-pose NEES over time, and the Kümmerle et al.
(2009) relative (relations) metric."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vorslam.geometry import compose, inverse, relative, wrap_angle


def match_times(
    times_a: np.ndarray, times_b: np.ndarray, max_dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` pairing each time of ``a`` with the nearest of ``b`` within
    ``max_dt`` s.

    ``times_b`` need not be sorted. Each ``a`` gets at most one partner (several ``a`` may
    share a ``b`` only if they are within ``max_dt`` of it).
    """
    times_a = np.asarray(times_a, dtype=float)
    times_b = np.asarray(times_b, dtype=float)
    if len(times_a) == 0 or len(times_b) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    order = np.argsort(times_b, kind="stable")
    sorted_b = times_b[order]
    pos = np.clip(np.searchsorted(sorted_b, times_a), 1, len(sorted_b) - 1) \
        if len(sorted_b) > 1 else np.zeros(len(times_a), dtype=int)
    left = np.maximum(pos - 1, 0)
    choose_left = np.abs(times_a - sorted_b[left]) <= np.abs(times_a - sorted_b[pos])
    nearest = np.where(choose_left, left, pos)
    ok = np.abs(times_a - sorted_b[nearest]) <= max_dt
    return np.flatnonzero(ok), order[nearest[ok]]


def align_se2(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The rigid 2D transform ``T (3,)`` minimising ``Σ |T ⊕ p_est − p_ref|²`` over positions.

    Least squares on the positions of ``(N, 3)`` poses (Umeyama without scale); headings
    follow the rotation. Needs N ≥ 2 distinct positions (else only a translation).
    """
    p = np.asarray(estimate, dtype=float)[:, :2]
    q = np.asarray(reference, dtype=float)[:, :2]
    if len(p) == 0:
        return np.zeros(3)
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    a, b = p - mp, q - mq
    h = a.T @ b
    theta = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    if len(p) < 2 or not np.isfinite(theta):
        theta = 0.0
    c, s = np.cos(theta), np.sin(theta)
    t = mq - np.array([c * mp[0] - s * mp[1], s * mp[0] + c * mp[1]])
    return np.array([t[0], t[1], theta])


@dataclass(frozen=True)
class TrajectoryError:
    """Absolute trajectory error after alignment (m, rad) over ``count`` matched poses."""

    rmse: float
    mean: float
    median: float
    max: float
    final: float
    heading_rmse: float
    final_heading: float
    count: int
    alignment: tuple[float, float, float]

    def as_dict(self) -> dict[str, float | int | list[float]]:
        """Plain-JSON form."""
        return {
            "ate_rmse_m": self.rmse, "ate_mean_m": self.mean, "ate_median_m": self.median,
            "ate_max_m": self.max, "final_error_m": self.final,
            "heading_rmse_deg": float(np.rad2deg(self.heading_rmse)),
            "final_heading_error_deg": float(np.rad2deg(self.final_heading)),
            "poses": self.count, "alignment": list(self.alignment),
        }


def absolute_trajectory_error(
    estimate: np.ndarray, reference: np.ndarray, align: bool = True
) -> TrajectoryError:
    """ATE of ``(N, 3)`` estimated poses against ``(N, 3)`` reference poses (same order).

    With ``align`` the estimate is first moved by the SE(2) transform that fits it best
    (:func:`align_se2`), the usual convention; the final error is the last pose's.
    """
    estimate = np.asarray(estimate, dtype=float)
    reference = np.asarray(reference, dtype=float)
    if len(estimate) == 0:
        nan = float("nan")
        return TrajectoryError(nan, nan, nan, nan, nan, nan, nan, 0, (0.0, 0.0, 0.0))
    transform = align_se2(estimate, reference) if align else np.zeros(3)
    moved = compose(transform, estimate)
    position_error = np.hypot(*(moved[:, :2] - reference[:, :2]).T)
    heading_error = np.abs(wrap_angle(moved[:, 2] - reference[:, 2]))
    return TrajectoryError(
        rmse=float(np.sqrt(np.mean(position_error**2))),
        mean=float(position_error.mean()),
        median=float(np.median(position_error)),
        max=float(position_error.max()),
        final=float(position_error[-1]),
        heading_rmse=float(np.sqrt(np.mean(heading_error**2))),
        final_heading=float(heading_error[-1]),
        count=len(estimate),
        alignment=tuple(float(v) for v in transform),
    )


def pose_nees(estimate: np.ndarray, covariance: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """NEES ``(N,)`` of ``(N, 3)`` poses with ``(N, 3, 3)`` covariances against the truth.

    No alignment: the estimate and the truth must share their world frame (the filter
    starts at the first odometry pose, which the simulator makes the true first pose).
    Steps with a singular covariance give NaN.
    """
    error = np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float)
    error[:, 2] = wrap_angle(error[:, 2])
    cov = np.asarray(covariance, dtype=float)
    out = np.full(len(error), np.nan)
    good = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1) & (np.linalg.det(cov) > 0)
    if good.any():
        solved = np.linalg.solve(cov[good], error[good][..., None])[..., 0]
        out[good] = np.einsum("ni,ni->n", error[good], solved)
    return out


@dataclass(frozen=True)
class RelationsError:
    """Kümmerle et al. (2009) relative error over ``used`` of ``total`` relations."""

    translational: np.ndarray  # (K,) m
    rotational: np.ndarray  # (K,) rad
    consecutive: np.ndarray  # (K,) bool: both ends are adjacent scans of the trajectory
    used: int
    total: int

    @staticmethod
    def _stats(values: np.ndarray, scale: float) -> dict[str, float]:
        if len(values) == 0:
            return {"mean": float("nan"), "std": float("nan"), "sq_mean": float("nan"),
                    "sq_std": float("nan"), "count": 0}
        scaled = values * scale
        return {"mean": float(scaled.mean()), "std": float(scaled.std()),
                "sq_mean": float((scaled**2).mean()), "sq_std": float((scaled**2).std()),
                "count": len(values)}

    def as_dict(self) -> dict[str, object]:
        """Plain-JSON form: translational m and rotational deg, overall, consecutive and long."""
        deg = float(np.rad2deg(1.0))
        out: dict[str, object] = {"relations_used": self.used, "relations_total": self.total}
        for name, mask in (("all", np.ones_like(self.consecutive)),
                           ("consecutive", self.consecutive), ("long", ~self.consecutive)):
            out[name] = {"translational_m": self._stats(self.translational[mask], 1.0),
                         "rotational_deg": self._stats(self.rotational[mask], deg)}
        return out


def relations_error(
    times: np.ndarray, poses: np.ndarray, relations: np.ndarray, max_dt: float = 0.001
) -> RelationsError:
    """The relative error of a trajectory ``(N,)`` times, ``(N, 3)`` poses against relations.

    A relation ``(t1, t2, δ_true)`` is used when both timestamps match a trajectory pose
    within ``max_dt`` s; its error is ``⊖δ_true ⊕ δ_est`` with ``δ_est = ⊖x(t1) ⊕ x(t2)``:
    the translational part's norm and the absolute rotational part.
    """
    times = np.asarray(times, dtype=float)
    poses = np.asarray(poses, dtype=float)
    relations = np.asarray(relations, dtype=float).reshape(-1, 5)
    i1_rel, i1_traj = match_times(relations[:, 0], times, max_dt)
    i2_rel, i2_traj = match_times(relations[:, 1], times, max_dt)
    first = dict(zip(i1_rel.tolist(), i1_traj.tolist(), strict=True))
    second = dict(zip(i2_rel.tolist(), i2_traj.tolist(), strict=True))
    used = sorted(set(first) & set(second))
    if not used:
        empty = np.zeros(0)
        return RelationsError(empty, empty, np.zeros(0, dtype=bool), 0, len(relations))
    a = np.array([first[k] for k in used])
    b = np.array([second[k] for k in used])
    estimated = relative(poses[a], poses[b])
    true = np.column_stack((relations[used, 2], relations[used, 3], relations[used, 4]))
    error = compose(inverse(true), estimated)
    return RelationsError(
        translational=np.hypot(error[:, 0], error[:, 1]),
        rotational=np.abs(wrap_angle(error[:, 2])),
        consecutive=np.abs(a - b) == 1,
        used=len(used),
        total=len(relations),
    )
