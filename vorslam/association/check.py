"""Shape-checked association (docs/method.md step 5): nearest neighbour proposes, the
shape of the surroundings decides.

For a candidate pair ``(f_i, f'_j)`` the map side (the local maps around ``f_i`` in
``F_fi``) and the observation side (the scan around ``f'_j`` in ``F_f'j``) are compared in
their own feature frames, so the test does not depend on the robot pose estimate. Two
scores: the paper's environment visibility (VS, VB; :mod:`vorslam.association.shape`) and,
beyond the paper, the ICP fitness (the outlier fraction of the observation side after
registering it onto the map side, and the size of that correction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from vorslam.association.shape import (
    bins_of,
    compare_profiles,
    front_half_plane,
    map_side,
    observation_side,
    visibility_profile,
)
from vorslam.geometry import transform_points
from vorslam.params import param
from vorslam.voronoi import LocalMaps

PASS = "pass"
FAIL = "fail"
UNKNOWN = "unknown"


@dataclass(frozen=True)
class ShapeCheckConfig:
    """Shape checks of proposed pairs: sides, VS/VB, ICP fitness, thresholds."""

    mode: str = param(
        "default", unit="", choices=("default", "paper"),
        doc="'default': the sides of docs/method.md step 5 over the full circle; 'paper': the "
            "observation clipped to the candidate's Voronoi cell, the candidate's own local "
            "map, only the half plane in front of the corner")
    radius: float = param(4.0, unit="m", min=0.1,
                          doc="R: points within this of the corner form each side")
    bins: int = param(1024, unit="bins", min=16,
                      doc="B: angular bins of the full circle (1024 = the URG-04LX's pi/512)")
    r_min: float = param(0.15, unit="m", min=0.0,
                         doc="points nearer than this to the corner (its own walls) ignored")
    gap: float = param(0.4, unit="m", min=0.0,
                       doc="empty runs of bins between points closer than this are filled")
    # The thresholds are a loose veto set by the association study (README): about the
    # 99.5-99.9th percentile of the right NN proposals, so the check costs ~1.3 % of them.
    vs_max: float = param(5.8, unit="m^2", min=0.0,
                          doc="a pair fails when VS exceeds this (paper: 0.2; study: the "
                              "99.9th percentile of right pairs)")
    vb_max: float = param(5.1, unit="rad", min=0.0,
                          doc="a pair fails when VB exceeds this (paper: pi/6; study: the "
                              "99.9th percentile of right pairs)")
    icp_fitness: bool = param(True, unit="",
                              doc="also score pairs by ICP fitness (beyond the paper)")
    icp_outlier_distance: float = param(
        0.1, unit="m", min=0.001,
        doc="an observation point farther than this from the map side after alignment is "
            "an outlier")
    icp_thinning: float = param(
        0.05, unit="m", min=0.0,
        doc="both sides are thinned to one point per square of this size before the ICP "
            "fitness (cost bound; 0 = no thinning)")
    icp_outlier_max: float = param(
        0.65, unit="", min=0.0, max=1.0,
        doc="a pair fails when the ICP outlier fraction exceeds this (study: the 99.5th "
            "percentile of right pairs)")
    icp_shift_max: float = param(
        2.4, unit="m", min=0.0,
        doc="a pair fails when the ICP correction is larger (translation + rotation at 1 m; "
            "study: the 99.9th percentile of right pairs)")
    icp_d2_max: float = param(
        1300.0, unit="", min=0.0,
        doc="a pair fails when the ICP correction, as a squared Mahalanobis distance under "
            "the corner's and the feature's covariances, exceeds this (a right pair's "
            "correction only undoes the corner's own extraction error; study: the 99th "
            "percentile of right pairs, whose ICP sometimes slides along a corridor)")
    min_side_points: int = param(
        30, unit="points", min=1,
        doc="a side with fewer points makes the check 'unknown' (NN decides)")
    max_candidates: int = param(3, unit="candidates", min=1,
                                doc="gated candidates checked per observation, nearest first")
    choice: str = param(
        "joint", unit="", choices=("joint", "veto", "nearest", "best"),
        doc="which candidate an observation gets: 'joint' = the scan's pairs chosen jointly "
            "(JCBB's test) among the candidates that pass, ties in size broken by the "
            "shape scores, a corner with two passing candidates the joint test cannot "
            "tell apart deferred; 'veto' = NN's proposal unless its check fails (then "
            "none), 'nearest' = the nearest candidate (D²) that passes, 'best' = the "
            "passing candidate with the best score; the study measured "
            "'best' accepting more wrong pairs than NN alone")
    defer_margin: float = param(
        0.5, unit="", min=0.0,
        doc="choice 'joint': a corner is deferred when a rival passing candidate fits the "
            "scan jointly as well and its shape cost (VS, VB, ICP outliers, each over its "
            "threshold, summed) is at most this much worse than the chosen one's; a "
            "rival worse by more loses (set on constructed corridor cases: a corridor "
            "end separates by ~1.2, look-alike pilasters by < 0.1)")
    duplicate_distance: float = param(
        0.15, unit="m", min=0.0,
        doc="choice 'joint': a rival whose vertex is nearer than this to the chosen "
            "feature's is the same corner mapped twice, not a look-alike: no deferral (on "
            "the corridor every deferral was such a pair, 2-6 cm apart; look-alikes are a "
            "pitch apart, >= 0.3 m)")
    icp_on_tracks: bool = param(
        False, unit="",
        doc="choice 'joint': also run the ICP fitness on a pair whose VS/VB already "
            "decides it: the feature's only passing candidate, uncontested, matched at the "
            "previous scan (a continuing track; the ICP fitness costs ~9 ms a pair)")
    icp_every_method: bool = param(
        False, unit="",
        doc="methods nn and jcbb: also compute the ICP fitness of their NN pairs (VS and VB "
            "are always computed); costs a few milliseconds per corner, so it is for studies")
    revisit_steps: int = param(
        100, unit="steps", min=1,
        doc="a pair is a revisit when its feature was last seen more than this many steps "
            "ago; choices veto/nearest/best: a set of pairs with a revisit must also be "
            "jointly compatible; 'joint' (which tests every scan jointly): a revisit gets "
            "the ICP fitness")

    PAPER = {"mode": "paper", "vs_max": 0.2, "vb_max": float(np.pi / 6), "icp_fitness": False,
             "choice": "nearest"}


@dataclass(frozen=True)
class PairScore:
    """The scores of one candidate pair and the check's verdict."""

    vs: float
    vb: float
    icp_outlier: float
    icp_shift: float
    verdict: str  # pass, fail, unknown
    reason: str = ""
    icp_d2: float = float("nan")

    @classmethod
    def unknown(cls, reason: str) -> PairScore:
        """A pair whose sides are too thin to compare."""
        nan = float("nan")
        return cls(nan, nan, nan, nan, UNKNOWN, reason)


