"""Maps built from a run's estimates, in memory: the extent of a map and the occupancy grid
of ``map.pgm`` (ray casting with a log-odds inverse sensor model).

Pure: no file I/O (``vorslam.io.maps`` writes the grid in the ROS ``map_server`` format).
Positions are world-frame metres; the grid's image follows ``map_server``: row 0 is the
top (largest y), 0 occupied, 254 free, 205 unknown.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from vorslam.geometry import transform_points

# The map_server conventions the image follows (and map.yaml states).
PGM_OCCUPIED = 0
PGM_FREE = 254
PGM_UNKNOWN = 205
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196


def map_bounds(*point_sets: np.ndarray, margin: float = 1.0) -> tuple[float, float, float, float]:
    """``(xmin, ymin, xmax, ymax)`` of all given ``(N, >=2)`` point sets plus ``margin`` (m);
    a 1 m box around the origin if they are all empty."""
    chunks = [np.asarray(p, dtype=float).reshape(-1, np.shape(p)[-1] if np.ndim(p) > 1 else 2)
              [:, :2] for p in point_sets if np.size(p)]
    if not chunks:
        return (-margin - 0.5, -margin - 0.5, margin + 0.5, margin + 0.5)
    points = np.concatenate(chunks)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        return (-margin - 0.5, -margin - 0.5, margin + 0.5, margin + 0.5)
    low, high = points.min(axis=0) - margin, points.max(axis=0) + margin
    # a degenerate extent (one point, a straight line) still gives a box with area
    high = np.maximum(high, low + 1e-6)
    return (float(low[0]), float(low[1]), float(high[0]), float(high[1]))


@dataclass(frozen=True)
class OccupancyGrid:
    """An occupancy grid ready for ``map_server``.

    Attributes:
        image: ``(H, W)`` uint8, row 0 = top = largest y; 0 occupied, 254 free, 205 unknown.
        resolution: cell edge, m.
        origin: ``(3,)`` world pose ``(x, y, 0.0)`` of the lower-left corner of the
            bottom-left cell (the ``origin`` of ``map.yaml``).
        log_odds: ``(H, W)`` float32 log-odds of occupancy, same orientation as ``image``.
    """

    image: np.ndarray
    resolution: float
    origin: np.ndarray
    log_odds: np.ndarray

    def cell_of(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row, col)`` index arrays of the image cells holding ``(N, 2)`` world points
        (``origin`` is a multiple of ``resolution``, as :class:`OccupancyGridBuilder` makes
        it; indices may fall outside the image)."""
        points = np.asarray(points_world, dtype=float).reshape(-1, 2)
        # the same floor(x / resolution) the builder uses, so boundary points agree with it
        cells = np.floor(points / self.resolution).astype(np.int64)
        corner = np.round(self.origin[:2] / self.resolution).astype(np.int64)
        col = cells[:, 0] - corner[0]
        from_bottom = cells[:, 1] - corner[1]
        return self.image.shape[0] - 1 - from_bottom, col


def _probability_to_log_odds(p: float) -> float:
    return math.log(p / (1.0 - p))


