"""Covariance of a point-to-line registration, with the target's own noise accounted for.

At convergence the pose minimises ``sum_i r_i²`` with ``r_i = n_jᵀ (R p_i + t - m_j)``:
source point ``p_i`` against the local line (centroid ``m_j``, normal ``n_j``) of its
nearest target point ``j``. To first order (Censi 2007, "An accurate closed-form estimate
of ICP's covariance") the pose error is ``δx = -H⁻¹ Jᵀ δr`` with ``H = JᵀJ``, and the
residual noise ``δr`` has two parts:

* source noise: ``n_jᵀ R e_i``, independent per point, variance ``σ_s²``;
* target noise: the line of ``j`` is fitted to ``k`` noisy target points, so
  ``δr_i = -Σ_l (1/k + u_i a_l / Σ a²) n_jᵀ e_l`` (centroid shift plus line rotation;
  ``u_i`` is the source point's position along the line, ``a_l`` the neighbours'). One
  target point enters the lines of many source points: these residuals are correlated.

The plain estimate ``σ² (JᵀJ)⁻¹`` with ``σ²`` from the residuals misses that correlation:
averaging over the ``k`` neighbours shrinks the target's share of the residuals by ``1/k``
while its share of the pose error is not averaged away (neighbouring source points see the
same target error). With equal source and target noise it is about ``sqrt(2)`` too small
in σ, more with noisy normals — the 1.6-1.8× a trial measured. Here

    Cov = σ_s² H⁻¹ + σ_t² H⁻¹ G Gᵀ H⁻¹,   G = Jᵀ A_t   (A_t: ∂r/∂target points),

with ``σ_t²`` from the target's own line-fit scatter (or set equal to ``σ_s²``) and
``σ_s²`` from the residuals, whose expectation is ``σ_s² (K - 3) + σ_t² tr((I - P) A_t
A_tᵀ)`` (``P = J H⁻¹ Jᵀ``, ``K`` pairs): a dof correction that also removes the target's
share. Noise is taken isotropic per point; the Monte Carlo test over three geometries
(tests/test_scanmatch_covariance.py) checks the result against the χ² band.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scanmatch.config import ICPConfig
from scanmatch.target import LocalLines

UNCONSTRAINED_VARIANCE = 1.0e4
"""Variance (m², m·rad, rad²) given to a pose direction the pairs do not constrain at all
(a singular point-to-line Hessian, e.g. exactly one straight wall)."""


@dataclass(frozen=True)
class CovarianceEstimate:
    """A registration covariance and the noise levels behind it.

    Attributes:
        covariance: ``(3, 3)`` covariance of ``(x, y, theta)``, m² / m·rad / rad².
        sigma_source: source noise std across the lines, m.
        sigma_target: target noise std across the lines, m (0 when ignored).
        ok: False when the Hessian is singular (its null directions get
            :data:`UNCONSTRAINED_VARIANCE`).
    """

    covariance: np.ndarray
    sigma_source: float
    sigma_target: float
    ok: bool


def truncated_variance_factor(gate_sigmas: float) -> float:
    """Variance of a unit normal truncated to ``±gate_sigmas``, divided by 1 (no truncation).

    The inlier gate cuts the residuals' tails; the residual variance is divided by this
    factor so the gate does not make the covariance over-confident.
    """
    c = float(gate_sigmas)
    if not math.isfinite(c):
        return 1.0
    mass = math.erf(c / math.sqrt(2.0))
    if mass <= 0.0:
        return 1.0
    density = math.exp(-0.5 * c * c) / math.sqrt(2.0 * math.pi)
    return max(1.0 - 2.0 * c * density / mass, 1e-3)


def target_coefficients(points_target: np.ndarray, lines: LocalLines) -> np.ndarray:
    """``(K, k)`` coefficients ``c`` with ``δr_i = Σ_q c_iq n_iᵀ e_(neighbour q of line i)``.

    Args:
        points_target: ``(K, 2)`` source points in the target frame, m.
        lines: the lines the K residuals are measured against (row per residual).
    """
    along_source = np.einsum("ij,ij->i", lines.tangent, points_target - lines.mean)
    with np.errstate(divide="ignore", invalid="ignore"):
        rotation_lever = np.where(lines.along_sq_sum > 0.0,
                                  along_source / lines.along_sq_sum, 0.0)
    share = lines.neighbor_mask / np.maximum(lines.count, 1)[:, None]
    return -(share + rotation_lever[:, None] * lines.along) * lines.neighbor_mask


def incidence_profile(normal: np.ndarray, beam: np.ndarray | None,
                      floor: float = 0.01) -> np.ndarray:
    """``(K,)`` share of a point's range noise variance that lies across its line.

    Range noise lies along the beam, so only ``(n · b)²`` of its variance moves a point
    across the wall (``b`` the unit beam direction, ``n`` the line normal): grazing points,
    far away and weighing most for the heading, are less noisy across the wall than points
    facing the sensor. ``beam=None`` means isotropic noise (all ones). The share is never
    taken below ``floor`` (a beam along the wall still has some angular jitter).
    """
    if beam is None:
        return np.ones(len(normal))
    return np.maximum(np.einsum("ij,ij->i", normal, beam) ** 2, floor)


def median(values: np.ndarray) -> float:
    """The median of a non-empty 1-D array of finite values, equal to ``np.median``'s (the
    mean of the two middle values for an even count) at a fifth of its cost for the few
    hundred residuals of a registration."""
    n = len(values)
    half = n // 2
    if n % 2:
        return float(np.partition(values, half)[half])
    middle = np.partition(values, (half - 1, half))
    return float((middle[half - 1] + middle[half]) / 2.0)


def target_variance(lines: LocalLines, profile: np.ndarray, outlier_ratio: float = 4.0) -> float:
    """Target noise variance per unit incidence share, m², pooled from the lines' scatter.

    Lines are weighted by their residual degrees of freedom and by how many residuals use
    them. A neighbourhood that bends round a corner (still flat enough to pass as a line)
    scatters from shape, not noise: lines scattering more than ``outlier_ratio`` times
    the median are left out of the pool.
    """
    dof = np.maximum(lines.count - 2, 0).astype(float)
    ratio = lines.scatter / profile
    keep = dof > 0
    if not np.any(keep):
        return 0.0
    keep &= ratio <= outlier_ratio * median(ratio[keep])
    return float(np.sum(dof[keep] * lines.scatter[keep])
                 / max(float(np.sum(dof[keep] * profile[keep])), 1e-12))


def target_line_variance(lines: LocalLines, expected: np.ndarray,
                         prior_dof: float = 10.0) -> np.ndarray:
    """``(K,)`` noise variance of each line's target points across the line, m².

    The target was scanned from its own viewpoint, so its incidence on a wall — and with
    range noise its noise across the wall — is not the source's; near the sensor and at
    grazing incidence the two differ by a factor of a few. Each line's own scatter
    measures it; it is shrunk towards ``expected`` (the pooled target variance times the
    source's incidence share) with ``prior_dof`` degrees of freedom, so that lines of few
    points do not give wild values.
    """
    dof = np.maximum(lines.count - 2, 0).astype(float)
    return (dof * np.maximum(lines.scatter, 0.0) + prior_dof * expected) / (dof + prior_dof)


def covariance(jacobian: np.ndarray, residual: np.ndarray, points_target: np.ndarray,
               lines: LocalLines, config: ICPConfig, beam: np.ndarray | None = None,
               gate_sigmas: float = float("inf")) -> CovarianceEstimate:
    """Covariance of the registered pose (see the module docstring).

    Args:
        jacobian: ``(K, 3)`` derivatives of the inlier residuals by ``(x, y, theta)``.
        residual: ``(K,)`` inlier point-to-line residuals at the solution, m.
        points_target: ``(K, 2)`` the inlier source points in the target frame, m.
        lines: the target lines of the K residuals.
        config: ``target_noise``, ``sigma_floor`` and the covariance floors.
        beam: ``(K, 2)`` unit beam directions of the inlier source points in the target
            frame (range noise along them), or None for isotropic point noise.
        gate_sigmas: the inlier gate in robust sigmas (for the truncation correction).

    Returns:
        The :class:`CovarianceEstimate`; its covariance is symmetric positive definite.
    """
    n = len(residual)
    hessian = jacobian.T @ jacobian
    eigenvalues, eigenvectors = np.linalg.eigh(hessian)
    ok = bool(eigenvalues[0] > 1e-12 * max(eigenvalues[-1], 1e-300))
    inverse_eigenvalues = np.where(eigenvalues > 1e-12 * max(eigenvalues[-1], 1e-300),
                                   1.0 / np.maximum(eigenvalues, 1e-300), 0.0)
    hessian_inv = (eigenvectors * inverse_eigenvalues) @ eigenvectors.T

    sum_sq = float(residual @ residual) / truncated_variance_factor(gate_sigmas)
    floor_sq = config.sigma_floor**2
    if config.target_noise == "none":
        # The plain estimate: isotropic residual noise, the target taken as exact.
        var_source = var_target = max(sum_sq / max(n - 3, 1), floor_sq)
        cov = var_source * hessian_inv
        var_target = 0.0
    else:
        profile = incidence_profile(lines.normal, beam)                        # (K,)
        if config.target_noise == "same":
            var_target = 0.0  # set below, equal to the source's
            target_share = profile
        else:
            var_target = max(target_variance(lines, profile), floor_sq)
            target_share = target_line_variance(lines, var_target * profile) / var_target
        coeff = target_coefficients(points_target, lines) * np.sqrt(target_share)[:, None]
        # G = Jᵀ A_t, one 3x2 block per target point; A_t's row i holds c_iq n_iᵀ.
        rows, slots = np.nonzero(lines.neighbor_mask)
        owners = lines.neighbors[rows, slots]
        unique, inverse = np.unique(owners, return_inverse=True)
        weights = coeff[rows, slots][:, None] * lines.normal[rows]             # (E, 2)
        entries = (jacobian[rows][:, :, None] * weights[:, None, :]).reshape(-1, 6)
        blocks = np.column_stack([np.bincount(inverse, weights=entries[:, c],
                                              minlength=len(unique)) for c in range(6)])
        blocks = blocks.reshape(-1, 3, 2)
        target_info = np.einsum("lab,lcb->ac", blocks, blocks)                # G Gᵀ
        source_info = jacobian.T @ (profile[:, None] * jacobian)               # Jᵀ D J
        # Expected residual sum of squares per unit variance: tr((I-P) Σ (I-P)),
        # P = J H⁻¹ Jᵀ, for the source and the target parts.
        source_trace = max(float(np.sum(profile) - np.trace(hessian_inv @ source_info)),
                           1e-12)
        target_trace = max(float(np.sum(coeff**2) - np.trace(hessian_inv @ target_info)),
                           0.0)
        if config.target_noise == "same":
            var_source = max(sum_sq / (source_trace + target_trace), floor_sq)
            var_target = var_source
        else:
            var_source = max((sum_sq - var_target * target_trace) / source_trace, floor_sq)
        cov = hessian_inv @ (var_source * source_info + var_target * target_info) \
            @ hessian_inv

    cov = 0.5 * (cov + cov.T)
    if not ok:
        # A direction the pairs do not constrain at all: say so with a huge variance
        # instead of the zero a pseudo-inverse would put there.
        null = eigenvectors[:, inverse_eigenvalues == 0.0]
        cov += UNCONSTRAINED_VARIANCE * null @ null.T
    cov += np.diag([config.covariance_floor_xy**2, config.covariance_floor_xy**2,
                    config.covariance_floor_theta**2])
    return CovarianceEstimate(covariance=cov, sigma_source=math.sqrt(var_source),
                              sigma_target=math.sqrt(var_target), ok=ok)