def icp_fitness(map_points: np.ndarray, observation_points: np.ndarray, icp_config,
                outlier_distance: float, compared: np.ndarray | None = None
                ) -> tuple[float, float, np.ndarray | None]:
    """Register the observation side onto the map side (identity guess: both are in the
    hypothesised common frame) and measure how well it fits.

    Returns the fraction of the ``compared`` observation points (default all) farther
    than ``outlier_distance`` from the map side after alignment, the size of the
    correction (m, translation plus heading at 1 m) and the correction ``(3,)`` (None when
    ICP gave no pose).
    """
    import scanmatch

    # One target for the registration and the outlier count; only the pose is used, so
    # no covariance (a fifth of a registration's cost).
    target = scanmatch.Target.from_points(map_points, icp_config)
    result = scanmatch.match_target(observation_points, target, np.zeros(3), icp_config,
                                    with_covariance=False)
    # The refinement's failure tests do not apply here: a partly mapped cell gives a low
    # inlier ratio and a corridor a degenerate Hessian, yet the alignment is what is
    # scored. Only without any estimate does the identity stand.
    has_pose = result.failure not in ("too_few_points",) and np.all(np.isfinite(result.pose))
    pose = result.pose if has_pose else np.zeros(3)
    points = observation_points if compared is None else observation_points[compared]
    if len(points) == 0:
        return float("nan"), float("nan"), pose if has_pose else None
    moved = transform_points(pose, points)
    outliers = float(np.mean(target.nearest(moved, outlier_distance) < 0))
    shift = float(np.hypot(pose[0], pose[1]) + abs(pose[2]))
    return outliers, shift, pose if has_pose else None


def thin(points: np.ndarray, cell: float) -> np.ndarray:
    """One point per ``cell`` m square (the first in order): an even subsample that keeps
    the shape while bounding the cost of the ICP fitness."""
    if len(points) == 0 or cell <= 0:
        return points
    keys = np.floor(points / cell).astype(np.int64)
    _, first = np.unique(keys[:, 0] * 1_000_003 + keys[:, 1], return_index=True)
    return points[np.sort(first)]


