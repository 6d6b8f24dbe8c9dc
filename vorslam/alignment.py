"""The SE(2) transform between two frames from paired positions, with its covariance.

Two map segments (or a segment and the frame of GPS/RTK fixes) see the same robot
positions in their own frames. Zhang et al. ("Map construction and recovery method based
on RTK-aided monocular vision", Navigation Positioning and Timing, 2020, eqs. 2-3) join a
lost map to the current one with the similarity transform ``X_b = s R X_a + t`` that
minimises ``sum ||X_b,i - (s R X_a,i + t)||²`` over the paired positions; a laser measures
metres, so here the scale is 1 and the transform is a rigid SE(2) one: the 2D Kabsch /
Umeyama solution (Umeyama, "Least-squares estimation of transformation parameters between
two point patterns", IEEE TPAMI 13(4), 1991), weighted by the pairs' standard deviations.

Noise model: ``target_i = R source_i + t + e_i`` with ``e_i ~ N(0, σ_i² I)`` and
``σ_i² = σ_target,i² + σ_source,i²`` (an isotropic error stays isotropic under rotation).
The weighted least-squares optimum is exact in closed form (no iteration), and its
first-order covariance is ``(Jᵀ W J)⁻¹`` with ``J_i = [I₂, ∂(R source_i)/∂θ]`` at the
estimate and ``W = diag(1/σ_i²)``.

Preconditions (:class:`AlignmentConfig`): at least ``min_pairs`` pairs, spread over at
least ``min_baseline`` m along their principal axis (the source positions' extent): the
heading's standard deviation is about ``σ / baseline``, so pairs bunched in one spot fix
the translation but not the rotation. Collinear pairs are *not* degenerate in 2D: two
distinct points already fix a rigid planar transform. Otherwise :class:`AlignmentRefused`
says why. :func:`align_to_fixes` pairs a trajectory with absolute fixes first. Pure:
numpy only, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vorslam.errors import VorSLAMError
from vorslam.fixes import Fixes, interpolate_fixes
from vorslam.geometry import wrap_angle
from vorslam.params import param


@dataclass(frozen=True)
class AlignmentConfig:
    """Frame alignment from paired positions (absolute fixes): when to trust it."""

    min_pairs: int = param(
        3, unit="pairs", min=2,
        doc="fewest paired positions an alignment is estimated from (2 fix SE(2) exactly and "
            "leave no residual to check it by)")
    min_baseline: float = param(
        5.0, unit="m", min=0.0,
        doc="the pairs must spread at least this far along their principal axis (the "
            "heading's std is about the fixes' sigma over this)")
    max_fix_gap: float = param(
        2.0, unit="s", min=0.01,
        doc="fixes are interpolated to a scan's time only between two fixes at most this "
            "far apart (no extrapolation)")


class AlignmentRefused(VorSLAMError, ValueError):
    """The paired positions cannot determine the transform (too few, or too bunched)."""


@dataclass(frozen=True, eq=False)
class Alignment:
    """The transform from a source frame to a target frame, ``target = transform ⊕ source``.

    Attributes:
        transform: ``(3,)`` ``(tx, ty, theta)``: the source frame's pose in the target frame
            (m, m, rad); a point maps as ``R(theta) p + t``.
        covariance: ``(3, 3)`` first-order covariance of ``transform`` (SPD).
        pairs: number of paired positions used.
        baseline: extent of the source positions along their principal axis, m.
        rms: root-mean-square residual distance after alignment, m.
        chi2: weighted squared residual ``sum |r_i|² / σ_i²``; chi-square with
            ``2 pairs - 3`` degrees of freedom when the sigmas are right.
    """

    transform: np.ndarray
    covariance: np.ndarray
    pairs: int
    baseline: float
    rms: float
    chi2: float

    @property
    def dof(self) -> int:
        """Degrees of freedom of :attr:`chi2`."""
        return 2 * self.pairs - 3


def principal_extent(points: np.ndarray) -> float:
    """Extent (m) of ``points (N, 2)`` along their principal axis (the direction of largest
    spread): the length a straight run covers, 0 for coincident points."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(points) < 2:
        return 0.0
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    along = centred @ vectors[:, -1]
    return float(along.max() - along.min())


