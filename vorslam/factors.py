"""GTSAM building blocks shared by the pose graph of the loop closer and the back end:
noise models in GTSAM's tangent space and its robust kernels."""

from __future__ import annotations

import math

import gtsam
import numpy as np

KERNELS = ("none", "huber", "cauchy", "dcs")


def tangent_covariance(measured: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """The covariance ``(3, 3)`` of a between-factor residual in GTSAM's tangent space at
    ``measured`` ``(3,)``, from a covariance ``(3, 3)`` of the measurement's plain
    ``(x, y, theta)`` components (first order: the translation rotated by ``-theta``)."""
    c, s = math.cos(float(measured[2])), math.sin(float(measured[2]))
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    out = rot @ np.asarray(covariance, dtype=float) @ rot.T
    return 0.5 * (out + out.T)


def robust_kernel(name: str, scale: float, squared: bool = False):
    """A GTSAM m-estimator: ``"dcs"`` (dynamic covariance scaling, Φ = ``scale``),
    ``"cauchy"`` or ``"huber"`` with threshold ``scale`` in sigmas (in squared sigmas
    when ``squared``)."""
    estimators = gtsam.noiseModel.mEstimator
    if name == "dcs":
        return estimators.DCS.Create(scale)
    c = math.sqrt(scale) if squared else scale
    if name == "cauchy":
        return estimators.Cauchy.Create(c)
    if name == "huber":
        return estimators.Huber.Create(c)
    raise ValueError(f"unknown robust kernel {name!r}; kernels: {', '.join(KERNELS)}")


def between_noise(measured: np.ndarray, covariance: np.ndarray, kernel: str = "none",
                  scale: float = 1.0, squared: bool = False):
    """The noise model of a between factor measuring ``measured`` ``(3,)`` with a plain
    ``(x, y, theta)`` covariance ``(3, 3)``, robust unless ``kernel`` is ``"none"``."""
    noise = gtsam.noiseModel.Gaussian.Covariance(tangent_covariance(measured, covariance))
    if kernel == "none":
        return noise
    return gtsam.noiseModel.Robust.Create(robust_kernel(kernel, scale, squared), noise)


# --------------------------------------------------------------------------- position fixes
#
# GTSAM has no 2D position ("GPS") factor on Pose2 in Python. A PriorFactorPose2 with a huge
# heading variance is not one: its residual is Pose2.Logmap(z⁻¹ x), whose translation part
# is the position difference multiplied by V(Δθ)⁻¹ (the SE(2) "left Jacobian" of the heading
# difference), so a free heading still bends and scales the position error. The factor
# below measures the position alone, through the frame the fixes are in.


def fix_residual(pose: np.ndarray, frame: np.ndarray, measured: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The residual ``(2,)`` of a position fix and its Jacobians ``(2, 3)``.

    ``pose`` ``(3,)`` is the robot in the map frame, ``frame`` ``(3,)`` the map frame's pose
    in the fixes' frame (m, m, rad), ``measured`` ``(2,)`` the fix (fixes' frame, m):
    ``r = R(frame_θ) t_pose + t_frame - measured``. The Jacobians are with respect to GTSAM's
    Pose2 tangent (a perturbation ``δ`` in the body frame, ``x ⊕ Exp(δ)``): first the pose's,
    then the frame's."""
    ct, st = math.cos(float(frame[2])), math.sin(float(frame[2]))
    cx, sx = math.cos(float(pose[2])), math.sin(float(pose[2]))
    r_frame = np.array([[ct, -st], [st, ct]])
    r_pose = np.array([[cx, -sx], [sx, cx]])
    p = np.asarray(pose[:2], dtype=float)
    residual = r_frame @ p + np.asarray(frame[:2], dtype=float) - np.asarray(measured, float)
    j_pose = np.zeros((2, 3))
    j_pose[:, :2] = r_frame @ r_pose
    j_frame = np.zeros((2, 3))
    j_frame[:, :2] = r_frame
    j_frame[:, 2] = r_frame @ np.array([-p[1], p[0]])
    return residual, j_pose, j_frame


def fix_factor(pose_key: int, frame_key: int, measured: np.ndarray,
               covariance: np.ndarray) -> gtsam.CustomFactor:
    """A GTSAM factor of one position fix ``measured`` ``(2,)`` (fixes' frame, m, with
    ``covariance`` ``(2, 2)``) on the robot pose ``pose_key`` and the map frame's pose in the
    fixes' frame ``frame_key`` (:func:`fix_residual`)."""
    measured = np.asarray(measured, dtype=float).reshape(2).copy()
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        keys = this.keys()
        pose = values.atPose2(keys[0])
        frame = values.atPose2(keys[1])
        residual, j_pose, j_frame = fix_residual(
            np.array([pose.x(), pose.y(), pose.theta()]),
            np.array([frame.x(), frame.y(), frame.theta()]), measured)
        if jacobians is not None:
            jacobians[0] = j_pose
            jacobians[1] = j_frame
        return residual

    return gtsam.CustomFactor(noise, [int(pose_key), int(frame_key)], error)