class ShapeChecker:
    """Scores candidate pairs against the local maps of one step."""

    def __init__(self, config: ShapeCheckConfig, icp_config=None) -> None:
        self.config = config
        self.icp_config = icp_config
        self._front = front_half_plane(config.bins)

    def score(self, local_maps: LocalMaps, features_world: np.ndarray, ids: np.ndarray,
              slot: int, points_robot: np.ndarray, corner_robot: np.ndarray,
              use_icp: bool | None = None, corner_cov: np.ndarray | None = None,
              feature_cov: np.ndarray | None = None, cache: dict | None = None) -> PairScore:
        """Score the pair (feature in ``slot``, observed corner ``corner_robot (3,)``) with the
        scan's points ``points_robot (N, 2)``; VS/VB always, ICP fitness if enabled (its
        correction normalised by ``corner_cov`` (robot frame) and ``feature_cov`` (world
        frame) when both are given). ``cache`` (a dict the caller owns) keeps each side and
        its profile for the next pair that shares it: valid only while the map and the
        scan stay the same (one association stage)."""
        cfg = self.config
        paper = cfg.mode == "paper"
        cache = {} if cache is None else cache
        key_map = ("map", int(slot))
        if key_map not in cache:
            points = map_side(local_maps, features_world, ids, slot, cfg.radius,
                              with_neighbours=not paper)
            cache[key_map] = (points, visibility_profile(points, cfg.bins, cfg.r_min, cfg.gap)
                              if len(points) >= cfg.min_side_points else None)
        map_points, profile_map = cache[key_map]
        # The paper's variant clips the observation to the candidate's cell: per pair.
        key_obs = ("obs", tuple(np.asarray(corner_robot, dtype=float)),
                   int(slot) if paper else -1)
        if key_obs not in cache:
            points = observation_side(points_robot, corner_robot, cfg.radius)
            if paper and len(points):
                points = points[_in_cell(points, features_world, slot)]
            cache[key_obs] = (points, visibility_profile(points, cfg.bins, cfg.r_min, cfg.gap)
                              if len(points) >= cfg.min_side_points else None)
        obs_points, profile_obs = cache[key_obs]
        if profile_map is None:
            return PairScore.unknown("map_side_empty")
        if profile_obs is None:
            return PairScore.unknown("observation_side_empty")
        visibility = compare_profiles(profile_map, profile_obs, self._front if paper else None)
        outliers = shift = d2 = float("nan")
        failed = []
        if visibility.vs > cfg.vs_max:
            failed.append("vs")
        if visibility.vb > cfg.vb_max:
            failed.append("vb")
        if (cfg.icp_fitness if use_icp is None else use_icp) and self.icp_config is not None:
            # Only where both sides see something can the map contradict the scan: the
            # scan also sees places the map has not mapped yet (they are not outliers).
            both = profile_map.covered & profile_obs.covered
            obs_thin = thin(obs_points, cfg.icp_thinning)
            compared = both[bins_of(obs_thin, cfg.bins)]
            outliers, shift, correction = icp_fitness(
                thin(map_points, cfg.icp_thinning), obs_thin, self.icp_config,
                cfg.icp_outlier_distance, compared)
            if correction is not None and corner_cov is not None and feature_cov is not None:
                d2 = correction_d2(correction, corner_robot, corner_cov,
                                   features_world[slot], feature_cov)
            if outliers > cfg.icp_outlier_max:
                failed.append("icp_outlier")
            if shift > cfg.icp_shift_max:
                failed.append("icp_shift")
            if d2 > cfg.icp_d2_max:
                failed.append("icp_d2")
        verdict = FAIL if failed else PASS
        return PairScore(visibility.vs, visibility.vb, outliers, shift, verdict,
                         ",".join(failed), d2)


def _in_own_frame(cov: np.ndarray, heading: float) -> np.ndarray:
    """A pose covariance ``(3, 3)`` re-expressed in a frame turned by ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot @ cov @ rot.T


def correction_d2(correction: np.ndarray, corner_robot: np.ndarray, corner_cov: np.ndarray,
                  feature_world: np.ndarray, feature_cov: np.ndarray) -> float:
    """The squared Mahalanobis size of an ICP correction ``(3,)`` (observation side onto
    map side, in the corner's frame): for the right pair it is the corner's extraction
    error relative to the feature, with covariance the corner's ``(3, 3)`` (robot frame)
    plus the feature's ``(3, 3)`` (world frame), each turned into its own corner frame."""
    total = (_in_own_frame(corner_cov, float(corner_robot[2]))
             + _in_own_frame(feature_cov, float(feature_world[2])))
    try:
        return float(correction @ np.linalg.solve(total, correction))
    except np.linalg.LinAlgError:
        return float("inf")


def _in_cell(points_feature: np.ndarray, features_world: np.ndarray, slot: int) -> np.ndarray:
    """``(N,)`` which points (given in feature ``slot``'s frame) lie in its Voronoi cell."""
    world = transform_points(features_world[slot], points_feature)
    _, nearest = cKDTree(features_world[:, :2]).query(world)
    return nearest == slot