def align_se2(
    source: np.ndarray,
    target: np.ndarray,
    sigma: np.ndarray | float,
    config: AlignmentConfig | None = None,
    source_sigma: np.ndarray | float = 0.0,
) -> Alignment:
    """The rigid transform ``target ≈ R source + t`` by weighted least squares (seed eqs. 2-3
    with scale 1; 2D Umeyama), and its covariance.

    Args:
        source: ``(N, 2)`` positions in the source frame, m.
        target: ``(N, 2)`` the same positions in the target frame, m (e.g. GPS fixes).
        sigma: ``(N,)`` or scalar standard deviation per coordinate of ``target``, m (> 0).
        config: the preconditions (default :class:`AlignmentConfig`).
        source_sigma: ``(N,)`` or scalar standard deviation per coordinate of ``source``
            (m, >= 0), added in quadrature.

    Returns:
        The :class:`Alignment`.

    Raises:
        AlignmentRefused: fewer than ``min_pairs`` pairs, or a baseline under
            ``min_baseline``.
        ValueError: shapes that do not match, non-finite values, sigmas not > 0.
    """
    config = config if config is not None else AlignmentConfig()
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if source.ndim != 2 or source.shape[1] != 2 or source.shape != target.shape:
        raise ValueError(f"align_se2: source {source.shape} and target {target.shape} must "
                         "both be (N, 2)")
    n = len(source)
    variance = (np.broadcast_to(np.asarray(sigma, dtype=float), (n,)) ** 2
                + np.broadcast_to(np.asarray(source_sigma, dtype=float), (n,)) ** 2)
    if not (np.isfinite(source).all() and np.isfinite(target).all()):
        raise ValueError("align_se2: positions must be finite")
    if not (np.isfinite(variance).all() and (variance > 0).all()):
        raise ValueError("align_se2: every pair needs a finite sigma > 0")
    if n < config.min_pairs:
        raise AlignmentRefused(f"{n} paired position(s); at least {config.min_pairs} needed")
    baseline = principal_extent(source)
    if baseline < config.min_baseline or baseline == 0.0:
        raise AlignmentRefused(
            f"the {n} paired positions spread over {baseline:.2f} m; at least "
            f"{config.min_baseline:g} m needed (the heading is not determined)")

    weight = 1.0 / variance
    w = weight / weight.sum()
    source_mean = w @ source
    target_mean = w @ target
    a = source - source_mean
    b = target - target_mean
    # The weighted cross terms: cos and sin of the optimal rotation, up to a positive factor.
    c = float(np.sum(weight * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    s = float(np.sum(weight * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])))
    theta = math.atan2(s, c)
    rotation = np.array([[math.cos(theta), -math.sin(theta)],
                         [math.sin(theta), math.cos(theta)]])
    translation = target_mean - rotation @ source_mean
    rotated = source @ rotation.T
    residual = target - rotated - translation
    squared = np.sum(residual**2, axis=1)

    jacobian = np.zeros((n, 2, 3))
    jacobian[:, 0, 0] = 1.0
    jacobian[:, 1, 1] = 1.0
    jacobian[:, 0, 2] = -rotated[:, 1]
    jacobian[:, 1, 2] = rotated[:, 0]
    information = np.einsum("n,nki,nkj->ij", weight, jacobian, jacobian)
    covariance = np.linalg.inv(information)
    covariance = 0.5 * (covariance + covariance.T)
    return Alignment(
        transform=np.array([translation[0], translation[1], wrap_angle(theta)]),
        covariance=covariance, pairs=n, baseline=baseline,
        rms=float(math.sqrt(np.mean(squared))), chi2=float(np.sum(weight * squared)),
    )


def align_to_fixes(
    times: np.ndarray,
    positions: np.ndarray,
    fixes: Fixes,
    config: AlignmentConfig | None = None,
    position_sigma: np.ndarray | float = 0.0,
) -> Alignment:
    """The transform from a trajectory's frame to the fixes' frame (``fixes ≈ transform ⊕
    positions``): the fixes interpolated to the trajectory's times (seed Fig. 3, at most
    ``config.max_fix_gap`` s between the two fixes used), then :func:`align_se2`.

    Each fix enters at most one pair: a time whose fixes an earlier pair already used is
    skipped, so scans denser than the fixes do not count one fix's error several times
    (five scans between two 1 Hz fixes would make the covariance five times too small).
    At a fix's own time the pair is that fix alone; the scans at the fixes' times are thus
    chosen first when they exist.

    Args:
        times: ``(K,)`` the trajectory's times, s (increasing).
        positions: ``(K, 2)`` its positions in its own frame, m.
        fixes: the absolute fixes.
        config: preconditions and ``max_fix_gap``.
        position_sigma: ``(K,)`` or scalar standard deviation per coordinate of
            ``positions``, m.

    Raises:
        AlignmentRefused: too few pairs, or too short a baseline (see :func:`align_se2`).
    """
    config = config if config is not None else AlignmentConfig()
    times = np.asarray(times, dtype=float).reshape(-1)
    positions = np.asarray(positions, dtype=float).reshape(-1, 2)
    if len(times) != len(positions):
        raise ValueError(f"align_to_fixes: {len(times)} times for {len(positions)} positions")
    at = interpolate_fixes(fixes, times, config.max_fix_gap)
    exact = np.isin(times, fixes.timestamps)
    after = np.searchsorted(fixes.timestamps, times, side="right")
    # Exact hits first, so that a scan at a fix's time claims it before its neighbours do.
    order = np.concatenate((np.flatnonzero(at.valid & exact), np.flatnonzero(at.valid & ~exact)))
    used: set[int] = set()
    keep = []
    for k in order:
        needs = {int(after[k]) - 1} if exact[k] else {int(after[k]) - 1, int(after[k])}
        if needs & used:
            continue
        used |= needs
        keep.append(k)
    keep = np.sort(np.array(keep, dtype=int))
    sigma = np.broadcast_to(np.asarray(position_sigma, dtype=float), times.shape)
    return align_se2(positions[keep], at.xy[keep], at.sigma[keep], config, sigma[keep])
