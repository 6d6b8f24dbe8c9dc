"""Feature fusion across joined map segments: which landmarks of two segments are one corner.

After a tracking loss the new map segment (:mod:`vorslam.recovery`) maps again the corners
around the robot that an older segment mapped already: copies that nothing ties while the
segments are apart. Once the segments are joined (fixes, a loop, a relocalisation) the
graph's estimate brings the copies near each other, but only to the join's accuracy — with
σ = 0.5 m fixes a segment's heading is known to a few degrees, a metre at its far end —,
so the pairing must weigh the whole joint uncertainty, not a fixed distance.

:func:`pair_landmarks` pairs landmarks by the joint-compatibility test of map joining
(Tardós et al. 2002; branch and bound and the extension of :mod:`vorslam.mapjoin`), on the
relative pose of the two landmarks of each pair, with the graph's *joint* marginal of
those landmarks (:meth:`vorslam.backend.graph.GraphBackend.joint_marginal`): the
segments' common error (a shifted, turned segment) is correlated over its landmarks, which
is what makes a set of pairs testable jointly where each pair alone could match a
look-alike. A descriptor test (kind, opening angle) and the shape check of the two dense
maps (:func:`dense_maps_agree`) restrict the candidates. Pure: no I/O, no printing.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vorslam.association.jcbb import branch_and_bound
from vorslam.mapjoin import IDENTITY_VARIANCE, _chi2_gate, _extend

Compatible = Callable[[int, int], bool]
"""``compatible(survivor id, duplicate id)``: whether the two features may be one corner."""


def pair_landmarks(estimates: np.ndarray, covariance: np.ndarray, ids: np.ndarray,
                   compatible: Compatible | None = None, gate_probability: float = 0.99,
                   max_distance: float = float("inf"), max_nodes: int = 20000,
                   unique: bool = False) -> tuple[list[tuple[int, int]], float]:
    """The jointly compatible pairs ``[(duplicate id, survivor id)]`` among landmarks.

    A pair is tested on the relative pose ``⊖f_survivor ⊕ f_duplicate`` (zero when the two
    are one corner), not on the world-frame difference: a segment's common error — its
    heading only known to a few degrees, or not at all before a join — moves both the same
    way, and the relative pose is blind to it exactly (linearized, a common turn of
    landmarks 2.4 m apart put 7 m of standard deviation on their world difference and
    paired corners one bay of arches apart).

    Args:
        estimates: ``(k, 3)`` world-frame ``(x, y, phi)`` (m, rad) of the landmarks ``ids
            (k,)``.
        covariance: ``(3k, 3k)`` their joint covariance, same order.
        compatible: ``compatible(survivor, duplicate)``: whether the two may be one corner
            (descriptors, shape; which of the two would survive); None: every pair.
        gate_probability: χ² probability of the individual (3 dof) and joint (3p dof)
            gates.
        max_distance: m; pairs farther apart in ``estimates`` are never paired.
        max_nodes: branch and bound's node limit.
        unique: refuse the pairing (none is returned) when another one, in which no
            landmark keeps its partner, pairs as many: a periodic place (arches a bay
            apart) that the uncertainty cannot tell apart.

    Returns:
        The pairs, sorted, and their joint NIS (0 with none). A landmark is the duplicate
        of one pair at most and the survivor of one at most (chains: :func:`resolve`).
    """
    from vorslam.geometry import relative, relative_jacobians, wrap_angle

    ids = np.asarray(ids, dtype=int).reshape(-1)
    k = len(ids)
    estimates = np.asarray(estimates, dtype=float).reshape(k, 3)
    covariance = np.asarray(covariance, dtype=float)
    if covariance.shape != (3 * k, 3 * k):
        raise ValueError(f"pair_landmarks: covariance {covariance.shape}, expected "
                         f"{(3 * k, 3 * k)}")
    if k < 2:
        return [], 0.0
    covariance = 0.5 * (covariance + covariance.T)

    def innovation(pairs: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
        """The stacked relative poses ``(3p,)`` of (duplicate slot, survivor slot) pairs
        and their covariance ``(3p, 3p)``."""
        dup = np.array([j for j, _ in pairs])
        sur = np.array([s for _, s in pairs])
        nu = relative(estimates[sur], estimates[dup]).reshape(-1, 3)
        nu[:, 2] = wrap_angle(nu[:, 2])
        j_sur, j_dup = relative_jacobians(estimates[sur], estimates[dup])
        H = np.zeros((3 * len(pairs), 3 * k))
        for row, (j, s) in enumerate(pairs):
            H[3 * row:3 * row + 3, 3 * s:3 * s + 3] = j_sur[row]
            H[3 * row:3 * row + 3, 3 * j:3 * j + 3] = j_dup[row]
        S = H @ covariance @ H.T + IDENTITY_VARIANCE * np.eye(3 * len(pairs))
        return nu.reshape(-1), 0.5 * (S + S.T)

    def nis_of(pairs: list[tuple[int, int]]) -> float:
        nu, S = innovation(pairs)
        try:
            return float(nu @ np.linalg.solve(S, nu))
        except np.linalg.LinAlgError:
            return float("inf")

    def gate(dof: int) -> float:
        return _chi2_gate(gate_probability, dof)

    xy = estimates[:, :2]
    gap = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    candidates = []
    for j in range(k):
        options = []
        for s in np.flatnonzero(gap[j] <= max_distance).tolist():
            if s == j or (compatible is not None and not compatible(int(ids[s]), int(ids[j]))):
                continue
            d2 = nis_of([(j, s)])
            if d2 < gate(3):
                options.append((d2, s))
        candidates.append(np.array([s for _, s in sorted(options)], dtype=int))
    pairs, nis, _, _ = branch_and_bound(candidates, nis_of, gate, max_nodes)
    pairs, nis = _extend(pairs, nis, candidates, nis_of, gate)
    if unique and pairs:
        partner = dict(pairs)
        others = [c[c != partner[j]] if j in partner else c for j, c in enumerate(candidates)]
        rival, rival_nis, _, _ = branch_and_bound(others, nis_of, gate, max_nodes)
        rival, _ = _extend(rival, rival_nis, others, nis_of, gate)
        if len(rival) >= len(pairs):
            return [], 0.0
    out = sorted((int(ids[j]), int(ids[s])) for j, s in pairs)
    return out, (float(nis) if out else 0.0)


def dense_maps_agree(older_points: np.ndarray, newer_points: np.ndarray, shape_config
                     ) -> bool | None:
    """The shape check (docs/method.md step 5: visibility profiles, VS and VB) of two
    features' dense local maps, each ``(N, 2)`` in its own feature's frame — the frame they
    share if the two are one corner. None when either side is too thin to compare."""
    from vorslam.association.shape import compare_profiles, visibility_profile

    cfg = shape_config
    if len(older_points) < cfg.min_side_points or len(newer_points) < cfg.min_side_points:
        return None
    a = visibility_profile(np.asarray(older_points, dtype=float), cfg.bins, cfg.r_min, cfg.gap)
    b = visibility_profile(np.asarray(newer_points, dtype=float), cfg.bins, cfg.r_min, cfg.gap)
    visibility = compare_profiles(a, b)
    return bool(visibility.vs <= cfg.vs_max and visibility.vb <= cfg.vb_max)


def resolve(fused: dict[int, int]) -> dict[int, int]:
    """Every fused feature ``dup -> survivor`` with the survivor followed to the one that
    is left (a survivor may have been fused into an older one later)."""
    out = {}
    for dup in fused:
        survivor = fused[dup]
        seen = {dup}
        while survivor in fused and survivor not in seen:
            seen.add(survivor)
            survivor = fused[survivor]
        out[int(dup)] = int(survivor)
    return out
