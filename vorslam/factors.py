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
