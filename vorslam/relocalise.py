"""Relocalisation after a tracking loss: one scan registered against an older segment's map.

A new map segment (:mod:`vorslam.recovery`) starts where dead reckoning put it; when the
robot still sees the place the older segment mapped, its scan can say where it is in that
map. :func:`relocalise` searches as the loop closer does (:mod:`vorslam.loops.search`: a
multi-resolution correlative search over a window of poses, then ICP), over a window set
by ``backend.relocalise_xy`` / ``relocalise_theta`` around the dead-reckoned pose rather
than by the filter's covariance (which knows nothing of a kidnap), with the loop closer's
acceptance tests (score, ambiguity between the two best peaks, overlap, residual). A
repetitive place (a corridor's arches) gives two peaks of similar score: refused as
ambiguous. :func:`relocalise_global` is place recognition without a prior, for a robot
carried farther than any window: a coarse search over the whole older map at every
heading, its best distinct peaks refined, the best accepted only if no other place ranks
within ``max_ambiguity`` of it and ICP agrees. Pure: numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scanmatch import Target, match_target
from vorslam.geometry import rotation, transform_points, wrap_angle
from vorslam.loops.closer import voxel_subsample
from vorslam.loops.config import LoopConfig
from vorslam.loops.search import LikelihoodField, SearchResult, SearchWindow, correlative_search

if TYPE_CHECKING:
    from vorslam.backend.config import BackendConfig


@dataclass(frozen=True)
class Relocalisation:
    """A scan found in an older map: ``pose`` ``(3,)`` the robot in the map frame (m, rad),
    ``covariance`` ``(3, 3)`` its covariance (world-frame components, SPD), the search's
    ``score`` and ``ambiguity`` (second peak over the best), ICP's ``inlier_ratio``."""

    pose: np.ndarray
    covariance: np.ndarray
    score: float
    ambiguity: float
    inlier_ratio: float


@dataclass(frozen=True)
class Refusal:
    """A global search that joined nothing: ``reason`` (as :func:`relocalise`'s strings),
    and ``place`` ``(3,)`` the search's unambiguous best pose (map frame) when it got past
    the score and ambiguity tests (ICP then refused it), else None."""

    reason: str
    place: np.ndarray | None = None


def _subsample(points: np.ndarray, count: int) -> np.ndarray:
    if len(points) <= count:
        return points
    return points[np.linspace(0, len(points) - 1, count).astype(int)]


def relocalise(scan_points: np.ndarray, map_points: np.ndarray, predicted: np.ndarray,
               half_width: np.ndarray, config: LoopConfig,
               sensor_origin: np.ndarray | None = None,
               max_range: float = 0.0) -> Relocalisation | str:
    """Where the scan ``scan_points`` ``(N, 2)`` (robot frame, m) lies in the map
    ``map_points`` ``(M, 2)`` (map frame, m), searched within ``predicted ± half_width``
    (``(3,)`` each, m and rad): a :class:`Relocalisation`, or why not (``too_few_points``,
    ``low_score``, ``ambiguous``, ``registration_failed``, ``low_overlap``, ``high_rms``).
    With ``max_range`` > 0 only the scan's points within that distance (m) of the robot
    are used: the likelihood field covers what they can reach, and outdoors a 30 m reach
    made one attempt cost a second."""
    cfg = config
    scan_points = _within_range(scan_points, max_range)
    # One point per voxel, as the loop closer's submaps (ICP's target pairs badly with
    # many overlapping scans' raw points: 11 % of a scan paired on the column hall).
    map_points = voxel_subsample(np.asarray(map_points, dtype=float).reshape(-1, 2),
                                 cfg.submap_voxel)
    if len(scan_points) < cfg.min_points or len(map_points) < cfg.min_points:
        return "too_few_points"
    searched = _window_search(scan_points, map_points, np.asarray(predicted, dtype=float),
                              half_width, cfg)
    if isinstance(searched, str):
        return searched
    found, inside = searched
    if found.score < cfg.min_score:
        return "low_score"
    if found.ambiguity >= cfg.max_ambiguity:
        return "ambiguous"
    return _register(scan_points, map_points[inside], found.pose, found.score,
                     found.ambiguity, cfg, sensor_origin)


