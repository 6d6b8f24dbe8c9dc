"""True corners of a world: the ground truth the corner extractor and the SLAM map are
scored against (``corners.csv``: ``id,x,y,phi,kind,angle``, docs/method.md sections 2 and 5).

A true corner is a vertex of the boundary of the free-space region that contains the path
(all walls merged), where the boundary turns by at least :data:`MIN_TURN` (10°). Vertices of
the artificial frame around an open world are not corners; a pillar touching a wall makes
concave corners where it meets the wall, not at its own buried vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vorslam.geometry import wrap_angle
from vorslam.sim.world import World, free_region, polygon_rings

MIN_TURN = np.deg2rad(10.0)
"""Smallest turn of the free-space boundary that makes a corner, rad."""

# Vertices closer than this are merged before turns are measured (m): set operations leave
# slivers of 1e-12 m whose arbitrary direction would read as a sharp turn.
_MERGE_DISTANCE = 1e-4
# Turns below this are collinear vertices (rad): a long wall split into segments.
_COLLINEAR_TURN = 1e-6
# A vertex this close to the artificial frame belongs to it (m).
_ON_FRAME = 1e-6

CONCAVE = "concave"
CONVEX = "convex"


@dataclass(frozen=True, eq=False)
class TrueCorners:
    """The true corners of a world, sorted by ``x`` then ``y``; ``id`` is the row index.

    Attributes:
        xy: ``(K, 2)`` corner vertices, world frame, m.
        phi: ``(K,)`` bisector of the two walls, pointing from the vertex into free space,
            world frame, rad in ``(-pi, pi]``.
        angle: ``(K,)`` opening of the free space at the vertex, rad in ``(0, 2 pi)``.
        kind: ``(K,)`` ``"concave"`` (``angle < pi``, a room corner) or ``"convex"``
            (``angle > pi``, a pillar or door edge).
    """

    xy: np.ndarray
    phi: np.ndarray
    angle: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.phi)

    @property
    def ids(self) -> np.ndarray:
        """``(K,)`` corner ids ``0 .. K-1``."""
        return np.arange(len(self), dtype=int)

    @property
    def features(self) -> np.ndarray:
        """``(K, 3)`` corners as features ``(x, y, phi)``, world frame (m, rad)."""
        return np.column_stack((self.xy, self.phi))


def true_corners(world: World, min_turn: float = MIN_TURN) -> TrueCorners:
    """The true corners of ``world`` (see the module docstring); ``min_turn`` in rad."""
    region, frame = free_region(world)
    frame_boundary = frame.exterior
    xy, phi, angle = [], [], []
    for ring in polygon_rings(region):
        ring = simplify_ring(ring)
        if len(ring) < 3:
            continue
        ring_xy, ring_phi, ring_angle = ring_corners(ring, min_turn)
        if len(ring_xy):
            distance = np.array([frame_boundary.distance(_point(p)) for p in ring_xy])
            keep = distance > _ON_FRAME
            xy.append(ring_xy[keep])
            phi.append(ring_phi[keep])
            angle.append(ring_angle[keep])
    if not xy:
        return TrueCorners(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, dtype="<U7"))
    xy_all = np.concatenate(xy)
    phi_all = np.concatenate(phi)
    angle_all = np.concatenate(angle)
    # Sort on rounded coordinates, so float noise in the set operations cannot reorder ids.
    order = np.lexsort((np.round(xy_all[:, 1], 6), np.round(xy_all[:, 0], 6)))
    angle_all = angle_all[order]
    kind = np.where(angle_all < np.pi, CONCAVE, CONVEX)
    return TrueCorners(xy=xy_all[order], phi=phi_all[order], angle=angle_all, kind=kind)


def simplify_ring(ring: np.ndarray) -> np.ndarray:
    """A closed ring ``(M, 2)`` (no closing repeat) without near-duplicate or collinear vertices.

    Near-duplicates (closer than 0.1 mm to the previous kept vertex) and collinear vertices
    (turn below 1e-6 rad) are removed until none is left; the orientation is kept.
    """
    points = [np.asarray(p, dtype=float) for p in ring]
    changed = True
    while changed and len(points) >= 3:
        changed = False
        kept = [points[0]]
        for p in points[1:]:
            if np.hypot(*(p - kept[-1])) > _MERGE_DISTANCE:
                kept.append(p)
        if len(kept) > 1 and np.hypot(*(kept[0] - kept[-1])) <= _MERGE_DISTANCE:
            kept.pop()
        if len(kept) != len(points):
            changed = True
        points = kept
        if len(points) < 3:
            break
        turns = _turns(np.asarray(points))
        collinear = np.abs(turns) < _COLLINEAR_TURN
        if np.any(collinear):
            points = [p for p, c in zip(points, collinear, strict=True) if not c]
            changed = True
    return np.asarray(points, dtype=float).reshape(-1, 2)


def ring_corners(ring: np.ndarray, min_turn: float = MIN_TURN) -> tuple[np.ndarray, ...]:
    """Corners of one ring ``(M, 2)`` with the free space on its left.

    Returns ``xy (K, 2)``, ``phi (K,)`` and ``angle (K,)`` of the vertices turning by at least
    ``min_turn`` rad. The opening is ``pi - turn`` (a left turn closes the free space), and
    ``phi`` is the direction of the outgoing edge rotated by half the opening.
    """
    turns = _turns(ring)
    outgoing = np.roll(ring, -1, axis=0) - ring
    corner = np.abs(turns) >= min_turn
    opening = np.pi - turns[corner]
    out_direction = np.arctan2(outgoing[corner, 1], outgoing[corner, 0])
    phi = wrap_angle(out_direction + 0.5 * opening)
    return ring[corner], np.asarray(phi, dtype=float).reshape(-1), opening


def _turns(ring: np.ndarray) -> np.ndarray:
    """``(M,)`` signed turn at every vertex of a closed ring (rad, left positive, in (-pi, pi))."""
    incoming = ring - np.roll(ring, 1, axis=0)
    outgoing = np.roll(ring, -1, axis=0) - ring
    cross = incoming[:, 0] * outgoing[:, 1] - incoming[:, 1] * outgoing[:, 0]
    dot = np.sum(incoming * outgoing, axis=1)
    return np.arctan2(cross, dot)


def _point(xy: np.ndarray):
    from shapely.geometry import Point

    return Point(float(xy[0]), float(xy[1]))
