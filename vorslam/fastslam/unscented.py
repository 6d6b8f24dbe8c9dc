"""The unscented transform (Li et al. 2008, eqs. 3-6), batched, with angle components.

Sigma points ``χ_0 = m``, ``χ_i = m ± γ S_i`` (``S Sᵀ = P``, ``γ = sqrt(L + λ)``,
``λ = α² (L + κ) − L``) and weights ``W_0^m = λ / (L + λ)``,
``W_0^c = W_0^m + 1 − α² + β``, ``W_i = 1 / (2 (L + λ))``. Components listed as angles
are averaged through their wrapped differences to the first sigma point, so a mean near
±π is right. For a linear map the transform is exact (mean and covariance).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from vorslam.geometry import wrap_angle


@dataclass(frozen=True)
class UnscentedWeights:
    """Sigma-point weights of an ``dim``-dimensional unscented transform."""

    dim: int
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0

    @property
    def lam(self) -> float:
        """``λ = α² (L + κ) − L``."""
        return self.alpha**2 * (self.dim + self.kappa) - self.dim

    @property
    def gamma(self) -> float:
        """``sqrt(L + λ)``: distance of the sigma points in units of the square root."""
        return float(np.sqrt(self.dim + self.lam))

    @property
    def mean_weights(self) -> np.ndarray:
        """``(2L + 1,)`` weights of the mean."""
        w = np.full(2 * self.dim + 1, 0.5 / (self.dim + self.lam))
        w[0] = self.lam / (self.dim + self.lam)
        return w

    @property
    def cov_weights(self) -> np.ndarray:
        """``(2L + 1,)`` weights of the covariance."""
        w = self.mean_weights
        w[0] += 1.0 - self.alpha**2 + self.beta
        return w


def psd_sqrt(cov: np.ndarray) -> np.ndarray:
    """A square root ``S`` with ``S Sᵀ = cov`` of symmetric PSD matrices ``(..., L, L)``.

    Cholesky where the whole batch is positive definite, else the symmetric square root
    from the eigen-decomposition (negative rounding eigenvalues clipped to 0), which also
    covers singular covariances such as a zero process noise.
    """
    cov = np.asarray(cov, dtype=float)
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        values, vectors = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
        return vectors * np.sqrt(np.clip(values, 0.0, None))[..., None, :]


def sigma_points(mean: np.ndarray, cov: np.ndarray, weights: UnscentedWeights,
                 angles: Sequence[int] = ()) -> np.ndarray:
    """``(..., 2L + 1, L)`` sigma points of ``mean (..., L)`` and ``cov (..., L, L)``;
    components in ``angles`` are wrapped."""
    mean = np.asarray(mean, dtype=float)
    root = psd_sqrt(cov) * weights.gamma  # columns are the offsets
    offsets = np.swapaxes(root, -1, -2)  # (..., L, L): row i = column i of the root
    points = np.concatenate((mean[..., None, :], mean[..., None, :] + offsets,
                             mean[..., None, :] - offsets), axis=-2)
    for a in angles:
        points[..., a] = wrap_angle(points[..., a])
    return points


def weighted_mean(points: np.ndarray, weights: np.ndarray,
                  angles: Sequence[int] = ()) -> np.ndarray:
    """``(..., D)`` weighted mean of ``points (..., K, D)`` with ``weights (K,)``; angle
    components through their wrapped differences to the first point."""
    points = np.asarray(points, dtype=float)
    if not angles:
        return np.einsum("k,...kd->...d", weights, points)
    reference = points[..., 0, :]
    diff = points - reference[..., None, :]
    for a in angles:
        diff[..., a] = wrap_angle(diff[..., a])
    mean = reference + np.einsum("k,...kd->...d", weights, diff)
    for a in angles:
        mean[..., a] = wrap_angle(mean[..., a])
    return mean


def weighted_outer(weights: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``Σ_k w_k a_k b_kᵀ`` ``(..., I, J)`` of ``a (..., K, I)`` and ``b (..., K, J)`` (one
    batched matrix product; einsum is several times slower here)."""
    return np.swapaxes(a * weights[:, None], -1, -2) @ b


def deviations(points: np.ndarray, mean: np.ndarray, angles: Sequence[int] = ()) -> np.ndarray:
    """``points (..., K, D)`` minus ``mean (..., D)``, angle components wrapped."""
    diff = np.asarray(points, dtype=float) - np.asarray(mean, dtype=float)[..., None, :]
    for a in angles:
        diff[..., a] = wrap_angle(diff[..., a])
    return diff


def unscented_transform(
    function: Callable[[np.ndarray], np.ndarray],
    mean: np.ndarray,
    cov: np.ndarray,
    weights: UnscentedWeights,
    angles_in: Sequence[int] = (),
    angles_out: Sequence[int] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean ``(..., D)``, covariance ``(..., D, D)`` and cross-covariance ``(..., L, D)`` of
    ``y = function(x)`` for ``x ~ N(mean (..., L), cov (..., L, L))`` (Li et al. 2008, eqs. 3-6).

    ``function`` maps sigma points ``(..., 2L + 1, L)`` to ``(..., 2L + 1, D)``.
    """
    points = sigma_points(mean, cov, weights, angles_in)
    images = np.asarray(function(points), dtype=float)
    wm, wc = weights.mean_weights, weights.cov_weights
    y_mean = weighted_mean(images, wm, angles_out)
    dy = deviations(images, y_mean, angles_out)
    dx = deviations(points, mean, angles_in)
    y_cov = weighted_outer(wc, dy, dy)
    cross = weighted_outer(wc, dx, dy)
    return y_mean, 0.5 * (y_cov + np.swapaxes(y_cov, -1, -2)), cross