def _within_range(scan_points: np.ndarray, max_range: float) -> np.ndarray:
    scan_points = np.asarray(scan_points, dtype=float).reshape(-1, 2)
    if max_range > 0.0:
        scan_points = scan_points[np.hypot(scan_points[:, 0], scan_points[:, 1]) <= max_range]
    return scan_points


def _window_search(scan_points: np.ndarray, map_points: np.ndarray, predicted: np.ndarray,
                   half_width: np.ndarray, cfg: LoopConfig, min_score: float | None = None,
                   max_points: int | None = None) -> tuple[SearchResult, np.ndarray] | str:
    """The loop closer's correlative search of the scan (robot frame) over the window
    ``predicted ± half_width`` of the (voxelled) map, and which map points the scan can
    reach from it (ICP's target); ``too_few_points`` when the window sees too little."""
    predicted = predicted.reshape(3)
    half = np.maximum(np.asarray(half_width, dtype=float).reshape(3),
                      [cfg.search_resolution, cfg.search_resolution, 0.0])
    source = _subsample(scan_points, max_points or cfg.search_max_points)
    at_center = transform_points(predicted, source)
    reach = half[:2] + float(np.max(np.hypot(source[:, 0], source[:, 1]))) * 2.0 * math.sin(
        0.5 * min(float(half[2]), math.pi))
    region = (at_center.min(axis=0) - reach, at_center.max(axis=0) + reach)
    inside = np.all((map_points >= region[0]) & (map_points <= region[1]), axis=1)
    if np.count_nonzero(inside) < cfg.min_points:
        return "too_few_points"
    cells = 2.0 * float(np.max(half[:2])) / cfg.search_resolution + 1.0
    levels = max(1, math.ceil(math.log(max(cells / 4.0, 1.0))
                              / math.log(cfg.search_coarse_factor)))
    field = LikelihoodField(map_points, cfg.search_resolution, cfg.search_sigma,
                            cfg.search_coarse_factor, levels, region=region)
    found = correlative_search(source, field, SearchWindow(center=predicted, half_width=half),
                               cfg.search_angle_step, cfg.ambiguity_distance,
                               cfg.ambiguity_angle, ratio_of_interest=cfg.search_peak_ratio,
                               min_score=cfg.min_score if min_score is None else min_score,
                               max_peaks=cfg.search_peaks)
    return found, inside


def _register(scan_points: np.ndarray, target: np.ndarray, pose: np.ndarray, score: float,
              ambiguity: float, cfg: LoopConfig,
              sensor_origin: np.ndarray | None) -> Relocalisation | str:
    """ICP of the scan onto ``target`` ``(M, 2)`` from the search's ``pose`` and the loop
    closer's acceptance tests on it (overlap, residual)."""
    result = match_target(_subsample(scan_points, cfg.icp_max_points),
                          Target(target, cfg.icp_config()), pose,
                          cfg.icp_config(), source_origin=sensor_origin)
    if result.failure is not None or result.correspondences < cfg.min_points:
        return "registration_failed"
    if result.inlier_ratio < cfg.min_inlier_ratio:
        return "low_overlap"
    if result.rms > cfg.max_rms:
        return "high_rms"
    floor = np.diag([cfg.covariance_floor_xy**2, cfg.covariance_floor_xy**2,
                     cfg.covariance_floor_theta**2])
    covariance = cfg.covariance_scale * np.asarray(result.covariance, dtype=float) + floor
    return Relocalisation(pose=np.asarray(result.pose, dtype=float).copy(),
                          covariance=0.5 * (covariance + covariance.T),
                          score=score, ambiguity=ambiguity,
                          inlier_ratio=float(result.inlier_ratio))


