"""Correlative scan matching over a pose window: the place-recognition search of a loop.

ICP converges only from within a few decimetres and degrees; at a revisit the drift is
larger. So the scan is first placed by exhaustive search over a window of headings and
translations (Olson 2009; Hess et al. 2016), exact over the discretised window by
branch and bound:

1. the target points (a submap, target frame) are rasterised at ``resolution`` into a
   likelihood field ``L = exp(-d² / 2σ²)`` (``d``: distance to the nearest target point);
2. level ``l`` of a hierarchy holds the maximum of ``L`` over blocks of ``factor^l ×
   factor^l`` cells, so the mean over the scan points of level ``l`` at a block's corner
   bounds from above every score of the translations inside that block;
3. a best-first search over (heading, block) nodes, starting from the top level for
   every heading, splits the most promising node into its ``factor²`` children; the first
   finest-level node taken off the queue is the best pose.

The score is the mean likelihood over the scan points: the fraction of the scan that lies
on the target, in [0, 1]. The same search continued outside neighbourhoods of the peaks
found so far gives the next *distinct* peaks: several of similar score mean an ambiguous
place (a corridor of equal pilasters, a featureless corridor).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from vorslam.geometry import rotation, wrap_angle
from vorslam.loops._search_kernel import (
    block_maxima,
    branch_and_bound,
    squared_distance_within,
)


@dataclass(frozen=True)
class SearchWindow:
    """A box of poses ``center ± half_width`` (m, m, rad), in the target frame."""

    center: np.ndarray
    half_width: np.ndarray


@dataclass(frozen=True)
class SearchResult:
    """The distinct peaks of a correlative search, best first.

    Attributes:
        scores: ``(P,)`` mean likelihood over the source points of each peak, in [0, 1],
            decreasing; P = 0 when nothing reached ``min_score``.
        poses: ``(P, 3)`` their poses (source frame in the target frame, m and rad). Peak
            ``p`` is the best pose outside the exclusion zones of peaks ``0..p-1``; only
            peaks of at least ``ratio_of_interest`` × the best are sought.
        headings: headings of the window; nodes: search nodes expanded.
    """

    scores: np.ndarray
    poses: np.ndarray
    headings: int
    nodes: int

    @property
    def score(self) -> float:
        """The best score (0 when nothing reached ``min_score``)."""
        return float(self.scores[0]) if len(self.scores) else 0.0

    @property
    def pose(self) -> np.ndarray | None:
        """``(3,)`` the best pose, or None."""
        return self.poses[0].copy() if len(self.scores) else None

    @property
    def ambiguity(self) -> float:
        """Second peak's score over the best's (0 = unique, 1 = two equal places)."""
        if len(self.scores) < 2 or self.scores[0] <= 0.0:
            return 0.0
        return float(self.scores[1] / self.scores[0])


class LikelihoodField:
    """The likelihood field of target points (target frame, m) and its max hierarchy.

    Args:
        points: ``(M, 2)`` target points, m.
        resolution: cell edge, m.
        sigma: width of the likelihood around a point, m.
        factor: each level's blocks are ``factor`` × ``factor`` blocks of the level below.
        levels: number of levels above the finest.
        region: optional ``(low (2,), high (2,))`` box (target frame, m) that the source
            points can reach; target points farther outside it are left out.
    """

    def __init__(self, points: np.ndarray, resolution: float, sigma: float, factor: int = 4,
                 levels: int = 2, region: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> None:
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        if region is not None:
            # Only what a source point can reach matters (plus the likelihood's tail).
            low_r = np.asarray(region[0]) - 4.0 * sigma
            high_r = np.asarray(region[1]) + 4.0 * sigma
            points = points[np.all((points >= low_r) & (points <= high_r), axis=1)]
        if len(points) == 0:
            raise ValueError("likelihood field of an empty target")
        self.resolution = float(resolution)
        self.factor = max(int(factor), 2)
        # A border of empty cells wider than the likelihood's tail: every lookup outside
        # the grid is clipped onto it and scores zero.
        pad = int(math.ceil(4.0 * sigma / resolution)) + 2
        low, high = points.min(axis=0), points.max(axis=0)
        if region is not None:
            # Cover all the source can reach (and the top blocks' corners), so that the
            # search's lookups need no clipping.
            extra = max(int(factor), 2) ** int(levels) * resolution
            low = np.minimum(low, np.asarray(region[0]) - extra)
            high = np.maximum(high, np.asarray(region[1]) + extra)
        self.origin = low - pad * resolution
        shape = np.ceil((high - self.origin) / resolution).astype(int) + pad + 1
        cells = np.floor((points - self.origin) / resolution).astype(int)
        # The likelihood is below 1e-14 beyond 8σ of the nearest point (taken as zero):
        # the distance transform and the block maxima need only the box of the points
        # grown by that much, often a fraction of the window's grid.
        margin = int(math.ceil(8.0 * sigma / resolution)) + 1
        low_cell = np.maximum(cells.min(axis=0) - margin, 0)
        high_cell = np.minimum(cells.max(axis=0) + margin + 1, shape)
        box = (slice(low_cell[0], high_cell[0]), slice(low_cell[1], high_cell[1]))
        occupied = np.zeros(high_cell - low_cell, dtype=bool)
        occupied[cells[:, 0] - low_cell[0], cells[:, 1] - low_cell[1]] = True
        # The exact squared distance in cells where it is within the margin, inf beyond
        # (compiled; the same distances as scipy's distance_transform_edt, the square root
        # of these integers, wherever they are below 8σ, the only ones used).
        distance = np.sqrt(squared_distance_within(occupied, margin)) * resolution
        near = distance < 8.0 * sigma
        # All levels in one (levels + 1, cells) array, which the compiled search takes;
        # grids[l] are its rows (views), grids[0] the fine likelihood.
        self.stack = np.zeros((int(levels) + 1, int(shape[0]) * int(shape[1])))
        fine = self.stack[0].reshape(shape)
        fine_box = np.zeros(occupied.shape)
        fine_box[near] = np.exp(-0.5 * (distance[near] / sigma) ** 2)
        fine[box] = fine_box
        fine[0, :] = fine[-1, :] = fine[:, 0] = fine[:, -1] = 0.0
        self.shape = fine.shape
        # grids[l][i, j] = max of fine[i:i+f^l, j:j+f^l] (zero beyond the grid); only
        # windows that reach into the box can be non-zero.
        block_maxima(self.stack, int(shape[0]), int(shape[1]), self.factor,
                     low_cell.astype(np.int64), high_cell.astype(np.int64))
        self.grids = list(self.stack)

    @property
    def levels(self) -> int:
        """Levels above the finest."""
        return len(self.grids) - 1

    def cells(self, points: np.ndarray) -> np.ndarray:
        """Integer cell indices ``(N, 2)`` of points ``(N, 2)`` in the target frame."""
        return np.floor((points - self.origin) / self.resolution).astype(np.intp)

    def lookup(self, level: int, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Values of level ``level`` at cells ``(ix, iy)`` (any shape; zero outside)."""
        ix = np.clip(ix, 0, self.shape[0] - 1)
        iy = np.clip(iy, 0, self.shape[1] - 1)
        return self.grids[level][ix * self.shape[1] + iy]

    def score(self, points: np.ndarray) -> float:
        """Mean fine likelihood of ``(N, 2)`` points (target frame)."""
        cells = self.cells(points)
        return float(self.lookup(0, cells[:, 0], cells[:, 1]).mean())