class OccupancyGridBuilder:
    """Accumulates scans into a log-odds grid that grows as the robot explores.

    Memory is bounded by the grid (the area covered), not by the number of scans. Per
    scan, each cell crossed by a ray counts once as a miss and each cell holding an end
    point once as a hit (a cell both missed and hit in one scan counts as hit): rays are
    sampled every ``resolution / 2``, which visits every cell a ray crosses except where it
    only clips a corner. Defaults are OctoMap's inverse sensor model (hit 0.7, miss 0.4,
    clamped to [0.12, 0.97]): a cell needs a hit to be occupied and four misses to be
    free under the ``map_server`` thresholds 0.65 / 0.196.
    """

    def __init__(self, resolution: float = 0.05, *, hit_probability: float = 0.7,
                 miss_probability: float = 0.4, clamp: tuple[float, float] = (0.12, 0.97),
                 max_range: float | None = None) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0 m, got {resolution}")
        if not (0.5 < hit_probability < 1.0 and 0.0 < miss_probability < 0.5):
            raise ValueError("need 0.5 < hit_probability < 1 and 0 < miss_probability < 0.5")
        self.resolution = float(resolution)
        self.max_range = max_range
        self._hit = _probability_to_log_odds(hit_probability)
        self._miss = _probability_to_log_odds(miss_probability)
        self._clamp = (_probability_to_log_odds(clamp[0]), _probability_to_log_odds(clamp[1]))
        self._log_odds = np.zeros((0, 0), dtype=np.float32)   # row = iy - iy0 (bottom up)
        self._seen = np.zeros((0, 0), dtype=bool)
        self._ix0 = 0
        self._iy0 = 0
        self.scans = 0

    def _cells(self, points: np.ndarray) -> np.ndarray:
        return np.floor(points / self.resolution).astype(np.int64)

    def _ensure(self, low: np.ndarray, high: np.ndarray) -> None:
        """Grow the grid to cover cell indices ``low..high`` (inclusive), with spare room so
        that growing is rare."""
        height, width = self._log_odds.shape
        if width and (low[0] >= self._ix0 and low[1] >= self._iy0
                      and high[0] < self._ix0 + width and high[1] < self._iy0 + height):
            return
        if width == 0:
            ix0, iy0, ix1, iy1 = int(low[0]), int(low[1]), int(high[0]) + 1, int(high[1]) + 1
        else:
            ix0, iy0 = min(self._ix0, int(low[0])), min(self._iy0, int(low[1]))
            ix1 = max(self._ix0 + width, int(high[0]) + 1)
            iy1 = max(self._iy0 + height, int(high[1]) + 1)
        pad_x = max(64, (ix1 - ix0) // 2)
        pad_y = max(64, (iy1 - iy0) // 2)
        ix0 -= pad_x if low[0] < self._ix0 or width == 0 else 0
        iy0 -= pad_y if low[1] < self._iy0 or width == 0 else 0
        ix1 += pad_x if width == 0 or high[0] >= self._ix0 + width else 0
        iy1 += pad_y if width == 0 or high[1] >= self._iy0 + height else 0
        grown = np.zeros((iy1 - iy0, ix1 - ix0), dtype=np.float32)
        seen = np.zeros(grown.shape, dtype=bool)
        if width:
            rows = slice(self._iy0 - iy0, self._iy0 - iy0 + height)
            cols = slice(self._ix0 - ix0, self._ix0 - ix0 + width)
            grown[rows, cols] = self._log_odds
            seen[rows, cols] = self._seen
        self._log_odds, self._seen, self._ix0, self._iy0 = grown, seen, ix0, iy0

    def reserve(self, low: np.ndarray, high: np.ndarray) -> None:
        """Allocate the grid once to cover world points ``low..high`` ``(2,)`` (m), so that
        scans inside never grow it (growing copies the grid and pads it by half); the cells
        and what :meth:`grid` returns are those of a grid grown scan by scan."""
        if self._log_odds.size:
            raise ValueError("reserve() before the first scan")
        cell_low = self._cells(np.asarray(low, dtype=float).reshape(1, 2))[0]
        cell_high = self._cells(np.asarray(high, dtype=float).reshape(1, 2))[0]
        shape = (int(cell_high[1] - cell_low[1]) + 1, int(cell_high[0] - cell_low[0]) + 1)
        self._log_odds = np.zeros(shape, dtype=np.float32)
        self._seen = np.zeros(shape, dtype=bool)
        self._ix0, self._iy0 = int(cell_low[0]), int(cell_low[1])

    def _linear(self, cells: np.ndarray) -> np.ndarray:
        width = self._log_odds.shape[1]
        return (cells[:, 1] - self._iy0) * width + (cells[:, 0] - self._ix0)

    def add_scan(self, pose_world: np.ndarray, points_robot: np.ndarray,
                 origin_robot: np.ndarray | None = None) -> None:
        """Add one scan: ``(N, 2)`` end points in the robot frame (m) seen from the robot
        pose ``(3,)`` (world frame); rays start at ``origin_robot`` ``(2,)`` (the laser's
        position on the robot, default the robot origin)."""
        pose = np.asarray(pose_world, dtype=float).reshape(3)
        points = np.asarray(points_robot, dtype=float).reshape(-1, 2)
        points = points[np.isfinite(points).all(axis=1)]
        start = np.zeros(2) if origin_robot is None else np.asarray(origin_robot, float)[:2]
        origin = transform_points(pose, start[None, :])[0]
        ends = transform_points(pose, points)
        self.scans += 1
        if len(ends) == 0:
            return
        delta = ends - origin
        length = np.hypot(delta[:, 0], delta[:, 1])
        hit = np.ones(len(ends), dtype=bool)
        if self.max_range is not None:
            beyond = length > self.max_range
            hit[beyond] = False
            scale = np.where(beyond, self.max_range / np.maximum(length, 1e-12), 1.0)
            delta = delta * scale[:, None]
            ends = origin + delta
            length = np.minimum(length, self.max_range)
        step = 0.5 * self.resolution
        # samples at t = 0, step, 2 step, ... short of the end point's own cell
        samples = np.maximum(np.ceil((length - 0.5 * self.resolution) / step), 0).astype(np.int64)
        unit = delta / np.maximum(length, 1e-12)[:, None]
        end_cells = self._cells(ends[hit])
        # Every ray sample lies on the segment from the origin to its (clipped) end point,
        # at least half a cell short of it, and floor is monotonic: the cells of the origin
        # and of every end point bound the scan's box (min/max over the ~10⁵ samples was a
        # third of a scan's cost).
        corner_cells = self._cells(np.vstack((origin[None, :], ends)))
        low, high = corner_cells.min(axis=0), corner_cells.max(axis=0)
        self._ensure(low, high)
        # Each touched cell once: marks in the scan's own box instead of sorting the
        # ~10⁵ ray samples (np.unique was most of a scan's cost).
        box_width = int(high[0] - low[0]) + 1
        box_cells = box_width * (int(high[1] - low[1]) + 1)
        hit_mark = np.zeros(box_cells, dtype=bool)
        hit_mark[(end_cells[:, 1] - low[1]) * box_width + (end_cells[:, 0] - low[0])] = True
        free_mark = np.zeros(box_cells, dtype=bool)
        from vorslam._grid_kernel import mark_free

        mark_free(float(origin[0]), float(origin[1]), np.ascontiguousarray(unit), samples,
                  step, self.resolution, int(low[0]), int(low[1]), box_width, free_mark)
        free_mark &= ~hit_mark
        width = self._log_odds.shape[1]

        def linear(mark: np.ndarray) -> np.ndarray:
            local = np.flatnonzero(mark)
            return ((local // box_width + (low[1] - self._iy0)) * width
                    + local % box_width + (low[0] - self._ix0))

        occupied, free = linear(hit_mark), linear(free_mark)
        flat = self._log_odds.reshape(-1)
        seen = self._seen.reshape(-1)
        flat[free] += self._miss
        flat[occupied] += self._hit
        touched = np.concatenate((free, occupied))
        flat[touched] = np.clip(flat[touched], self._clamp[0], self._clamp[1])
        seen[touched] = True

    def add_occupied(self, points_world: np.ndarray) -> None:
        """Mark the cells of ``(N, 2)`` world points (e.g. local-map points) as hit once."""
        points = np.asarray(points_world, dtype=float).reshape(-1, 2)
        points = points[np.isfinite(points).all(axis=1)]
        if len(points) == 0:
            return
        cells = self._cells(points)
        self._ensure(cells.min(axis=0), cells.max(axis=0))
        occupied = np.unique(self._linear(cells))
        flat = self._log_odds.reshape(-1)
        flat[occupied] = np.clip(flat[occupied] + self._hit, self._clamp[0], self._clamp[1])
        self._seen.reshape(-1)[occupied] = True

    def grid(self, margin_cells: int = 2) -> OccupancyGrid:
        """The grid cropped to the observed cells plus ``margin_cells`` of unknown."""
        if not self._seen.any():
            image = np.full((1, 1), PGM_UNKNOWN, dtype=np.uint8)
            return OccupancyGrid(image, self.resolution, np.zeros(3),
                                 np.zeros((1, 1), dtype=np.float32))
        rows = np.flatnonzero(self._seen.any(axis=1))
        cols = np.flatnonzero(self._seen.any(axis=0))
        r0, r1 = rows[0] - margin_cells, rows[-1] + 1 + margin_cells
        c0, c1 = cols[0] - margin_cells, cols[-1] + 1 + margin_cells
        height, width = self._log_odds.shape
        shape = (r1 - r0, c1 - c0)
        if r0 >= 0 and c0 >= 0 and r1 <= height and c1 <= width:
            # Inside the grid (always, for a reserved one): views, not a second grid.
            log_odds = self._log_odds[r0:r1, c0:c1]
            seen = self._seen[r0:r1, c0:c1]
        else:  # the margin reaches past the grid's edge: the crop copied once
            log_odds = np.zeros(shape, dtype=np.float32)
            seen = np.zeros(shape, dtype=bool)
            src_rows = slice(max(r0, 0), min(r1, height))
            src_cols = slice(max(c0, 0), min(c1, width))
            dst = (slice(src_rows.start - r0, src_rows.stop - r0),
                   slice(src_cols.start - c0, src_cols.stop - c0))
            log_odds[dst] = self._log_odds[src_rows, src_cols]
            seen[dst] = self._seen[src_rows, src_cols]
        image = np.full(shape, PGM_UNKNOWN, dtype=np.uint8)
        # Row blocks: the float64 probabilities of a campus-sized map would be gigabytes.
        block = max(1, 2**22 // max(shape[1], 1))
        for start in range(0, shape[0], block):
            part = slice(start, start + block)
            probability = 1.0 / (1.0 + np.exp(-log_odds[part].astype(np.float64)))
            image[part][seen[part] & (probability > OCCUPIED_THRESH)] = PGM_OCCUPIED
            image[part][seen[part] & (probability < FREE_THRESH)] = PGM_FREE
        origin = np.array([(self._ix0 + c0) * self.resolution,
                           (self._iy0 + r0) * self.resolution, 0.0])
        # internal rows run bottom-up; the image's first row is the top (largest y)
        return OccupancyGrid(np.ascontiguousarray(image[::-1]), self.resolution, origin,
                             np.ascontiguousarray(log_odds[::-1]))


def occupancy_grid(scans: Iterable[tuple], resolution: float = 0.05,
                   map_points_world: np.ndarray | None = None, *,
                   max_range: float | None = None, **model: float) -> OccupancyGrid:
    """Build an occupancy grid from a stream of scans (memory bounded by the grid).

    Args:
        scans: iterable of ``(pose_world (3,), points_robot (N, 2))`` or
            ``(pose_world, points_robot, origin_robot (2,))``: robot pose (world frame,
            m, rad), scan end points in the robot frame (m), optional ray origin on the
            robot (the laser position).
        resolution: cell edge, m (default 5 cm).
        map_points_world: optional ``(M, 2)`` points (e.g. all local-map points in world
            coordinates) whose cells get one more hit, after the scans.
        max_range: rays longer than this (m) clear space up to it and mark no hit.
        **model: ``hit_probability``, ``miss_probability``, ``clamp`` of
            :class:`OccupancyGridBuilder`.
    """
    builder = OccupancyGridBuilder(resolution, max_range=max_range, **model)
    for item in scans:
        builder.add_scan(*item)
    if map_points_world is not None:
        builder.add_occupied(map_points_world)
    return builder.grid()