@dataclass(frozen=True)
class GlobalSearch:
    """Settings of :func:`relocalise_global` (``backend.relocalise_global_*``).

    Attributes:
        resolution: cell of the coarse likelihood field, m.
        sigma: width of its likelihood around a map point, m.
        angle_step: heading spacing of the coarse search, rad (every heading is searched).
        margin: the coarse window is the bounding box of the older poses grown by this, m.
        candidates: coarse peaks refined (the best and its distinct competitors).
        min_score: coarse peaks below this mean likelihood are not sought.
        max_points: the scan (and context) is scored by an even subsample of this many
            points (more than the loop closer's: a place is told from its look-alikes by
            a door recess's few points).
        max_cells: the coarse window holds at most this many cells × headings; a larger
            one is searched at a coarser cell (the cost stays bounded; a huge map is
            searched less finely, and then more often refused than wrongly joined).
    """

    resolution: float = 0.1
    sigma: float = 0.1
    angle_step: float = math.radians(2.0)
    margin: float = 1.0
    candidates: int = 4
    min_score: float = 0.4
    max_points: int = 400
    max_cells: int = 20_000_000

    @classmethod
    def from_backend(cls, cfg: BackendConfig) -> GlobalSearch:
        """The settings ``backend.relocalise_global_*`` of a back-end configuration."""
        return cls(resolution=cfg.relocalise_global_resolution,
                   sigma=cfg.relocalise_global_resolution,
                   angle_step=cfg.relocalise_global_angle_step,
                   margin=cfg.relocalise_global_margin,
                   candidates=cfg.relocalise_global_candidates,
                   min_score=cfg.relocalise_global_min_score,
                   max_cells=cfg.relocalise_global_max_cells)


