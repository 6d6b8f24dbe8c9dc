"""Refinement of a corner observation by scan matching (paper eq. 17, docs/method.md step 6).

For an accepted pair (map feature ``f_i``, observed corner ``z_j``), the part ``o'_j`` of
the scan inside the feature's global cell ``VP_i`` is registered against the feature's
local map ``M_i^L`` (in ``F_fi``). The registration estimates the pose ``g`` that maps
robot-frame points into ``F_fi`` (``M ≈ g ⊕ p``), starting from ``g = ⊖z_j``; the refined
observation is ``z = ⊖g`` (the paper's ``z ← z ⊕ zz`` with ``zz = ⊖(g ⊕ z)``) and its
covariance, propagated from the registration's, replaces the corner's ``R_j``.

Points of the part farther than ``max_map_distance`` from the local map are dropped first,
so a wall seen past the map's end cannot drag the match along it. A failed registration
(too few points, a large correction, a low inlier ratio, a degenerate geometry such as one
straight wall) leaves the raw corner and its covariance, and is counted by reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from vorslam.geometry import inverse, inverse_jacobian, transform_points, wrap_angle
from vorslam.params import param
from vorslam.voronoi import LocalMaps


@dataclass(frozen=True)
class RefineConfig:
    """ICP refinement of corner observations (paper eq. 17)."""

    enabled: bool = param(
        False, unit="",
        doc="refine every accepted corner by ICP of its scan part against the feature's "
            "local map; off by default: the refinement study (README) measured refined "
            "observations less accurate than the raw corners here")
    max_map_distance: float = param(
        0.2, unit="m", min=0.0,
        doc="scan points farther than this from the local map are dropped before matching")
    min_map_points: int = param(
        25, unit="points", min=1,
        doc="a local map with fewer points is not matched against (failure too_few_points)")
    covariance_scale: float = param(
        1.0, unit="", min=0.1,
        doc="factor on the registration's covariance (1 = as scanmatch computed it)")

    PAPER = {"enabled": True}


@dataclass(frozen=True)
class Refinement:
    """The outcome of refining one observation."""

    z: np.ndarray  # (3,) refined corner in the robot frame (the raw one on failure)
    cov: np.ndarray  # (3, 3) its covariance (the raw one on failure)
    ok: bool
    failure: str | None
    points: int  # source points registered
    shift: float  # |translation| + |rotation| of the correction (m + rad)


def refine_observation(
    local_maps: LocalMaps,
    fid: int,
    slot: int,
    features_world: np.ndarray,
    part_robot: np.ndarray,
    z: np.ndarray,
    r: np.ndarray,
    config: RefineConfig,
    icp_config,
    sensor_origin: np.ndarray | None = None,
) -> Refinement:
    """Refine the observation ``z (3,)`` (covariance ``r (3, 3)``, robot frame) of feature
    ``fid`` (state ``slot``) by registering its scan part ``part_robot (N, 2)`` (robot
    frame) against the feature's local map."""
    import scanmatch

    target = local_maps.points(fid) if fid in local_maps else np.zeros((0, 2))
    if len(target) < config.min_map_points:
        return Refinement(z, r, False, "too_few_points", 0, 0.0)
    guess = inverse(z)
    source_feature = transform_points(guess, part_robot)
    # The part inside the global cell VP_i: nearer to f_i than to any other feature.
    world = transform_points(features_world[slot], source_feature)
    _, nearest = cKDTree(features_world[:, :2]).query(world)
    inside = nearest == slot
    if config.max_map_distance > 0:
        distance, _ = cKDTree(target).query(source_feature,
                                            distance_upper_bound=config.max_map_distance)
        inside &= np.isfinite(distance)
    source = part_robot[inside]
    result = scanmatch.match(source, target, guess, icp_config, sensor_origin)
    if not result.ok:
        return Refinement(z, r, False, result.failure, len(source), 0.0)
    refined = inverse(result.pose)
    jac = inverse_jacobian(result.pose)
    cov = config.covariance_scale * (jac @ result.covariance @ jac.T)
    cov = 0.5 * (cov + cov.T)
    correction = refined - z
    shift = float(np.hypot(correction[0], correction[1]) + abs(wrap_angle(correction[2])))
    return Refinement(refined, cov, True, None, len(source), shift)
