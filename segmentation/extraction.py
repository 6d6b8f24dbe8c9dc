"""Scan → points → line segments → corner features with covariance (docs/method.md step 2).

:func:`extract` is the package's one entry point. In order:

1. the usable beams (valid, finite, inside the noise model's and the scan's range limits,
   and not so close to the longest range that noise decides whether they return) become
   points ``r (cos, sin)`` in the laser frame, each with its range std ``sigma(r)``;
2. clusters: split at missing beams and at range jumps (adaptive breakpoint detector);
3. segments: iterative end-point fit (split) and merge of neighbours that are one line,
   both with a distance test and a chi-square test in stds of the range noise; pieces of
   a few beams between two walls (the beams at a vertex) are dissolved;
4. each breakpoint between two walls is moved to the beam pointing at the vertex of their
   lines, and the beams near it that could belong to either wall (judged from the lines,
   never from the beams' own noisy ranges, which would bias the fits) are left out of
   both fits; then a bias-corrected total-least-squares line per segment with its ``2×2``
   covariance propagated from the ranges; segments with fewer than
   ``min_segment_points`` fitted beams or shorter than ``min_segment_length`` are dropped;
5. corners: intersections of consecutive segments of one cluster that meet (vertex within
   ``corner_max_gap`` of both facing ends) at an angle inside the band, with the ``3×3``
   covariance of ``(x, y, phi)``;
6. everything is moved from the laser frame into the robot frame by the laser pose.

Measured on simulated runs of the project's worlds (``tests/test_segmentation_sim.py``):
recall 97–100 % of the visible corners within 3 m, no false detections, mean NEES ≈ 3
within 3 m. Placing the breakpoints at the split point instead biased the vertex along
the bisector by 0.4–0.7 std (into free space for concave corners, into the wall for
convex ones). Beyond 3 m, where the URG-04LX noise reaches 3–4 cm, walls shorter than
about ten noise stds can blend into their neighbours and the NEES there rises to about 4.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtri

from segmentation._angles import wrap_angle
from segmentation.config import SegmentationConfig
from segmentation.corners import corners_from_lines
from segmentation.lines import (
    Beams,
    breakpoint_clusters,
    dissolve_short,
    fit_lines,
    merge,
    refine_breakpoints,
    split,
    xy,
)
from segmentation.noise import censoring_limit, range_limits, range_sigma, resolve_model

CONCAVE = "concave"
CONVEX = "convex"


@dataclass(frozen=True, eq=False)
class Segments:
    """Line segments of one scan, robot frame.

    Attributes:
        start, end: ``(K, 2)`` end points, m: the first and last point of the segment
            (in beam order) projected onto its line.
        rho, alpha: ``(K,)`` the line ``p · (cos alpha, sin alpha) = rho``, m and rad
            (``alpha`` wrapped to (-pi, pi]; ``rho >= 0`` unless the robot origin and the
            laser lie on different sides of the line).
        cov: ``(K, 2, 2)`` covariance of ``(rho, alpha)``.
        fit_range: ``(K, 2)`` half-open ``[first, stop)`` indices into the points of the
            points the line was fitted to.
        extent_range: ``(K, 2)`` half-open indices of the points the segment covers: the
            fitted ones, those left out near its breakpoints, and the breakpoint point it
            shares with a neighbour (so neighbouring extents overlap by one point).
        cluster: ``(K,)`` the cluster (run of beams without a range jump) of each segment.
    """

    start: np.ndarray
    end: np.ndarray
    rho: np.ndarray
    alpha: np.ndarray
    cov: np.ndarray
    fit_range: np.ndarray
    extent_range: np.ndarray
    cluster: np.ndarray

    def __len__(self) -> int:
        return len(self.rho)

    @property
    def length(self) -> np.ndarray:
        """``(K,)`` distance between the end points, m."""
        return np.hypot(*(self.end - self.start).T)


@dataclass(frozen=True, eq=False)
class Corners:
    """Corner features of one scan, robot frame (docs/method.md section 2).

    Attributes:
        xy: ``(M, 2)`` vertex, m.
        phi: ``(M,)`` bisector of the two walls pointing into free space, rad, (-pi, pi].
        cov: ``(M, 3, 3)`` covariance of ``(x, y, phi)``.
        kind: ``(M,)`` ``'concave'`` (angle < pi) or ``'convex'`` (angle > pi).
        angle: ``(M,)`` opening of the free space at the vertex, rad, in (0, 2 pi).
        segments: ``(M, 2)`` indices of the two walls into :class:`Segments`, in beam order.
    """

    xy: np.ndarray
    phi: np.ndarray
    cov: np.ndarray
    kind: np.ndarray
    angle: np.ndarray
    segments: np.ndarray

    def __len__(self) -> int:
        return len(self.phi)

    @property
    def features(self) -> np.ndarray:
        """``(M, 3)`` the corners as ``(x, y, phi)`` (m, m, rad)."""
        return np.column_stack((self.xy, self.phi))


@dataclass(frozen=True, eq=False)
class Extraction:
    """What :func:`extract` found in one scan.

    Attributes:
        points: ``(N, 2)`` the usable returns in the robot frame, m, in beam order.
        beams: ``(N,)`` index of each point's beam in the scan.
        ranges: ``(N,)`` their ranges, m; ``sigma`` ``(N,)`` their range std, m.
        cluster: ``(N,)`` cluster of each point.
        segments: the line segments; ``corners``: the corner features.
        noise_model: the noise model used (``'urg04lx'`` or ``'sick'``).
        skipped: number of beams that were not usable points.
    """

    points: np.ndarray
    beams: np.ndarray
    ranges: np.ndarray
    sigma: np.ndarray
    cluster: np.ndarray
    segments: Segments
    corners: Corners
    noise_model: str
    skipped: int


def _as_polar(source: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """``angles, ranges, valid`` and the optional scan attributes of any accepted input."""
    extras: dict[str, Any] = {}
    if hasattr(source, "ranges") and hasattr(source, "angles"):
        angles = np.asarray(source.angles, dtype=float)
        ranges = np.asarray(source.ranges, dtype=float)
        valid = getattr(source, "valid", None)
        valid = np.ones(len(ranges), dtype=bool) if valid is None else np.asarray(valid,
                                                                                  dtype=bool)
        for name in ("laser_pose", "sensor", "min_range", "max_range"):
            value = getattr(source, name, None)
            if value is not None:
                extras[name] = value
    elif isinstance(source, tuple | list) and len(source) in (2, 3):
        angles = np.asarray(source[0], dtype=float)
        ranges = np.asarray(source[1], dtype=float)
        valid = (np.ones(len(ranges), dtype=bool) if len(source) == 2
                 else np.asarray(source[2], dtype=bool))
    else:
        points = np.asarray(source, dtype=float)
        if points.ndim != 2 or points.shape[1] != 2:
            raise ValueError("extract() takes a scan (angles, ranges, valid), a tuple "
                             f"(angles, ranges[, valid]) or (N, 2) points; got shape "
                             f"{points.shape}")
        ranges = np.hypot(points[:, 0], points[:, 1])
        angles = np.unwrap(np.arctan2(points[:, 1], points[:, 0])) if len(points) else \
            np.zeros(0)
        valid = np.ones(len(ranges), dtype=bool)
    if not (angles.ndim == ranges.ndim == valid.ndim == 1) or not (
            len(angles) == len(ranges) == len(valid)):
        raise ValueError(f"angles ({angles.shape}), ranges ({ranges.shape}) and valid "
                         f"({valid.shape}) must be 1-D of the same length")
    return angles, ranges, valid, extras


def _empty_segments() -> Segments:
    z2 = np.zeros((0, 2))
    zi = np.zeros((0, 2), dtype=np.intp)
    return Segments(start=z2, end=z2, rho=np.zeros(0), alpha=np.zeros(0),
                    cov=np.zeros((0, 2, 2)), fit_range=zi, extent_range=zi,
                    cluster=np.zeros(0, dtype=np.intp))


def _empty_corners() -> Corners:
    return Corners(xy=np.zeros((0, 2)), phi=np.zeros(0), cov=np.zeros((0, 3, 3)),
                   kind=np.zeros(0, dtype="<U7"), angle=np.zeros(0),
                   segments=np.zeros((0, 2), dtype=np.intp))


@functools.cache
def _default_config() -> SegmentationConfig:
    return SegmentationConfig()


def extract(
    scan: Any,
    config: SegmentationConfig | None = None,
    *,
    laser_pose: np.ndarray | None = None,
    sensor: str | None = None,
) -> Extraction:
    """Extract line segments and corner features, with covariance, from one laser scan.

    Args:
        scan: any object with ``angles (N,)`` rad and ``ranges (N,)`` m, optionally
            ``valid (N,)`` bool, ``laser_pose (3,)``, ``sensor``, ``min_range``,
            ``max_range`` (e.g. a ``vorslam.scan.Scan``); or a tuple
            ``(angles, ranges[, valid])``; or ``(N, 2)`` points in the laser frame, m,
            in beam order.
        config: the parameters (default: :class:`SegmentationConfig()`).
        laser_pose: ``(x, y, theta)`` of the laser in the robot frame (m, rad),
            overriding the scan's (default: the scan's, else identity).
        sensor: ``'urg04lx'`` or ``'sick'``, overriding the scan's (used by the noise
            model ``'auto'``).

    Returns:
        The :class:`Extraction`: points, segments and corners, all in the robot frame.
        Non-finite, zero, too short and max-range beams are not points (counted in
        ``skipped``); a scan without structure gives no segments and no corners.
    """
    config = _default_config() if config is None else config
    angles, ranges, valid, extras = _as_polar(scan)
    pose = np.asarray(laser_pose if laser_pose is not None
                      else extras.get("laser_pose", np.zeros(3)), dtype=float).reshape(3)
    model = resolve_model(config, sensor if sensor is not None else extras.get("sensor"))
    low, high = range_limits(config, model)
    low = max(low, float(extras.get("min_range", 0.0) or 0.0))
    scan_high = extras.get("max_range")
    scan_high = float(scan_high) if scan_high is not None and np.isfinite(scan_high) else None
    usable = valid & (ranges >= low) & (ranges <= high)
    if scan_high is not None:
        usable &= ranges < scan_high  # at or beyond the scan's maximum: no return
    if config.max_range_margin > 0:
        longest = high if scan_high is None else min(high, scan_high)
        usable &= ranges < censoring_limit(config, model, longest, config.max_range_margin)
    if not np.all(np.isfinite(angles)):
        usable &= np.isfinite(angles)
    index = np.flatnonzero(usable)
    if index.size > 1 and np.any(np.diff(angles[index]) <= 0):
        index = index[np.argsort(angles[index], kind="stable")]
        # Equal angles cannot be ordered along a wall; the later beam is dropped.
        index = index[np.diff(angles[index], prepend=-np.inf) > 0]
    skipped = len(ranges) - index.size
    r = ranges[index]
    beams = Beams.from_polar(angles[index], r, range_sigma(r, config, model))
    first, stop = breakpoint_clusters(beams, _gap_positions(ranges, usable, low, config)[index],
                                      config.breakpoint_lambda, config.breakpoint_sigmas)
    cluster = np.repeat(np.arange(len(first)), stop - first)
    # Sizes in beams of the scan, so a bridged beam without a reading does not make a wall
    # too short to keep (a cluster never spans a gap that was not bridged).
    big = (_span(index, first, stop) >= config.min_segment_points) & ((stop - first) >= 2)
    segments, corners = _empty_segments(), _empty_corners()
    if np.any(big):
        segments, corners = _segments_and_corners(beams, index, first[big], stop[big], cluster,
                                                  config)
    segments, corners = _to_robot(segments, corners, pose)
    points_robot = _transform(pose, beams.points)
    return Extraction(points=points_robot, beams=index, ranges=r, sigma=beams.sigma,
                      cluster=cluster, segments=segments, corners=corners,
                      noise_model=model, skipped=int(skipped))


def _gap_positions(ranges: np.ndarray, usable: np.ndarray, low: float,
                   config: SegmentationConfig) -> np.ndarray:
    """Each beam's position ``(N,)`` for the breakpoint detector's missing-beam test: runs
    of at most ``bridge_missing_beams`` beams without a reading share a position with their
    neighbour, so the distance test alone decides whether the wall goes on across them.

    A beam without a reading (an error code: zero, negative, non-finite, below the minimum
    range) says nothing about the scene, and a single one used to split a wall in two and
    lose the corners at its ends. A beam with no return (at or beyond the longest range)
    says the wall has a gap there: it still splits.
    """
    positions = np.arange(len(ranges))
    cap = config.bridge_missing_beams
    with np.errstate(invalid="ignore"):
        silent = ~usable & ~(ranges >= low)  # NaN, negative, zero, below the minimum
    if cap <= 0 or not silent.any():
        return positions
    edges = np.diff(np.concatenate(([0], silent.view(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    bridged = np.zeros(len(ranges), dtype=bool)
    for start, stop in zip(starts, stops, strict=True):
        if stop - start <= cap and start > 0 and stop < len(ranges):
            bridged[start:stop] = True
    return np.cumsum(~bridged) - 1


def _span(index: np.ndarray, first: np.ndarray, stop: np.ndarray,
          cluster: np.ndarray | None = None) -> np.ndarray:
    """Beams of the scan that ``[first, stop)`` ``(K,)`` of the usable beams stand for:
    its usable beams, the bridged ones between them and, given the ``cluster`` of every
    usable beam, the bridged ones between its ends and its neighbours in the cluster (a
    beam without a reading next to a wall's end is as much the wall's as its neighbour)."""
    if len(first) == 0:
        return np.zeros(0, dtype=np.intp)
    low, high = index[first], index[stop - 1]
    if cluster is not None:
        n = len(index)
        before = np.maximum(first - 1, 0)
        after = np.minimum(stop, n - 1)
        inner = (first > 0) & (cluster[before] == cluster[first])
        low = np.where(inner, index[before] + 1, low)
        inner = (stop < n) & (cluster[after] == cluster[stop - 1])
        high = np.where(inner, index[after] - 1, high)
    return np.abs(high - low) + 1


def _segments_and_corners(beams: Beams, index: np.ndarray, first: np.ndarray,
                          stop: np.ndarray, cluster: np.ndarray,
                          config: SegmentationConfig) -> tuple[Segments, Corners]:
    """Steps 3–5 of the module docstring, laser frame (``index`` ``(N,)``: each usable
    beam's index in the scan)."""
    z = float(ndtri(config.line_probability))
    a, b = split(beams, first, stop, config.split_sigmas, z)
    a, b = merge(beams, a, b, config.split_sigmas, z)
    a, b = dissolve_short(a, b, config.min_segment_points)
    a, b, drop_first, drop_last = refine_breakpoints(
        beams, a, b, 1 + config.breakpoint_trim, config.ambiguity_sigmas)
    fit_first = a + drop_first
    fit_stop = b + 1 - drop_last
    enough = ((_span(index, fit_first, fit_stop, cluster) >= config.min_segment_points)
              & ((fit_stop - fit_first) >= 2))
    if not np.any(enough):
        return _empty_segments(), _empty_corners()
    # Consecutive in the unfiltered list means no segment was dropped in between.
    position = np.flatnonzero(enough)
    # A segment covers its beams up to and including the one it shares with its
    # neighbour (the one nearest to their vertex), though its line is not fitted to it.
    ext_first, ext_stop = a[enough], b[enough] + 1
    fit_first, fit_stop = fit_first[enough], fit_stop[enough]
    seg_cluster = cluster[ext_first]
    rho, alpha, cov = fit_lines(beams, fit_first, fit_stop)
    start = _project(beams.x[ext_first], beams.y[ext_first], rho, alpha)
    end = _project(beams.x[ext_stop - 1], beams.y[ext_stop - 1], rho, alpha)
    keep = np.flatnonzero(np.hypot(*(end - start).T) >= config.min_segment_length)
    rho, alpha, cov, start, end = rho[keep], alpha[keep], cov[keep], start[keep], end[keep]
    fit_first, fit_stop = fit_first[keep], fit_stop[keep]
    ext_first, ext_stop = ext_first[keep], ext_stop[keep]
    seg_cluster, position = seg_cluster[keep], position[keep]

    neighbours = np.flatnonzero((np.diff(position) == 1)
                                & (seg_cluster[1:] == seg_cluster[:-1]))
    pairs = np.stack((neighbours, neighbours + 1), axis=1)
    found = corners_from_lines(rho, alpha, cov, start, end, pairs, config.corner_min_angle,
                               config.corner_max_angle, config.corner_max_gap)
    segments = Segments(start=start, end=end, rho=rho, alpha=alpha, cov=cov,
                        fit_range=np.stack((fit_first, fit_stop), axis=1),
                        extent_range=np.stack((ext_first, ext_stop), axis=1),
                        cluster=seg_cluster)
    corners = Corners(xy=found["xy"], phi=found["phi"], cov=found["cov"],
                      kind=np.where(found["convex"], CONVEX, CONCAVE).astype("<U7"),
                      angle=found["angle"], segments=found["pairs"])
    return segments, corners


def _project(x: np.ndarray, y: np.ndarray, rho: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``(K, 2)`` foot points of the points ``(x, y)`` ``(K,)`` on the lines ``(rho, alpha)``."""
    c, s = np.cos(alpha), np.sin(alpha)
    off = x * c + y * s - rho
    return xy(x - off * c, y - off * s)


def _transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``pose ⊕ points``: ``(N, 2)`` points given in the frame ``pose`` ``(3,)``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return xy(pose[0] + c * points[:, 0] - s * points[:, 1],
              pose[1] + s * points[:, 0] + c * points[:, 1])


def _to_robot(segments: Segments, corners: Corners, pose: np.ndarray) -> tuple[Segments,
                                                                               Corners]:
    """Move lines and corners from the laser frame into the robot frame."""
    if not np.any(pose):
        alpha = np.asarray(wrap_angle(segments.alpha), dtype=float).reshape(-1)
        return dataclasses.replace(segments, alpha=alpha), corners
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rotation = np.array([[c, -s], [s, c]])
    alpha = segments.alpha + pose[2]
    rho = segments.rho + pose[0] * np.cos(alpha) + pose[1] * np.sin(alpha)
    jac = np.zeros((len(rho), 2, 2))
    jac[:, 0, 0] = 1.0
    jac[:, 0, 1] = -pose[0] * np.sin(alpha) + pose[1] * np.cos(alpha)
    jac[:, 1, 1] = 1.0
    line_cov = jac @ segments.cov @ jac.transpose(0, 2, 1)
    moved_segments = Segments(
        start=_transform(pose, segments.start), end=_transform(pose, segments.end), rho=rho,
        alpha=np.asarray(wrap_angle(alpha), dtype=float).reshape(-1), cov=line_cov,
        fit_range=segments.fit_range, extent_range=segments.extent_range,
        cluster=segments.cluster)
    block = np.eye(3)
    block[:2, :2] = rotation
    moved_corners = Corners(
        xy=_transform(pose, corners.xy),
        phi=np.asarray(wrap_angle(corners.phi + pose[2]), dtype=float).reshape(-1),
        cov=block @ corners.cov @ block.T, kind=corners.kind, angle=corners.angle,
        segments=corners.segments)
    return moved_segments, moved_corners
