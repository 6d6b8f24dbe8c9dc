"""Evaluate a run directory against simulator truth, benchmark relations or a reference
trajectory (``vorslam eval``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from vorslam.errors import VorSLAMError
from vorslam.evaluate.association import association_accuracy, label_observations
from vorslam.evaluate.trajectory import (
    absolute_trajectory_error,
    match_times,
    pose_nees,
    read_relations,
    relations_error,
)
from vorslam.io.results import floats, ints, read_csv_columns, read_pose_covariance
from vorslam.io.tum import read_pose_file, read_tum


def read_trajectory(path: Path) -> tuple[list[str], np.ndarray]:
    """A TUM trajectory's timestamps as written and its ``(N, 3)`` planar poses."""
    trajectory = read_tum(path)
    return list(trajectory.stamps), trajectory.poses


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise VorSLAMError(f"{path}: missing ({what})")
    return path


def read_true_corners(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``corners.csv`` of a simulation: ids ``(K,)`` and positions ``(K, 2)``."""
    cols = read_csv_columns(_require(path, "true corners of the simulation"))
    return ints(cols["id"]), np.column_stack((floats(cols["x"]), floats(cols["y"])))


def evaluate_truth(run_dir: str | Path, sim_dir: str | Path) -> dict[str, Any]:
    """Trajectory error, pose NEES and association accuracy against a simulation's truth."""
    run_dir, sim_dir = Path(run_dir), Path(sim_dir)
    stamps, poses = read_trajectory(_require(run_dir / "trajectory.tum", "run trajectory"))
    true_stamps, true_poses = read_trajectory(
        _require(sim_dir / "groundtruth.tum", "simulation ground truth"))
    times = np.array([float(s) for s in stamps])
    true_times = np.array([float(s) for s in true_stamps])
    i_est, i_true = match_times(times, true_times, 1e-6)
    if len(i_est) == 0:
        raise VorSLAMError(f"{run_dir}: no pose of the run matches a ground-truth timestamp")
    ate = absolute_trajectory_error(poses[i_est], true_poses[i_true])
    out: dict[str, Any] = {"trajectory": ate.as_dict()}
    cov_path = run_dir / "pose_covariance.csv"
    if cov_path.is_file():
        _, cov = read_pose_covariance(cov_path)
        nees = pose_nees(poses[i_est], cov[i_est], true_poses[i_true])
        finite = nees[np.isfinite(nees)]
        low, high = chi2.ppf([0.025, 0.975], 3)
        out["consistency"] = {
            "nees_mean": float(finite.mean()) if len(finite) else None,
            "nees_median": float(np.median(finite)) if len(finite) else None,
            "fraction_inside_95": float(np.mean((finite > low) & (finite < high)))
            if len(finite) else None,
            "expected_mean": 3.0,
            "steps": int(len(finite)),
        }
        out["_nees"] = nees
    assoc_path = run_dir / "associations.csv"
    if assoc_path.is_file():
        cols = read_csv_columns(assoc_path)
        steps = ints(cols["step"])
        xy = np.column_stack((floats(cols["x"]), floats(cols["y"])))
        corner_ids, corner_xy = read_true_corners(sim_dir / "corners.csv")
        if len(steps) and steps.max() >= len(true_poses):
            raise VorSLAMError(f"{assoc_path}: step {steps.max()} beyond the ground truth "
                               f"({len(true_poses)} poses)")
        labels = label_observations(steps, xy, true_poses, corner_xy, corner_ids)
        check = cols.get("check")
        accuracy = association_accuracy(steps, labels, ints(cols["nn"]), ints(cols["chosen"]),
                                        cols["decision"], check)
        out["association"] = accuracy.as_dict()
    return out


SMOOTHED = "trajectory_smoothed.tum"
"""The loop closer's back-end trajectory, written at the end of a run that closed loops."""


def evaluate_relations(run_dir: str | Path, relations_path: str | Path,
                       max_dt: float = 0.001, trajectory: str = "trajectory.tum"
                       ) -> dict[str, Any]:
    """The Kümmerle et al. (2009) relative error of a run (its ``trajectory`` file)
    against a relations file."""
    stamps, poses = read_trajectory(_require(Path(run_dir) / trajectory, "run trajectory"))
    times = np.array([float(s) for s in stamps])
    relations = read_relations(str(relations_path))
    result = relations_error(times, poses, relations, max_dt)
    out = result.as_dict()
    out["max_dt_s"] = max_dt
    out["relations_file"] = str(relations_path)
    return out


def read_reference(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A reference trajectory, TUM (8 columns) or ``t x y theta`` (4).

    Returns times ``(N,)`` s and poses ``(N, 3)``.
    """
    with open(path, encoding="utf-8") as handle:
        columns = next((len(line.split()) for line in handle
                        if line.strip() and not line.lstrip().startswith("#")), 8)
    trajectory = read_pose_file(path) if columns == 4 else read_tum(path)
    return trajectory.timestamps, trajectory.poses


def evaluate_reference(run_dir: str | Path, reference_path: str | Path,
                       max_dt: float = 0.001, trajectory: str = "trajectory.tum",
                       pair_by_order: bool = False) -> dict[str, Any]:
    """ATE of a run (its ``trajectory`` file) against a reference trajectory matched by
    timestamp, or pose by pose in order (``pair_by_order``: for a log restamped with
    ``--time-from-index``, whose reference keeps the log's unusable timestamps)."""
    run_path = _require(Path(run_dir) / trajectory, "run trajectory")
    stamps, poses = read_trajectory(run_path)
    times = np.array([float(s) for s in stamps])
    ref_times, ref_poses = read_reference(reference_path)
    if pair_by_order:
        if len(ref_poses) != len(poses):
            raise VorSLAMError(f"{run_path}: {len(poses)} poses, {reference_path} "
                               f"{len(ref_poses)}: cannot pair them by order")
        i_est = i_ref = np.arange(len(poses))
    else:
        i_est, i_ref = match_times(times, ref_times, max_dt)
    if len(i_est) == 0:
        raise VorSLAMError(f"{reference_path}: no timestamp within {max_dt} s of the run's")
    out = absolute_trajectory_error(poses[i_est], ref_poses[i_ref]).as_dict()
    out["matched"] = int(len(i_est))
    out["run_poses"] = int(len(times))
    out["reference_file"] = str(reference_path)
    return out
