"""2D registration: kiss-icp coarse-to-fine, point-to-line Gauss-Newton polish, covariance.

``match(source, target, initial_guess, config)`` finds the pose that maps the source
points into the target frame (``target ≈ pose ⊕ source``):

1. kiss-icp point-to-point ICP from the initial guess (correspondences within
   ``kiss_distance``);
2. point-to-line Gauss-Newton against the target's local lines (kiss-icp has none),
   pairs within ``coarse_distance`` and then, gated, within ``fine_distance``;
3. the covariance of the result (:mod:`scanmatch.covariance`) and the failure tests.

Failure reasons (``MatchResult.failure``, counted per reason in ``summary.json``):
``too_few_points``, ``empty_target``, ``registration_failed``, ``out_of_plane``,
``degenerate``, ``low_inlier_ratio``, ``not_converged``, ``large_correction``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmatch._kiss import KissRegistration
from scanmatch._se2 import rotation, wrap_angle
from scanmatch.config import ICPConfig
from scanmatch.covariance import CovarianceEstimate, covariance, incidence_profile, median
from scanmatch.target import Target

FAILURE_REASONS = ("too_few_points", "empty_target", "registration_failed", "out_of_plane",
                   "degenerate", "low_inlier_ratio", "not_converged", "large_correction")

# kiss-icp's own pipeline scales its Geman-McClure kernel as sigma / 3 with a
# correspondence distance of 3 sigma, i.e. kernel = distance / 9.
_KERNEL_PER_DISTANCE = 1.0 / 9.0
# 1.4826 * MAD is the standard deviation of a normal sample.
_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class MatchResult:
    """The outcome of one registration.

    Attributes:
        pose: ``(3,)`` pose ``(x, y, theta)`` mapping source points into the target frame
            (``target ≈ pose ⊕ source``), m and rad.
        covariance: ``(3, 3)`` covariance of ``pose`` (m², m·rad, rad²); NaN when no
            estimate could be made (too few points, empty target).
        correspondences: point-to-line pairs (inliers) used in the final estimate.
        inlier_ratio: ``correspondences`` / number of source points.
        rms: RMS point-to-line residual of the inliers, m.
        cost: truncated alignment cost in [0, 1]: mean over all source points of
            ``min(r², d²) / d²`` with ``d = fine_distance`` (an unpaired point counts 1).
        converged: the point-to-line iterations met ``gn_tolerance``.
        degenerate: ``min_eigenvalue`` is below ``degenerate_eigenvalue`` (e.g. a single
            straight wall).
        failure: None on success, else one of :data:`FAILURE_REASONS`.
        iterations: point-to-line Gauss-Newton iterations run.
        min_eigenvalue: constraint strength of the pairs, the smallest eigenvalue of the
            normalised point-to-line information per point (dimensionless, see
            ``_constraint_strength``): ~0 for a straight wall, 1/8 for an L corner.
        sigma_source: estimated noise std of the source points across the lines, m.
        sigma_target: noise std of the target points across their lines, m.
        initial_guess: ``(3,)`` the initial guess the registration started from.
    """

    pose: np.ndarray
    covariance: np.ndarray
    correspondences: int = 0
    inlier_ratio: float = 0.0
    rms: float = float("nan")
    cost: float = 1.0
    converged: bool = False
    degenerate: bool = False
    failure: str | None = None
    iterations: int = 0
    min_eigenvalue: float = 0.0
    sigma_source: float = float("nan")
    sigma_target: float = float("nan")
    initial_guess: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def ok(self) -> bool:
        """True when the registration succeeded (``failure is None``)."""
        return self.failure is None


def _no_estimate(guess: np.ndarray, reason: str, n_source: int = 0) -> MatchResult:
    return MatchResult(pose=guess.copy(), covariance=np.full((3, 3), np.nan),
                       failure=reason, initial_guess=guess.copy(),
                       cost=1.0 if n_source else float("nan"))


@dataclass
class _Pairs:
    """The point-to-line pairs of the source at one pose (inlier rows only, except masks)."""

    inlier: np.ndarray          # (N,) bool: paired, on a line, inside the residual gate
    target_index: np.ndarray    # (K,) nearest target point of each inlier
    mean: np.ndarray            # (K, 2) centroids of their lines, m
    normal: np.ndarray          # (K, 2) normals of their lines
    residual: np.ndarray        # (K,) inlier residuals, m
    points_target: np.ndarray   # (K, 2) inlier source points in the target frame, m
    beam: np.ndarray | None     # (K, 2) their unit beam directions (range noise model)
    gate_sigmas: float          # the residual gate in robust sigmas (inf when not applied)

    @property
    def count(self) -> int:
        return len(self.residual)


def _beams(source: np.ndarray, source_origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
    beam = (source - source_origin) @ rot.T
    return beam / np.maximum(np.sqrt(np.einsum("ij,ij->i", beam, beam)), 1e-12)[:, None]


def _pair(source: np.ndarray, target: Target, pose: np.ndarray, config: ICPConfig,
          max_distance: float, gated: bool, source_origin: np.ndarray) -> _Pairs:
    """Pair each source point with the line of its nearest target point within
    ``max_distance``; with ``gated``, residuals beyond the robust gate are outliers.

    The gate is on residuals divided by their expected noise share (the incidence profile
    of ``noise_model = "range"``): walls seen at grazing incidence are quieter across
    themselves than walls facing the sensor, and one gate in metres would cut the noisy
    ones' tails and make their residuals look quieter than they are.
    """
    rot = rotation(pose[2])
    points_target = source @ rot.T + pose[:2]
    index = target.nearest(points_target, max_distance)
    rows = np.flatnonzero(index >= 0)
    index = index[rows]
    mean, normal, on_line = target.line_geometry(index)
    if not np.all(on_line):
        rows, index, mean, normal = rows[on_line], index[on_line], mean[on_line], normal[on_line]
    points = points_target[rows]
    residual = np.einsum("ij,ij->i", normal, points - mean)
    beam = _beams(source[rows], source_origin, rot) if config.noise_model == "range" else None
    gate_sigmas = float("inf")
    if gated and len(rows):
        profile = incidence_profile(normal, beam)
        scaled = np.abs(residual) / np.sqrt(profile)
        sigma = _MAD_TO_SIGMA * median(scaled)
        keep = ((scaled <= config.residual_gate * sigma)
                | (np.abs(residual) <= config.min_residual_gate))
        if sigma > 0.0:
            gate_sigmas = config.residual_gate
        if not np.all(keep):
            rows, index, mean, normal = rows[keep], index[keep], mean[keep], normal[keep]
            points, residual = points[keep], residual[keep]
            beam = None if beam is None else beam[keep]
    inlier = np.zeros(len(source), dtype=bool)
    inlier[rows] = True
    return _Pairs(inlier=inlier, target_index=index, mean=mean, normal=normal,
                  residual=residual, points_target=points, beam=beam, gate_sigmas=gate_sigmas)


def _jacobian(pairs: _Pairs, pose: np.ndarray) -> np.ndarray:
    """``(K, 3)`` derivatives of the inlier residuals by ``(x, y, theta)`` of ``pose``."""
    normal = pairs.normal
    arm = pairs.points_target - pose[:2]                      # R p, target frame
    d_theta = normal[:, 1] * arm[:, 0] - normal[:, 0] * arm[:, 1]
    return np.column_stack((normal, d_theta))


def _constraint_strength(points_target: np.ndarray, normal: np.ndarray) -> float:
    """How well the pairs pin the pose down, per point (dimensionless; 0 = degenerate).

    The smaller of: the smallest eigenvalue of the translational information left when the
    rotation is free (Schur complement of the point-to-line Hessian, per point; a straight
    wall gives ~0 along itself, an L corner 1/8), and the rotational information left
    when the translation is free, per point and divided by the squared RMS extent of the
    points about their centroid (a circle gives ~0). Rotation is taken about the centroid.
    """
    centred = points_target - points_target.mean(axis=0)
    extent_sq = float(np.mean(np.sum(centred**2, axis=1)))
    if extent_sq <= 0.0:
        return 0.0
    rot = np.einsum("ij,ij->i", normal, np.column_stack((-centred[:, 1], centred[:, 0])))
    jac = np.column_stack((normal, rot))
    info = jac.T @ jac / len(jac)
    h_tt, h_tr, h_rr = info[:2, :2], info[:2, 2], info[2, 2]
    if h_rr <= 0.0:
        return 0.0
    translational = float(np.linalg.eigvalsh(h_tt - np.outer(h_tr, h_tr) / h_rr)[0])
    try:
        rotational = float(h_rr - h_tr @ np.linalg.solve(h_tt, h_tr)) / extent_sq
    except np.linalg.LinAlgError:
        return 0.0
    return max(min(translational, rotational), 0.0)


def _gauss_newton(source: np.ndarray, target: Target, pose: np.ndarray, config: ICPConfig,
                  max_distance: float, gated: bool, source_origin: np.ndarray
                  ) -> tuple[np.ndarray, bool, int, _Pairs | None]:
    """Point-to-line Gauss-Newton from ``pose``, re-pairing every iteration.

    Returns ``(pose, converged, iterations, pairs)``; converged when a step is below
    ``gn_tolerance`` (m and rad) or the pairing repeats, within ``gn_max_iterations``;
    ``pairs`` is the last pairing (made before the last step), None if there was none.
    """
    pose = pose.copy()
    seen: set[bytes] = set()
    pairs = None
    for iteration in range(1, config.gn_max_iterations + 1):
        pairs = _pair(source, target, pose, config, max_distance, gated, source_origin)
        if pairs.count < config.min_points:
            return pose, False, iteration, pairs
        # Re-pairing can cycle: a point near the gate or between two target points
        # flips in and out and the pose steps back and forth by a fraction of the noise.
        # A pairing seen before is a fixed point of ICP: stop there.
        pairing = pairs.inlier.tobytes() + pairs.target_index.tobytes()
        if pairing in seen:
            return pose, True, iteration, pairs
        seen.add(pairing)
        jac = _jacobian(pairs, pose)
        try:
            step = -np.linalg.solve(jac.T @ jac, jac.T @ pairs.residual)
        except np.linalg.LinAlgError:
            return pose, False, iteration, pairs
        pose = pose + step
        pose[2] = wrap_angle(pose[2])
        if np.max(np.abs(step)) < config.gn_tolerance:
            return pose, True, iteration, pairs
    return pose, False, config.gn_max_iterations, pairs


def _moved(pairs: _Pairs, source: np.ndarray, pose: np.ndarray,
           source_origin: np.ndarray) -> _Pairs:
    """The same pairing with the source points, residuals and beams at ``pose``."""
    rot = rotation(pose[2])
    points = source[pairs.inlier] @ rot.T + pose[:2]
    residual = np.einsum("ij,ij->i", pairs.normal, points - pairs.mean)
    beam = None if pairs.beam is None else _beams(source[pairs.inlier], source_origin, rot)
    return _Pairs(inlier=pairs.inlier, target_index=pairs.target_index, mean=pairs.mean,
                  normal=pairs.normal, residual=residual, points_target=points, beam=beam,
                  gate_sigmas=pairs.gate_sigmas)


def match_target(source: np.ndarray, target: Target, initial_guess: np.ndarray,
                 config: ICPConfig | None = None,
                 registration: KissRegistration | None = None,
                 source_origin: np.ndarray | None = None,
                 with_covariance: bool = True) -> MatchResult:
    """Register ``source`` ``(N, 2)`` (source frame, m) onto a prepared :class:`Target`.

    Args:
        source: points in the source frame, m.
        target: the target, built for the same configuration (its voxel size and lines).
        initial_guess: ``(3,)`` starting pose (target ≈ pose ⊕ source), m and rad.
        config: parameters; defaults to ``target.config``.
        registration: a kiss-icp registration object to reuse (made from ``config`` if None).
        source_origin: ``(2,)`` the sensor position in the source frame, m (default: the
            origin, as for a scan in its laser or robot frame); the beams from it carry the
            range noise of ``noise_model = "range"``.
        with_covariance: False skips the covariance (NaN in the result; degeneracy is
            then judged by the constraint strength alone), for callers that use the pose
            only.

    Returns:
        The :class:`MatchResult`; check ``failure`` (None on success).
    """
    config = config if config is not None else target.config
    guess = np.asarray(initial_guess, dtype=float).reshape(3).copy()
    source = np.ascontiguousarray(source, dtype=np.float64).reshape(-1, 2)
    source_origin = (np.zeros(2) if source_origin is None
                     else np.asarray(source_origin, dtype=float).reshape(2))
    n_source = len(source)
    if n_source < config.min_points or len(target) < config.min_points:
        return _no_estimate(guess, "too_few_points", n_source)
    if registration is None:
        registration = KissRegistration(config.kiss_max_iterations, config.kiss_convergence,
                                        config.max_threads)

    coarse_source = source
    if n_source > config.kiss_max_points:
        coarse_source = source[np.linspace(0, n_source - 1, config.kiss_max_points).astype(int)]
    pose, failure = registration.align(coarse_source, target.voxel_map, guess,
                                       config.kiss_distance,
                                       config.kiss_distance * _KERNEL_PER_DISTANCE)
    if failure is not None:
        return _no_estimate(guess, failure, n_source)

    # Point-to-line, first at coarse_distance without the residual gate (so the few points
    # that constrain a weak direction, e.g. a door jamb along a corridor, still pull where
    # point-to-point ICP leaves them centimetres off), then at fine_distance gated.
    coarse_iterations = 0
    if config.coarse_distance > config.fine_distance:
        pose, _, coarse_iterations, _ = _gauss_newton(
            source, target, pose, config, config.coarse_distance, False, source_origin)
    pose, converged, fine_iterations, pairs = _gauss_newton(
        source, target, pose, config, config.fine_distance, True, source_origin)
    iterations = coarse_iterations + fine_iterations
    # At convergence the last pairing is the final one; re-pair only if it was cut short.
    if converged and pairs is not None:
        pairs = _moved(pairs, source, pose, source_origin)
    else:
        pairs = _pair(source, target, pose, config, config.fine_distance, True, source_origin)
    n_inliers = pairs.count
    inlier_ratio = n_inliers / n_source
    truncated = np.full(n_source, config.fine_distance**2)
    truncated[pairs.inlier] = np.minimum(pairs.residual**2, config.fine_distance**2)
    cost = float(np.mean(truncated) / config.fine_distance**2)
    if n_inliers < config.min_points:
        return MatchResult(pose=pose, covariance=np.full((3, 3), np.nan),
                           correspondences=n_inliers, inlier_ratio=inlier_ratio, cost=cost,
                           converged=converged, failure="too_few_points",
                           iterations=iterations, initial_guess=guess)

    jac = _jacobian(pairs, pose)
    if with_covariance:
        estimate: CovarianceEstimate = covariance(
            jac, pairs.residual, pairs.points_target, target.lines(pairs.target_index),
            config, pairs.beam, pairs.gate_sigmas)
    else:
        estimate = CovarianceEstimate(np.full((3, 3), np.nan), float("nan"), float("nan"),
                                      True)
    min_eig = _constraint_strength(pairs.points_target, pairs.normal)
    degenerate = min_eig < config.degenerate_eigenvalue or not estimate.ok

    correction_xy = float(np.hypot(*(pose[:2] - guess[:2])))
    correction_theta = abs(float(wrap_angle(pose[2] - guess[2])))
    failure = None
    if degenerate:
        failure = "degenerate"
    elif inlier_ratio < config.min_inlier_ratio:
        failure = "low_inlier_ratio"
    elif not converged:
        failure = "not_converged"
    elif (correction_xy > config.max_correction_xy
          or correction_theta > config.max_correction_theta):
        failure = "large_correction"
    return MatchResult(
        pose=pose, covariance=estimate.covariance, correspondences=n_inliers,
        inlier_ratio=inlier_ratio, rms=float(np.sqrt(np.mean(pairs.residual**2))), cost=cost,
        converged=converged, degenerate=degenerate, failure=failure, iterations=iterations,
        min_eigenvalue=min_eig, sigma_source=estimate.sigma_source,
        sigma_target=estimate.sigma_target, initial_guess=guess)


def screen_starts(source: np.ndarray, target: Target, starts: np.ndarray,
                  config: ICPConfig | None = None,
                  registration: KissRegistration | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Cheaply rank initial guesses for a multi-start search.

    Each start gets the kiss-icp stage alone (on at most ``kiss_max_points`` source
    points) and is scored by the fraction of those points with a target point within
    ``fine_distance`` afterwards. Run :func:`match_target` from the best few only.

    Args:
        source: ``(N, 2)`` points in the source frame, m.
        target: the prepared target.
        starts: ``(S, 3)`` initial guesses (target ≈ pose ⊕ source), m and rad.
        config: parameters; defaults to ``target.config``.
        registration: a kiss-icp registration object to reuse.

    Returns:
        ``(poses (S, 3), scores (S,))``: the poses after the kiss-icp stage and their
        overlap scores in [0, 1] (0 for a start kiss-icp could not register).
    """
    config = config if config is not None else target.config
    source = np.ascontiguousarray(source, dtype=np.float64).reshape(-1, 2)
    if len(source) > config.kiss_max_points:
        source = source[np.linspace(0, len(source) - 1, config.kiss_max_points).astype(int)]
    if registration is None:
        registration = KissRegistration(config.kiss_max_iterations, config.kiss_convergence,
                                        config.max_threads)
    starts = np.asarray(starts, dtype=float).reshape(-1, 3)
    poses = starts.copy()
    scores = np.zeros(len(starts))
    if len(source) == 0 or len(target) == 0:
        return poses, scores
    for k, start in enumerate(starts):
        pose, failure = registration.align(source, target.voxel_map, start,
                                           config.kiss_distance,
                                           config.kiss_distance * _KERNEL_PER_DISTANCE)
        if failure is not None:
            continue
        poses[k] = pose
        moved = source @ rotation(pose[2]).T + pose[:2]
        scores[k] = float(np.mean(target.nearest(moved, config.fine_distance) >= 0))
    return poses, scores


def match(source: np.ndarray, target: np.ndarray, initial_guess: np.ndarray | None = None,
          config: ICPConfig | None = None,
          source_origin: np.ndarray | None = None,
          with_covariance: bool = True) -> MatchResult:
    """Register ``source`` ``(N, 2)`` onto ``target`` ``(M, 2)`` (the simple front door).

    Args:
        source: points in the source frame, m.
        target: points in the target frame, m.
        initial_guess: ``(3,)`` starting pose ``(x, y, theta)`` with target ≈ pose ⊕ source
            (m, rad); identity if None.
        config: parameters (:class:`ICPConfig` defaults if None).
        source_origin: ``(2,)`` the sensor position in the source frame (default origin).
        with_covariance: False skips the covariance (see :func:`match_target`).

    Returns:
        The :class:`MatchResult` (pose, covariance, quality figures, failure reason).
        To match several sources or initial guesses against one target, build a
        :class:`Target` once and call :func:`match_target`.
    """
    config = config if config is not None else ICPConfig()
    guess = np.zeros(3) if initial_guess is None else np.asarray(initial_guess, dtype=float)
    return match_target(source, Target.from_points(target, config), guess, config,
                        source_origin=source_origin, with_covariance=with_covariance)