def correlative_search(source: np.ndarray, field: LikelihoodField, window: SearchWindow,
                       angle_step: float, exclusion_xy: float = 0.5,
                       exclusion_theta: float = math.radians(10.0),
                       ratio_of_interest: float = 0.8, min_score: float = 0.0,
                       max_peaks: int = 2, batch: int = 32) -> SearchResult:
    """The pose in ``window`` that puts ``source`` best onto the field's target.

    The branch and bound of :func:`correlative_search_reference` compiled
    (:mod:`vorslam.loops._search_kernel`): the same arguments and a bit-identical result.
    """
    source = np.asarray(source, dtype=float).reshape(-1, 2)
    if len(source) == 0:
        raise ValueError("correlative search of an empty source")
    center = np.asarray(window.center, dtype=float)
    plan = _plan(source, field, window, angle_step)
    thetas, base_x, base_y, clip, top, size, n_x, n_y = plan
    stack = getattr(field, "stack", None)
    if stack is None:  # a field built elsewhere: its levels stacked here
        stack = np.vstack([np.asarray(g, dtype=float) for g in field.grids])
    scores, poses, found, expanded = branch_and_bound(
        stack, int(field.shape[0]), int(field.shape[1]),
        np.ascontiguousarray(base_x, dtype=np.int64),
        np.ascontiguousarray(base_y, dtype=np.int64), bool(clip), thetas, center,
        float(field.resolution), size.astype(np.int64), int(top), int(n_x), int(n_y),
        int(field.factor), float(exclusion_xy), float(exclusion_theta),
        float(ratio_of_interest), float(min_score), max(int(max_peaks), 1),
        max(int(batch), 1))
    poses = poses[:found].copy()
    poses[:, 2] = wrap_angle(poses[:, 2])
    return SearchResult(scores=scores[:found].copy(), poses=poses, headings=len(thetas),
                        nodes=int(expanded))