def relocalise_global(scan_points: np.ndarray, map_points: np.ndarray,
                      poses_xy: np.ndarray, config: LoopConfig, search: GlobalSearch,
                      sensor_origin: np.ndarray | None = None,
                      max_range: float = 0.0,
                      context: np.ndarray | None = None) -> Relocalisation | Refusal:
    """Where the scan ``scan_points`` ``(N, 2)`` (robot frame, m) lies in the map
    ``map_points`` ``(M, 2)`` (map frame, m), with no prior: the place recognition of a
    kidnapped robot. A coarse correlative search (``search``'s cell and heading step, every
    heading) over the bounding box of the poses ``poses_xy`` ``(K, 2)`` that made the map
    (grown by ``search.margin``) gives the best ``search.candidates`` distinct peaks; each
    is refined by the loop closer's fine search in a small window around it (one coarse
    cell and heading step each side). The best refined peak must pass the loop closer's
    score test, be unambiguous against every other refined peak (a look-alike place, a
    corridor's arches one bay on, ranks within ``max_ambiguity`` of it: refused) and
    within its own window, then ICP's overlap and residual tests. Returns a
    :class:`Relocalisation` (``ambiguity``: the global one) or a :class:`Refusal` saying
    why not (as :func:`relocalise`, and ``no_candidate`` when no coarse peak reached
    ``search.min_score``). ``context`` ``(C, 2)`` (robot frame, m): more points of the
    same place, e.g. the new segment's own map around the robot, searched with the scan
    (a wider view is less often alike elsewhere) but not registered by ICP.
    Deterministic; the cost grows with the box's area × headings and is capped by
    ``search.max_cells``."""
    cfg = config
    scan_points = _within_range(scan_points, max_range)
    map_points = voxel_subsample(np.asarray(map_points, dtype=float).reshape(-1, 2),
                                 cfg.submap_voxel)
    poses_xy = np.asarray(poses_xy, dtype=float).reshape(-1, 2)
    if len(scan_points) < cfg.min_points or len(map_points) < cfg.min_points:
        return Refusal("too_few_points")
    if len(poses_xy) == 0:
        return Refusal("no_candidate")
    searched_points = scan_points
    if context is not None and len(context):
        searched_points = np.concatenate([scan_points,
                                          np.asarray(context, dtype=float).reshape(-1, 2)])
    low = poses_xy.min(axis=0) - search.margin
    high = poses_xy.max(axis=0) + search.margin
    center = 0.5 * (low + high)
    half_xy = 0.5 * (high - low)
    headings = 2.0 * math.pi / search.angle_step
    resolution = float(search.resolution)
    cells = float(np.prod(2.0 * half_xy / resolution + 1.0)) * headings
    if cells > search.max_cells:
        resolution *= math.sqrt(cells / search.max_cells)
    sigma = max(float(search.sigma), resolution)
    source = _subsample(searched_points, search.max_points)
    reach = float(np.max(np.hypot(source[:, 0], source[:, 1])))
    region = (low - reach, high + reach)
    span = 2.0 * float(np.max(half_xy)) / resolution + 1.0
    levels = max(1, math.ceil(math.log(max(span / 4.0, 1.0))
                              / math.log(cfg.search_coarse_factor)))
    try:
        field = LikelihoodField(map_points, resolution, sigma, cfg.search_coarse_factor,
                                levels, region=region)
    except ValueError:
        return Refusal("too_few_points")
    window = SearchWindow(center=np.array([center[0], center[1], 0.0]),
                          half_width=np.array([half_xy[0], half_xy[1], math.pi]))
    coarse = correlative_search(source, field, window, search.angle_step,
                                cfg.ambiguity_distance, cfg.ambiguity_angle,
                                ratio_of_interest=cfg.search_peak_ratio,
                                min_score=search.min_score,
                                max_peaks=max(int(search.candidates), 1))
    if len(coarse.scores) == 0:
        return Refusal("no_candidate")
    # Refine every coarse peak: a peak's coarse cell and heading step hold its fine pose.
    # A rival below max_ambiguity × min_score can make no best (>= min_score) ambiguous.
    half = np.array([resolution, resolution, search.angle_step])
    floor = cfg.max_ambiguity * cfg.min_score
    refined: list[tuple[float, int, SearchResult, np.ndarray]] = []
    for k, pose in enumerate(coarse.poses):
        searched = _window_search(searched_points, map_points, pose, half, cfg, floor,
                                  search.max_points)
        if isinstance(searched, str) or searched[0].pose is None:
            continue
        refined.append((searched[0].score, k, searched[0], searched[1]))
    if not refined:
        return Refusal("low_score")
    # Best first; ties by the coarse rank (deterministic).
    refined.sort(key=lambda r: (-r[0], r[1]))
    best_score, _, best, inside = refined[0]
    if best_score < cfg.min_score:
        return Refusal("low_score")
    rival = 0.0
    for score, _, other, _ in refined[1:]:
        # Two coarse peaks refined onto the same place are one candidate.
        delta = other.pose - best.pose
        if (math.hypot(delta[0], delta[1]) <= cfg.ambiguity_distance
                and abs(wrap_angle(delta[2])) <= cfg.ambiguity_angle):
            continue
        rival = max(rival, score / best_score)
    ambiguity = max(rival, best.ambiguity)
    if ambiguity >= cfg.max_ambiguity:
        return Refusal("ambiguous")
    found = _register(scan_points, map_points[inside], best.pose, best_score, ambiguity, cfg,
                      sensor_origin)
    return Refusal(found, best.pose.copy()) if isinstance(found, str) else found


def relative_covariance_in(frame_pose: np.ndarray, covariance_world: np.ndarray) -> np.ndarray:
    """A world-frame ``(x, y, theta)`` covariance ``(3, 3)`` seen in the frame of
    ``frame_pose`` ``(3,)`` (translation rotated by ``-theta``)."""
    rot = np.eye(3)
    rot[:2, :2] = rotation(-float(frame_pose[2]))
    out = rot @ np.asarray(covariance_world, dtype=float) @ rot.T
    return 0.5 * (out + out.T)
