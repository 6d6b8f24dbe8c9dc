"""Relocalisation after a tracking loss: one scan registered against an older segment's map.

A new map segment (:mod:`vorslam.recovery`) starts where dead reckoning put it; when the
robot still sees the place the older segment mapped, its scan can say where it is in that
map. The search is the loop closer's (:mod:`vorslam.loops.search`: a multi-resolution
correlative search over a window of poses, then ICP), over a window set by
``backend.relocalise_xy`` / ``relocalise_theta`` around the dead-reckoned pose rather than
by the filter's covariance (which knows nothing of a kidnap), and with the loop closer's
acceptance tests (score, ambiguity between the two best peaks, overlap, residual). A
repetitive place (a corridor's arches) gives two peaks of similar score: refused as
ambiguous. Not a global search: a robot carried farther than the window is not found.
Pure: numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scanmatch import Target, match_target
from vorslam.geometry import rotation, transform_points
from vorslam.loops.closer import voxel_subsample
from vorslam.loops.config import LoopConfig
from vorslam.loops.search import LikelihoodField, SearchWindow, correlative_search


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
    scan_points = np.asarray(scan_points, dtype=float).reshape(-1, 2)
    if max_range > 0.0:
        scan_points = scan_points[np.hypot(scan_points[:, 0], scan_points[:, 1]) <= max_range]
    map_points = np.asarray(map_points, dtype=float).reshape(-1, 2)
    predicted = np.asarray(predicted, dtype=float).reshape(3)
    half = np.maximum(np.asarray(half_width, dtype=float).reshape(3),
                      [cfg.search_resolution, cfg.search_resolution, 0.0])
    # One point per voxel, as the loop closer's submaps (ICP's target pairs badly with
    # many overlapping scans' raw points: 11 % of a scan paired on the column hall).
    map_points = voxel_subsample(map_points, cfg.submap_voxel)
    if len(scan_points) < cfg.min_points or len(map_points) < cfg.min_points:
        return "too_few_points"
    source = _subsample(scan_points, cfg.search_max_points)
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
                               min_score=cfg.min_score, max_peaks=cfg.search_peaks)
    if found.score < cfg.min_score:
        return "low_score"
    if found.ambiguity >= cfg.max_ambiguity:
        return "ambiguous"
    result = match_target(_subsample(scan_points, cfg.icp_max_points),
                          Target(map_points[inside], cfg.icp_config()), found.pose,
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
                          score=found.score, ambiguity=found.ambiguity,
                          inlier_ratio=float(result.inlier_ratio))


def relative_covariance_in(frame_pose: np.ndarray, covariance_world: np.ndarray) -> np.ndarray:
    """A world-frame ``(x, y, theta)`` covariance ``(3, 3)`` seen in the frame of
    ``frame_pose`` ``(3,)`` (translation rotated by ``-theta``)."""
    rot = np.eye(3)
    rot[:2, :2] = rotation(-float(frame_pose[2]))
    out = rot @ np.asarray(covariance_world, dtype=float) @ rot.T
    return 0.5 * (out + out.T)