def _plan(source: np.ndarray, field: LikelihoodField, window: SearchWindow,
          angle_step: float) -> tuple:
    """The search's headings ``(T,)``, the source's cells ``(T, N)`` at each (x, y), whether
    lookups must be clipped, the top level, the levels' block edges, the half-widths in
    cells."""
    center = np.asarray(window.center, dtype=float)
    half = np.asarray(window.half_width, dtype=float)
    res = field.resolution
    f = field.factor
    n_theta = int(math.floor(half[2] / angle_step + 1e-9))
    thetas = center[2] + angle_step * np.arange(-n_theta, n_theta + 1)
    n_x = int(math.ceil(half[0] / res))
    n_y = int(math.ceil(half[1] / res))
    top = 0
    while top < field.levels and f**top * 4 < 2 * max(n_x, n_y) + 1:
        top += 1
    size = np.array([f**level for level in range(top + 1)])
    base = np.array([field.cells(source @ rotation(theta).T + center[:2]) for theta in thetas])
    base_x, base_y = base[:, :, 0], base[:, :, 1]
    block = int(size[top])
    clip = (base_x.min() - n_x < 0 or base_y.min() - n_y < 0
            or base_x.max() + n_x + block >= field.shape[0]
            or base_y.max() + n_y + block >= field.shape[1])
    return thetas, base_x, base_y, clip, top, size, n_x, n_y


