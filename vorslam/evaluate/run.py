"""Scores of a run's estimate against simulator truth, benchmark relations or a reference
trajectory: pure functions on arrays that return result objects (what ``vorslam eval``
prints and writes to ``eval.json``; the files are read by the caller, see
:mod:`vorslam.io.runs`).

Trajectories are given as ``(N,)`` timestamps (s) and ``(N, 3)`` planar poses
``(x, y, theta)`` (world frame, m, rad); poses are paired by timestamp within ``max_dt``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vorslam.chi2 import chi2_ppf
from vorslam.errors import VorSLAMError
from vorslam.evaluate.association import (
    AssociationAccuracy,
    association_accuracy,
    label_observations,
)
from vorslam.evaluate.trajectory import (
    RelationsError,
    TrajectoryError,
    absolute_trajectory_error,
    match_times,
    pose_nees,
    relations_error,
)

TRUTH_MAX_DT = 1e-6
"""s: a simulated run and its ground truth share their timestamps exactly."""


class EvaluationError(VorSLAMError):
    """The estimate and the data it is scored against have nothing in common (no pose
    matched, steps beyond the truth, pairing by order with different lengths)."""


@dataclass(frozen=True)
class Consistency:
    """Robot-pose NEES over the matched steps (3 degrees of freedom).

    Attributes:
        nees: ``(K,)`` NEES per matched pose (NaN where the covariance is singular).
    """

    nees: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form: mean, median, fraction inside the 95 % band of χ²(3)."""
        finite = self.nees[np.isfinite(self.nees)]
        low, high = chi2_ppf(0.025, 3), chi2_ppf(0.975, 3)
        return {
            "nees_mean": float(finite.mean()) if len(finite) else None,
            "nees_median": float(np.median(finite)) if len(finite) else None,
            "fraction_inside_95": float(np.mean((finite > low) & (finite < high)))
            if len(finite) else None,
            "expected_mean": 3.0,
            "steps": int(len(finite)),
        }


@dataclass(frozen=True)
class TruthEvaluation:
    """A run scored against a simulation's truth.

    Attributes:
        trajectory: the SE(2)-aligned ATE over the poses matched by timestamp.
        consistency: the robot-pose NEES, when covariances were given.
        association: association accuracy, when association rows and true corners were
            given.
    """

    trajectory: TrajectoryError
    consistency: Consistency | None = None
    association: AssociationAccuracy | None = None

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form (the ``truth`` section of ``eval.json``)."""
        out: dict[str, Any] = {"trajectory": self.trajectory.as_dict()}
        if self.consistency is not None:
            out["consistency"] = self.consistency.as_dict()
        if self.association is not None:
            out["association"] = self.association.as_dict()
        return out


@dataclass(frozen=True)
class AssociationRows:
    """The association rows of a run (``associations.csv``), all ``(M,)``.

    Attributes:
        steps: the step (log index) of each row.
        xy_robot: ``(M, 2)`` the observed corner in the robot frame, m.
        nn: the NN proposal (-1: none).
        chosen: the feature finally associated or created (-1: dropped).
        decision: ``matched`` / ``new`` / ``rejected`` / ...
        check: the shape check outcome (``pass``/``fail``/``unknown``/empty), or None.
    """

    steps: np.ndarray
    xy_robot: np.ndarray
    nn: np.ndarray
    chosen: np.ndarray
    decision: np.ndarray
    check: np.ndarray | None = None


def evaluate_truth(
    times: np.ndarray,
    poses: np.ndarray,
    true_times: np.ndarray,
    true_poses: np.ndarray,
    *,
    covariances: np.ndarray | None = None,
    associations: AssociationRows | None = None,
    true_corner_ids: np.ndarray | None = None,
    true_corners_xy: np.ndarray | None = None,
) -> TruthEvaluation:
    """ATE, robot-pose NEES and association accuracy of a run against simulator truth.

    Args:
        times, poses: the estimate, ``(N,)`` s and ``(N, 3)``.
        true_times, true_poses: the truth, ``(T,)`` and ``(T, 3)``; row k is step k.
        covariances: ``(N, 3, 3)`` pose covariances in the rows of ``poses`` (NEES).
        associations: the run's association rows (accuracy, with the true corners).
        true_corner_ids, true_corners_xy: ``(K,)`` ids and ``(K, 2)`` world positions of
            the true corners.

    Raises:
        EvaluationError: no pose matches a ground-truth timestamp, or an association row's
            step lies beyond the truth.
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    true_poses = np.asarray(true_poses, dtype=float).reshape(-1, 3)
    i_est, i_true = match_times(times, true_times, TRUTH_MAX_DT)
    if len(i_est) == 0:
        raise EvaluationError("no pose of the run matches a ground-truth timestamp")
    ate = absolute_trajectory_error(poses[i_est], true_poses[i_true])
    consistency = None
    if covariances is not None:
        consistency = Consistency(pose_nees(poses[i_est], np.asarray(covariances)[i_est],
                                            true_poses[i_true]))
    accuracy = None
    if associations is not None and true_corners_xy is not None:
        steps = np.asarray(associations.steps, dtype=int)
        if len(steps) and steps.max() >= len(true_poses):
            raise EvaluationError(f"association step {steps.max()} beyond the ground truth "
                                  f"({len(true_poses)} poses)")
        labels = label_observations(steps, associations.xy_robot, true_poses,
                                    np.asarray(true_corners_xy, dtype=float).reshape(-1, 2),
                                    np.asarray(true_corner_ids))
        accuracy = association_accuracy(steps, labels, associations.nn, associations.chosen,
                                        associations.decision, associations.check)
    return TruthEvaluation(ate, consistency, accuracy)


