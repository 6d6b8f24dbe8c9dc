"""Batched Gaussian algebra of the particle filters: likelihoods, the robot-pose
proposals (FastSLAM 2.0's linearised one and the iterated unscented one of the iterated-UPF
paper, docs/method.md ref. 6), and the per-feature updates (EKF and unscented).

Everything is vectorised over particles: a step's observations are stacked into one
``3m``-dimensional measurement per particle, and an observation a particle does not
associate is masked out by a zero Jacobian row, a zero innovation and an identity noise
block (it then changes nothing and its likelihood term is removed explicitly).

Observation model (paper eq. 12, docs/method.md section 2): ``z = ⊖x_r ⊕ f`` in the robot frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vorslam.fastslam.unscented import (
    UnscentedWeights,
    deviations,
    sigma_points,
    weighted_mean,
    weighted_outer,
)
from vorslam.geometry import compose, compose_jacobians, relative, relative_jacobians, wrap_angle

LOG_2PI = float(np.log(2.0 * np.pi))
POSE_ANGLES = (2,)


def symmetrise(matrix: np.ndarray) -> np.ndarray:
    """``(A + Aᵀ) / 2`` over the last two axes."""
    return 0.5 * (matrix + np.swapaxes(matrix, -1, -2))


def solve_and_logdet(cov: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``cov⁻¹ rhs`` and ``log det cov`` for symmetric positive definite ``cov (..., d, d)``
    and ``rhs (..., d, k)`` (Cholesky; raises ``LinAlgError`` when not positive definite)."""
    lower = np.linalg.cholesky(cov)
    logdet = 2.0 * np.log(np.diagonal(lower, axis1=-2, axis2=-1)).sum(axis=-1)
    return np.linalg.solve(cov, rhs), logdet