def correlative_search_reference(source: np.ndarray, field: LikelihoodField,
                                 window: SearchWindow, angle_step: float,
                                 exclusion_xy: float = 0.5,
                                 exclusion_theta: float = math.radians(10.0),
                                 ratio_of_interest: float = 0.8, min_score: float = 0.0,
                                 max_peaks: int = 2, batch: int = 32) -> SearchResult:
    """:func:`correlative_search` in array code (its reference; the tests compare them).

    Args:
        source: ``(N, 2)`` source points in the source frame, m.
        field: the target's likelihood field.
        window: the poses searched (source frame in the target frame).
        angle_step: heading spacing, rad.
        exclusion_xy, exclusion_theta: a peak must lie farther than this from every
            earlier peak in translation (m) or in heading (rad).
        ratio_of_interest: peaks after the best are sought down to this fraction of the
            best score.
        min_score: poses scoring below this are not searched for (no peak then).
        max_peaks: at most this many peaks (the best and its distinct competitors).
        batch: nodes split together in one vectorised step (more does extra work, fewer
            costs Python overhead; the result is the same). 32: on 120 CSAIL searches
            2.34 s, against 2.54 s at 64 and 2.68 s at 8.

    Returns:
        The :class:`SearchResult`.
    """
    source = np.asarray(source, dtype=float).reshape(-1, 2)
    if len(source) == 0:
        raise ValueError("correlative search of an empty source")
    center = np.asarray(window.center, dtype=float)
    res = field.resolution
    f = field.factor
    thetas, base_x, base_y, clip, top, size, n_x, n_y = _plan(source, field, window,
                                                              angle_step)
    width = field.shape[1]
    base_flat = base_x * width + base_y                     # (T, N) flat cell indices
    inverse_n = 1.0 / base_x.shape[1]

    def bounds(level: int, k: np.ndarray, ox: np.ndarray, oy: np.ndarray) -> np.ndarray:
        """Scores (level 0) or bounds ``(B,)`` of nodes at headings ``k``, offsets ``ox, oy``."""
        if clip:
            return field.lookup(level, base_x[k] + ox[:, None],
                                base_y[k] + oy[:, None]).sum(axis=1) * inverse_n
        return field.grids[level][base_flat[k] + (ox * width + oy)[:, None]].sum(axis=1) \
            * inverse_n

    # Root nodes: every heading × the top-level blocks covering [-n, n] on each axis.
    grid_x, grid_y = np.meshgrid(np.arange(-n_x, n_x + 1, size[top]),
                                 np.arange(-n_y, n_y + 1, size[top]), indexing="ij")
    grid_x, grid_y = grid_x.ravel(), grid_y.ravel()
    heap: list[tuple[float, int, int, int, int]] = []
    for k in range(len(thetas)):
        values = bounds(top, np.full(len(grid_x), k), grid_x, grid_y)
        keep = values >= ratio_of_interest * min_score
        heap += [(-value, top, k, x, y) for value, x, y
                 in zip(values[keep].tolist(), grid_x[keep].tolist(), grid_y[keep].tolist(),
                        strict=True)]
    heapq.heapify(heap)
    child_x, child_y = (a.ravel() for a in np.meshgrid(np.arange(f), np.arange(f),
                                                       indexing="ij"))
    expanded = 0
    peaks: list[np.ndarray] = []

    def far_enough(level: int, k: int, ox: int, oy: int) -> bool:
        """Whether the node may hold a pose outside the exclusion zones of all peaks."""
        span = res * (size[level] - 1)
        for peak in peaks:
            if abs(wrap_angle(thetas[k] - peak[2])) > exclusion_theta:
                continue
            x0 = center[0] + res * ox - peak[0]
            y0 = center[1] + res * oy - peak[1]
            if level == 0:
                if math.hypot(x0, y0) <= exclusion_xy:
                    return False
            elif math.hypot(max(abs(x0), abs(x0 + span)), max(abs(y0), abs(y0 + span))) \
                    <= exclusion_xy:
                return False
        return True

    # Nodes below prune can hold neither the best (>= min_score) nor a competitor worth
    # knowing (>= ratio_of_interest × best >= ratio_of_interest × min_score).
    prune = ratio_of_interest * min_score

    def pop_best(floor: float, distinct: bool) -> tuple[float, np.ndarray] | None:
        """The best finest-level node at or above ``floor`` (outside the peaks' zones)."""
        nonlocal expanded
        while heap:
            negative, level, k, ox, oy = heap[0]
            if -negative < floor:
                return None
            if level == 0:
                heapq.heappop(heap)
                if (abs(ox) <= n_x and abs(oy) <= n_y
                        and (not distinct or far_enough(0, k, ox, oy))):
                    return -negative, np.array([center[0] + res * ox, center[1] + res * oy,
                                                thetas[k]])
                continue
            nodes = []
            while heap and len(nodes) < batch and heap[0][1] > 0 and -heap[0][0] >= floor:
                node = heapq.heappop(heap)
                if not distinct or far_enough(*node[1:]):
                    nodes.append(node)
            if not nodes:
                continue
            expanded += len(nodes)
            levels = np.array([n[1] for n in nodes])
            for level in np.unique(levels).tolist():
                rows = [n for n, lv in zip(nodes, levels.tolist(), strict=True) if lv == level]
                span = int(size[level - 1])
                k = np.repeat([n[2] for n in rows], len(child_x))
                ox = (np.array([n[3] for n in rows])[:, None] + span * child_x).ravel()
                oy = (np.array([n[4] for n in rows])[:, None] + span * child_y).ravel()
                ok = ((ox <= n_x) & (ox + span - 1 >= -n_x)
                      & (oy <= n_y) & (oy + span - 1 >= -n_y))
                k, ox, oy = k[ok], ox[ok], oy[ok]
                values = bounds(level - 1, k, ox, oy)
                keep = values >= (floor if distinct else prune)
                for value, kk, x, y in zip(values[keep].tolist(), k[keep].tolist(),
                                           ox[keep].tolist(), oy[keep].tolist(), strict=True):
                    heapq.heappush(heap, (-value, level - 1, kk, x, y))
        return None

    scores: list[float] = []
    found = pop_best(min_score, distinct=False)
    while found is not None:
        scores.append(found[0])
        peaks.append(found[1])
        if len(peaks) >= max_peaks:
            break
        found = pop_best(max(ratio_of_interest * scores[0], 1e-12), distinct=True)
    poses = np.array(peaks).reshape(-1, 3)
    poses[:, 2] = wrap_angle(poses[:, 2])
    return SearchResult(scores=np.array(scores), poses=poses, headings=len(thetas),
                        nodes=expanded)