def evaluate_relations(times: np.ndarray, poses: np.ndarray, relations: np.ndarray,
                       max_dt: float = 0.001) -> RelationsError:
    """The Kümmerle et al. (2009) relative error of ``(N,)`` times, ``(N, 3)`` poses against
    ``(K, 5)`` relations ``t1, t2, dx, dy, dyaw`` (both ends matched within ``max_dt`` s)."""
    return relations_error(times, poses, relations, max_dt)


@dataclass(frozen=True)
class ReferenceEvaluation:
    """A run scored against a reference trajectory.

    Attributes:
        error: the SE(2)-aligned ATE over the matched poses.
        matched: poses of the run that found a reference pose.
        run_poses: poses of the run.
    """

    error: TrajectoryError
    matched: int
    run_poses: int

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form (the ``reference`` section of ``eval.json``)."""
        return {**self.error.as_dict(), "matched": self.matched, "run_poses": self.run_poses}


def evaluate_reference(times: np.ndarray, poses: np.ndarray, reference_times: np.ndarray,
                       reference_poses: np.ndarray, max_dt: float = 0.001,
                       pair_by_order: bool = False) -> ReferenceEvaluation:
    """ATE of ``(N,)`` times, ``(N, 3)`` poses against a reference ``(R,)``, ``(R, 3)``
    matched by timestamp within ``max_dt`` s, or pose by pose in order (``pair_by_order``:
    for a log restamped with ``--time-from-index``, whose reference keeps the log's
    unusable timestamps).

    Raises:
        EvaluationError: nothing matched, or ``pair_by_order`` with different lengths.
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    reference_poses = np.asarray(reference_poses, dtype=float).reshape(-1, 3)
    if pair_by_order:
        if len(reference_poses) != len(poses):
            raise EvaluationError(f"the run has {len(poses)} poses, the reference "
                                  f"{len(reference_poses)}: cannot pair them by order")
        i_est = i_ref = np.arange(len(poses))
    else:
        i_est, i_ref = match_times(times, reference_times, max_dt)
    if len(i_est) == 0:
        raise EvaluationError(f"no reference timestamp within {max_dt} s of the run's")
    return ReferenceEvaluation(absolute_trajectory_error(poses[i_est], reference_poses[i_ref]),
                               int(len(i_est)), int(len(poses)))
