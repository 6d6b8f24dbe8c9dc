"""Synthetic laser scans of small cells, for tests, Monte Carlo studies and benchmarks.

A cell is a set of wall segments ``(S, 2, 2)`` (m). :func:`scan` ray-casts a laser from a
sensor pose and adds range noise along each beam, as a real laser errs. Nothing here is
used by the registration itself.
"""

from __future__ import annotations

import numpy as np

from scanmatch._se2 import transform_points


def _polyline(*vertices: tuple[float, float]) -> np.ndarray:
    v = np.asarray(vertices, dtype=float)
    return np.stack((v[:-1], v[1:]), axis=1)


def _box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return _polyline((x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0))


# Named cells and a sensor pose inside each that sees the structure.
CELLS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    # A room corner: two walls meeting at the origin, a short return at each end.
    "corner": (_polyline((3.5, -0.6), (3.5, 0.0), (0.0, 0.0), (0.0, 3.5), (-0.6, 3.5)),
               np.array([1.6, 1.4, -2.3])),
    # A corridor piece 2 m wide with a door: a recess (1 m wide, 0.3 m deep) in one wall
    # and the door leaf opened into the corridor.
    "corridor": (np.concatenate((
        _polyline((-5.0, 0.0), (5.0, 0.0)),
        _polyline((-5.0, 2.0), (0.4, 2.0), (0.4, 2.3), (1.4, 2.3), (1.4, 2.0), (5.0, 2.0)),
        _polyline((1.4, 2.0), (1.6, 1.25)),
    )), np.array([0.4, 0.9, 0.1])),
    # A cluttered room: walls, a pillar and two boxes.
    "cluttered": (np.concatenate((
        _polyline((-3.0, -2.0), (3.0, -2.0), (3.0, 2.5), (-3.0, 2.5), (-3.0, -2.0)),
        _box(1.0, 0.8, 1.4, 1.2),
        _box(-2.2, -1.4, -1.6, -0.9),
        _polyline((0.5, -2.0), (0.5, -1.2), (1.5, -1.2)),
    )), np.array([-0.3, 0.2, -0.4])),
    # One straight wall: slides along itself, so registration is degenerate.
    "wall": (_polyline((-6.0, 2.0), (6.0, 2.0)), np.array([0.0, 0.0, 0.2])),
}


def ray_cast(segments: np.ndarray, pose: np.ndarray, angles: np.ndarray,
             max_range: float) -> np.ndarray:
    """Ranges ``(B,)`` of beams at ``angles`` (sensor frame, rad) from sensor ``pose``.

    Args:
        segments: ``(S, 2, 2)`` wall segments in the world frame, m.
        pose: ``(3,)`` sensor pose in the world frame.
        angles: ``(B,)`` beam angles in the sensor frame, rad.
        max_range: beams hitting nothing closer get ``inf``, m.
    """
    origin = np.asarray(pose[:2], dtype=float)
    direction = np.column_stack((np.cos(angles + pose[2]), np.sin(angles + pose[2])))
    a = segments[:, 0, :] - origin                    # (S, 2)
    edge = segments[:, 1, :] - segments[:, 0, :]      # (S, 2)
    # Solve origin + r d = start + s edge for (r, s), every beam against every segment.
    cross_de = direction[:, None, 0] * edge[None, :, 1] - direction[:, None, 1] * edge[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (a[None, :, 0] * edge[None, :, 1] - a[None, :, 1] * edge[None, :, 0]) / cross_de
        s = (a[None, :, 0] * direction[:, None, 1] - a[None, :, 1] * direction[:, None, 0]) \
            / cross_de
    hit = np.isfinite(r) & (r > 1e-9) & (s >= 0.0) & (s <= 1.0)
    r = np.where(hit, r, np.inf)
    ranges = r.min(axis=1)
    ranges[ranges > max_range] = np.inf
    return ranges


def scan(segments: np.ndarray, pose: np.ndarray, rng: np.random.Generator | None = None,
         sigma: float = 0.01, fov: float = np.deg2rad(240.0),
         resolution: float = np.pi / 512.0, max_range: float = 4.0,
         min_range: float = 0.02) -> np.ndarray:
    """Points ``(N, 2)`` in the sensor frame of a simulated laser scan (m).

    Args:
        segments: ``(S, 2, 2)`` wall segments, world frame, m.
        pose: ``(3,)`` sensor pose, world frame.
        rng: seeded generator for the range noise (no noise if None).
        sigma: range noise std along the beam, m.
        fov: field of view centred on the sensor's x axis, rad (default: URG-04LX 240°).
        resolution: beam spacing, rad (default π/512, the URG-04LX).
        max_range, min_range: returns outside are dropped, m.
    """
    count = int(round(fov / resolution)) + 1
    angles = -0.5 * fov + resolution * np.arange(count)
    ranges = ray_cast(segments, pose, angles, max_range)
    valid = np.isfinite(ranges) & (ranges >= min_range)
    ranges, angles = ranges[valid], angles[valid]
    if rng is not None and sigma > 0.0:
        ranges = ranges + rng.normal(0.0, sigma, size=ranges.shape)
    return np.column_stack((ranges * np.cos(angles), ranges * np.sin(angles)))


def scan_world(segments: np.ndarray, pose: np.ndarray, rng: np.random.Generator | None = None,
               **kwargs: float) -> np.ndarray:
    """Like :func:`scan` but the points are returned in the world frame ``(N, 2)``, m."""
    return transform_points(pose, scan(segments, pose, rng, **kwargs))