def mahalanobis_small(innovation: np.ndarray, cov: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``νᵀ S⁻¹ ν`` and ``log det S`` for many small (2×2 or 3×3) symmetric ``S (..., d, d)``
    and ``ν (..., d)`` by the closed-form adjugate (far cheaper than a batched LAPACK call
    on millions of tiny matrices). A matrix that is not positive definite gives
    ``d² = inf`` and ``log det = nan``."""
    d = innovation.shape[-1]
    x = innovation
    if d == 2:
        a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
        det = a * c - b * b
        quad = c * x[..., 0] ** 2 - 2.0 * b * x[..., 0] * x[..., 1] + a * x[..., 1] ** 2
        positive = (det > 0) & (a > 0)
    elif d == 3:
        a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 0, 2]
        e, f, i = cov[..., 1, 1], cov[..., 1, 2], cov[..., 2, 2]
        co_a, co_b, co_c = e * i - f * f, c * f - b * i, b * f - c * e
        co_e, co_f, co_i = a * i - c * c, b * c - a * f, a * e - b * b
        det = a * co_a + b * co_b + c * co_c
        u, v, w = x[..., 0], x[..., 1], x[..., 2]
        quad = (co_a * u * u + co_e * v * v + co_i * w * w
                + 2.0 * (co_b * u * v + co_c * u * w + co_f * v * w))
        positive = (det > 0) & (a > 0) & (co_i > 0)
    else:
        raise ValueError(f"mahalanobis_small: 2 or 3 dimensions, got {d}")
    with np.errstate(divide="ignore", invalid="ignore"):
        d2 = np.where(positive, quad / np.where(positive, det, 1.0), np.inf)
        logdet = np.where(positive, np.log(np.where(positive, det, 1.0)), np.nan)
    return d2, logdet


def gaussian_log_likelihood(innovation: np.ndarray, cov: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """``log N(ν; 0, S)`` and the squared Mahalanobis distance ``νᵀ S⁻¹ ν`` of innovations
    ``ν (..., d)`` with covariances ``S (..., d, d)`` (``-inf`` and ``inf`` where ``S`` is not
    positive definite)."""
    d = innovation.shape[-1]
    if d in (2, 3):
        d2, logdet = mahalanobis_small(innovation, cov)
        log_likelihood = np.where(np.isfinite(d2), -0.5 * (d2 + logdet + d * LOG_2PI), -np.inf)
        return log_likelihood, d2
    solved, logdet = solve_and_logdet(cov, innovation[..., None])
    d2 = np.einsum("...i,...i->...", innovation, solved[..., 0])
    return -0.5 * (d2 + logdet + d * LOG_2PI), d2


def block_diagonal(blocks: np.ndarray) -> np.ndarray:
    """``(..., m, 3, 3)`` blocks as ``(..., 3m, 3m)`` block-diagonal matrices."""
    *lead, m, _, _ = blocks.shape
    out = np.zeros((*lead, m, 3, m, 3))
    idx = np.arange(m)
    out[..., idx, :, idx, :] = np.moveaxis(blocks, -3, 0)
    return out.reshape(*lead, 3 * m, 3 * m)


def sample_gaussian(mean: np.ndarray, cov: np.ndarray, rng: np.random.Generator
                    ) -> np.ndarray:
    """One sample per row of ``N(mean (N, 3), cov (N, 3, 3))``, heading wrapped."""
    from vorslam.fastslam.unscented import psd_sqrt

    noise = rng.standard_normal(mean.shape)
    out = mean + np.einsum("nij,nj->ni", psd_sqrt(cov), noise)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


@dataclass(frozen=True)
class Matched:
    """The observations each particle associates with one of its features.

    Attributes:
        z: ``(m, 3)`` observed corners, robot frame.
        noise: ``(m, 3, 3)`` their covariances.
        mask: ``(N, m)`` True where particle n associated observation j.
        feature_mean: ``(N, m, 3)`` the associated features, world frame (anything where
            ``mask`` is False).
        feature_cov: ``(N, m, 3, 3)`` their covariances (identity where ``mask`` is False).
    """

    z: np.ndarray
    noise: np.ndarray
    mask: np.ndarray
    feature_mean: np.ndarray
    feature_cov: np.ndarray

    @property
    def count(self) -> np.ndarray:
        """``(N,)`` associated observations per particle."""
        return self.mask.sum(axis=1)

    def subset(self, rows: np.ndarray) -> Matched:
        """The same observations for the particles ``rows``."""
        return Matched(self.z, self.noise, self.mask[rows], self.feature_mean[rows],
                       self.feature_cov[rows])


@dataclass(frozen=True)
class Proposal:
    """The Gaussian each particle's new pose is drawn from, and the weight factor.

    Attributes:
        mean: ``(N, 3)`` world frame.
        cov: ``(N, 3, 3)``.
        log_likelihood: ``(N,)`` ``log p(z | x_{t-1}, map)`` of the associated
            observations (the FastSLAM 2.0 importance weight factor).
    """

    mean: np.ndarray
    cov: np.ndarray
    log_likelihood: np.ndarray


def _stack_noise(matched: Matched, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per particle and observation: the feature's uncertainty seen from ``pose (N, 3)``
    plus the corner's, ``H_f Σ_f H_fᵀ + R`` ``(N, m, 3, 3)`` (identity where masked), and
    the masked-out flag broadcast ``(N, m, 1, 1)``."""
    _, h_f = relative_jacobians(pose[:, None, :], matched.feature_mean)
    noise = h_f @ matched.feature_cov @ np.swapaxes(h_f, -1, -2) + matched.noise[None]
    off = ~matched.mask[..., None, None]
    return np.where(off, np.eye(3), symmetrise(noise)), off


def _masked_log_likelihood(innovation: np.ndarray, cov: np.ndarray,
                           matched: Matched) -> np.ndarray:
    """Joint log-likelihood ``(N,)`` of the stacked innovations ``(N, 3m)`` under
    ``cov (N, 3m, 3m)``, without the terms of masked-out (identity, zero) blocks."""
    if innovation.shape[-1] == 0:
        return np.zeros(len(innovation))
    solved, logdet = solve_and_logdet(cov, innovation[..., None])
    d2 = np.einsum("ni,ni->n", innovation, solved[..., 0])
    return -0.5 * (d2 + logdet) - 1.5 * LOG_2PI * matched.count


def linearised_proposal(pose_mean: np.ndarray, pose_cov: np.ndarray,
                        matched: Matched) -> Proposal:
    """FastSLAM 2.0's proposal: the predicted pose ``N(pose_mean (N, 3), pose_cov (N, 3, 3))``
    updated with every associated observation, linearised once at the predicted pose.

    Stacked over the m observations: ``L = H P Hᵀ + blockdiag(H_f Σ_f H_fᵀ + R)``,
    ``K = P Hᵀ L⁻¹``, mean ``x̂ + K ν``, covariance in Joseph form; the weight factor is
    ``N(ν; 0, L)`` (Montemerlo et al. 2003).
    """
    n, m = matched.mask.shape
    if m == 0 or not matched.mask.any():
        return Proposal(pose_mean.copy(), pose_cov.copy(), np.zeros(n))
    z_hat = relative(pose_mean[:, None, :], matched.feature_mean)  # (N, m, 3)
    h_r, _ = relative_jacobians(pose_mean[:, None, :], matched.feature_mean)
    block, off = _stack_noise(matched, pose_mean)
    innovation = matched.z[None] - z_hat
    innovation[..., 2] = wrap_angle(innovation[..., 2])
    innovation = np.where(off[..., 0], 0.0, innovation).reshape(n, 3 * m)
    h = np.where(off, 0.0, h_r).reshape(n, 3 * m, 3)
    noise = block_diagonal(block)
    return _kalman(pose_mean, pose_cov, h, noise, innovation, matched)


def _kalman(mean: np.ndarray, cov: np.ndarray, h: np.ndarray, noise: np.ndarray,
            innovation: np.ndarray, matched: Matched) -> Proposal:
    s = symmetrise(h @ cov @ np.swapaxes(h, -1, -2) + noise)
    pht = cov @ np.swapaxes(h, -1, -2)  # (N, 3, 3m)
    gain = np.swapaxes(np.linalg.solve(s, np.swapaxes(pht, -1, -2)), -1, -2)
    new_mean = mean + np.einsum("nij,nj->ni", gain, innovation)
    new_mean[:, 2] = wrap_angle(new_mean[:, 2])
    i_kh = np.eye(3) - gain @ h
    new_cov = i_kh @ cov @ np.swapaxes(i_kh, -1, -2) + gain @ noise @ np.swapaxes(gain, -1, -2)
    return Proposal(new_mean, symmetrise(new_cov),
                    _masked_log_likelihood(innovation, s, matched))


def _observe_sigma(points: np.ndarray, matched: Matched) -> np.ndarray:
    """Predicted observations ``(N, K, m, 3)`` of the associated features from pose sigma
    points ``(N, K, 3)``."""
    return relative(points[:, :, None, :], matched.feature_mean[:, None, :, :])


def unscented_proposal(pose_mean: np.ndarray, pose_cov: np.ndarray, matched: Matched,
                       weights: UnscentedWeights, iterations: int = 1) -> Proposal:
    """The iterated sigma-point proposal (docs/method.md ref. 6, its section 3.1.2).

    The first pass is the unscented Kalman update of the predicted pose with the stacked
    associated observations (the feature uncertainty ``H_f Σ_f H_fᵀ`` added to the
    corner noise); its predictive density gives the weight factor. Each further pass
    draws sigma points around the current posterior, fits the observation model to them
    (statistical linear regression ``z ≈ H x + b`` with residual covariance ``Ω``) and
    updates the *prediction* again with that linearisation — the sigma-point analogue of
    the iterated EKF, so the pose is relinearised where the observations put it.
    """
    n, m = matched.mask.shape
    if m == 0 or not matched.mask.any():
        return Proposal(pose_mean.copy(), pose_cov.copy(), np.zeros(n))
    wm, wc = weights.mean_weights, weights.cov_weights
    block, off = _stack_noise(matched, pose_mean)
    noise = block_diagonal(block)
    keep = ~off[..., 0]  # (N, m, 1)

    def moments(center: np.ndarray, spread: np.ndarray):
        points = sigma_points(center, spread, weights, POSE_ANGLES)  # (N, K, 3)
        images = _observe_sigma(points, matched)  # (N, K, m, 3)
        z_mean = weighted_mean(np.moveaxis(images, 1, 2), wm, POSE_ANGLES)  # (N, m, 3)
        dz = np.moveaxis(deviations(np.moveaxis(images, 1, 2), z_mean, POSE_ANGLES), 2, 1)
        dz = np.where(keep[:, None], dz, 0.0).reshape(n, len(wm), 3 * m)
        dx = deviations(points, center, POSE_ANGLES)
        p_zz = weighted_outer(wc, dz, dz)
        p_xz = weighted_outer(wc, dx, dz)
        return z_mean, symmetrise(p_zz), p_xz

    def residual(z_mean: np.ndarray) -> np.ndarray:
        nu = matched.z[None] - z_mean
        nu[..., 2] = wrap_angle(nu[..., 2])
        return np.where(keep, nu, 0.0).reshape(n, 3 * m)

    z_mean, p_zz, p_xz = moments(pose_mean, pose_cov)
    s = symmetrise(p_zz + noise)
    innovation = residual(z_mean)
    log_likelihood = _masked_log_likelihood(innovation, s, matched)
    gain = np.swapaxes(np.linalg.solve(s, np.swapaxes(p_xz, -1, -2)), -1, -2)
    mean = pose_mean + np.einsum("nij,nj->ni", gain, innovation)
    mean[:, 2] = wrap_angle(mean[:, 2])
    cov = symmetrise(pose_cov - gain @ s @ np.swapaxes(gain, -1, -2))
    for _ in range(iterations - 1):
        z_mean, p_zz, p_xz = moments(mean, cov)
        # Statistical linearisation around the current posterior: H = P_xzᵀ P⁻¹; a tiny
        # ridge keeps a degenerate spread (zero process noise) solvable.
        ridge = 1e-12 * (1.0 + np.trace(cov, axis1=1, axis2=2))[:, None, None] * np.eye(3)
        h = np.swapaxes(np.linalg.solve(cov + ridge, p_xz), -1, -2)  # (N, 3m, 3)
        omega = symmetrise(p_zz - h @ cov @ np.swapaxes(h, -1, -2))
        offset = pose_mean - mean
        offset[:, 2] = wrap_angle(offset[:, 2])
        # The model linearised at the posterior, evaluated at the prediction.
        innovation = residual(z_mean) - np.einsum("nij,nj->ni", h, offset)
        s = symmetrise(h @ pose_cov @ np.swapaxes(h, -1, -2) + omega + noise)
        gain = np.swapaxes(np.linalg.solve(s, np.swapaxes(pose_cov @ np.swapaxes(h, -1, -2),
                                                           -1, -2)), -1, -2)
        mean = pose_mean + np.einsum("nij,nj->ni", gain, innovation)
        mean[:, 2] = wrap_angle(mean[:, 2])
        cov = symmetrise(pose_cov - gain @ s @ np.swapaxes(gain, -1, -2))
    return Proposal(mean, _nearest_psd(cov), log_likelihood)


def _nearest_psd(cov: np.ndarray) -> np.ndarray:
    """Clip rounding-negative eigenvalues of ``(N, 3, 3)`` covariances to zero."""
    values, vectors = np.linalg.eigh(cov)
    if (values >= 0).all():
        return cov
    values = np.clip(values, 0.0, None)
    return symmetrise(vectors @ (values[..., None] * np.swapaxes(vectors, -1, -2)))


def unscented_prediction(poses: np.ndarray, increment: np.ndarray, noise: np.ndarray,
                         weights: UnscentedWeights) -> tuple[np.ndarray, np.ndarray]:
    """Predicted pose mean ``(N, 3)`` and covariance ``(N, 3, 3)`` of ``x ⊕ (u + w)``,
    ``w ~ N(0, noise (3, 3))`` in the increment frame, by sigma points of ``w``."""
    points = sigma_points(np.asarray(increment, dtype=float), noise, weights, POSE_ANGLES)
    moved = compose(poses[:, None, :], points[None])  # (N, K, 3)
    mean = weighted_mean(moved, weights.mean_weights, POSE_ANGLES)
    dx = deviations(moved, mean, POSE_ANGLES)
    cov = weighted_outer(weights.cov_weights, dx, dx)
    return mean, symmetrise(cov)


def linearised_prediction(poses: np.ndarray, increment: np.ndarray, noise: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """``x ⊕ u`` ``(N, 3)`` and ``J₂ Q J₂ᵀ`` ``(N, 3, 3)`` (paper eqs. 3-4 for a known pose)."""
    mean = compose(poses, np.asarray(increment, dtype=float)[None])
    _, jac = compose_jacobians(poses, np.asarray(increment, dtype=float)[None])
    return mean, symmetrise(jac @ noise @ np.swapaxes(jac, -1, -2))


# ---------------------------------------------------------------------- features
def feature_update_ekf(pose: np.ndarray, mean: np.ndarray, cov: np.ndarray, z: np.ndarray,
                       noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EKF update of features ``mean (P, 3)``, ``cov (P, 3, 3)`` (world frame) observed as
    ``z (P, 3)`` with ``noise (P, 3, 3)`` from known poses ``pose (P, 3)``; Joseph form."""
    z_hat = relative(pose, mean)
    _, h = relative_jacobians(pose, mean)
    nu = z - z_hat
    nu[:, 2] = wrap_angle(nu[:, 2])
    s = symmetrise(h @ cov @ np.swapaxes(h, -1, -2) + noise)
    pht = cov @ np.swapaxes(h, -1, -2)
    gain = np.swapaxes(np.linalg.solve(s, np.swapaxes(pht, -1, -2)), -1, -2)
    new_mean = mean + np.einsum("pij,pj->pi", gain, nu)
    new_mean[:, 2] = wrap_angle(new_mean[:, 2])
    i_kh = np.eye(3) - gain @ h
    new_cov = i_kh @ cov @ np.swapaxes(i_kh, -1, -2) + gain @ noise @ np.swapaxes(gain, -1, -2)
    return new_mean, symmetrise(new_cov)


def feature_update_unscented(pose: np.ndarray, mean: np.ndarray, cov: np.ndarray,
                             z: np.ndarray, noise: np.ndarray, weights: UnscentedWeights
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Unscented update of features (Li et al. 2008, eqs. 14-16); arguments as
    :func:`feature_update_ekf`. The observation model is affine in the feature for a known
    pose, so this equals the EKF update up to rounding (a test checks it)."""
    points = sigma_points(mean, cov, weights, POSE_ANGLES)  # (P, K, 3)
    images = relative(pose[:, None, :], points)
    wm, wc = weights.mean_weights, weights.cov_weights
    z_mean = weighted_mean(images, wm, POSE_ANGLES)
    dz = deviations(images, z_mean, POSE_ANGLES)
    df = deviations(points, mean, POSE_ANGLES)
    p_zz = symmetrise(weighted_outer(wc, dz, dz) + noise)
    p_fz = weighted_outer(wc, df, dz)
    gain = np.swapaxes(np.linalg.solve(p_zz, np.swapaxes(p_fz, -1, -2)), -1, -2)
    nu = z - z_mean
    nu[:, 2] = wrap_angle(nu[:, 2])
    new_mean = mean + np.einsum("pij,pj->pi", gain, nu)
    new_mean[:, 2] = wrap_angle(new_mean[:, 2])
    new_cov = symmetrise(cov - gain @ p_zz @ np.swapaxes(gain, -1, -2))
    return new_mean, new_cov


def feature_init_ekf(pose: np.ndarray, z: np.ndarray, noise: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """New features ``x ⊕ z`` ``(P, 3)`` and ``J_z R J_zᵀ`` ``(P, 3, 3)`` from known poses
    ``(P, 3)`` and observations ``z (P, 3)`` with ``noise (P, 3, 3)``."""
    _, jac = compose_jacobians(pose, z)
    return compose(pose, z), symmetrise(jac @ noise @ np.swapaxes(jac, -1, -2))


def feature_init_unscented(pose: np.ndarray, z: np.ndarray, noise: np.ndarray,
                           weights: UnscentedWeights) -> tuple[np.ndarray, np.ndarray]:
    """New features by the unscented transform of ``x ⊕ z`` over ``z`` (affine in ``z``:
    equal to :func:`feature_init_ekf` up to rounding)."""
    points = sigma_points(z, noise, weights, POSE_ANGLES)
    images = compose(pose[:, None, :], points)
    mean = weighted_mean(images, weights.mean_weights, POSE_ANGLES)
    d = deviations(images, mean, POSE_ANGLES)
    return mean, symmetrise(weighted_outer(weights.cov_weights, d, d))


def observation_log_likelihood(pose: np.ndarray, matched: Matched) -> np.ndarray:
    """``(N,)`` log-likelihood of the associated observations for *fixed* poses
    ``(N, 3)``: ``Σ_j log N(z_j; ⊖x ⊕ f_j, H_f Σ_f H_fᵀ + R_j)`` (the ES fitness of
    Li et al. 2008)."""
    n, m = matched.mask.shape
    if m == 0:
        return np.zeros(n)
    z_hat = relative(pose[:, None, :], matched.feature_mean)
    block, off = _stack_noise(matched, pose)
    nu = matched.z[None] - z_hat
    nu[..., 2] = wrap_angle(nu[..., 2])
    nu = np.where(off[..., 0], 0.0, nu)
    log_likelihood, _ = gaussian_log_likelihood(nu, block)
    return np.where(matched.mask, log_likelihood, 0.0).sum(axis=1)
