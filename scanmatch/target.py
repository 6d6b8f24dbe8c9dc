"""A registration target built once and matched many times: voxel map, KD-tree, local lines.

The local line of a target point is the total-least-squares line through its
``normal_neighbors`` nearest target points within ``normal_radius`` (local PCA), with a
least-median search for the dominant line where the neighbourhood may straddle two walls.
Lines are computed lazily, the first time a source point pairs with that target point, and
cached, so a large map costs only the lines that are used; each is still computed once per
target. Which neighbours a line keeps is found by a compiled kernel
(:mod:`scanmatch._lines_kernel`), the fit to them by array code; :func:`fit_rows_reference`
is the whole algorithm in array code, the kernel's test reference.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial import cKDTree

from scanmatch._kiss import KissVoxelMap
from scanmatch.config import ICPConfig


@dataclass(frozen=True)
class LocalLines:
    """Local line fits of some target points (rows follow the requested indices).

    Attributes:
        mean: ``(K, 2)`` centroid of the neighbours, target frame, m.
        normal: ``(K, 2)`` unit normal of the fitted line.
        tangent: ``(K, 2)`` unit direction of the fitted line.
        neighbors: ``(K, k)`` indices of the neighbours into the target points (valid where
            ``neighbor_mask``).
        neighbor_mask: ``(K, k)`` True for an actual neighbour.
        along: ``(K, k)`` neighbour coordinates along the line from the centroid, m (0 where
            masked).
        along_sq_sum: ``(K,)`` sum of ``along**2``, m².
        count: ``(K,)`` number of neighbours.
        is_line: ``(K,)`` True where the neighbourhood is flat enough to be a line.
        scatter: ``(K,)`` unbiased variance of the neighbours across the line, m².
    """

    mean: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    neighbors: np.ndarray
    neighbor_mask: np.ndarray
    along: np.ndarray
    along_sq_sum: np.ndarray
    count: np.ndarray
    is_line: np.ndarray
    scatter: np.ndarray

    def subset(self, rows: np.ndarray) -> LocalLines:
        """The lines of ``rows`` (a boolean mask or indices into these rows)."""
        return LocalLines(*(getattr(self, f.name)[rows] for f in fields(self)))


class Target:
    """Target points prepared for repeated registration (see :meth:`from_points`).

    Attributes:
        points: ``(M, 2)`` target points in the target frame, m.
        config: the :class:`ICPConfig` the target was built for.
        tree: KD-tree over ``points``.
        voxel_map: kiss-icp voxel map of ``points`` (its own, or one shared with the caller).
    """

    def __init__(self, points: np.ndarray, config: ICPConfig,
                 voxel_map: KissVoxelMap | None = None) -> None:
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(points)):
            raise ValueError("target points must be finite")
        self.points = points
        self.config = config
        self.tree = cKDTree(points) if len(points) else None
        if voxel_map is None:
            voxel_map = KissVoxelMap(config.voxel_size, config.max_points_per_voxel)
            voxel_map.add_points(points)
        elif voxel_map.voxel_size < config.kiss_distance:
            raise ValueError(
                f"voxel map of {voxel_map.voxel_size!r} m voxels is smaller than kiss_distance "
                f"{config.kiss_distance!r} m: kiss-icp searches only the 27 voxels around a "
                "point and would silently miss farther correspondences")
        self.voxel_map = voxel_map
        m, k = len(points), config.normal_neighbors
        self._done = np.zeros(m, dtype=bool)
        self._mean = np.zeros((m, 2))
        self._normal = np.zeros((m, 2))
        self._tangent = np.zeros((m, 2))
        self._neighbors = np.zeros((m, k), dtype=np.intp)
        self._mask = np.zeros((m, k), dtype=bool)
        self._along = np.zeros((m, k))
        self._along_sq = np.zeros(m)
        self._count = np.zeros(m, dtype=np.intp)
        self._is_line = np.zeros(m, dtype=bool)
        self._scatter = np.zeros(m)
        self._grids: dict[float, tuple | bool] = {}

    @classmethod
    def from_points(cls, points: np.ndarray, config: ICPConfig | None = None) -> Target:
        """Build a target from ``(M, 2)`` points (target frame, m) for ``config``."""
        return cls(points, config if config is not None else ICPConfig())

    @classmethod
    def from_voxel_map(cls, voxel_map: KissVoxelMap, config: ICPConfig) -> Target:
        """A target over the points of an existing kiss-icp voxel map (shared, not copied).

        For a map that grows scan by scan (laser odometry): the registration uses the map
        itself and only the KD-tree and the lines are built here. The map's voxels must be
        at least ``config.kiss_distance`` (the 27-voxel pitfall), else ``ValueError``.
        """
        return cls(voxel_map.points(), config, voxel_map=voxel_map)

    def __len__(self) -> int:
        return len(self.points)

    def nearest(self, points: np.ndarray, max_distance: float) -> np.ndarray:
        """``(N,)`` index of the target point nearest to each of ``points`` ``(N, 2)``
        (target frame, m) closer than ``max_distance`` m, -1 where none is.

        The KD-tree's answer (up to exact ties), by a compiled search of a grid of
        ``max_distance`` cells (built once per distance and cached): about a tenth of the
        cost of a KD-tree query of a few hundred points, which is what registration does
        at every iteration. A target too spread for a compact grid uses the tree.
        """
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        if len(self.points) == 0 or len(points) == 0:
            return np.full(len(points), -1, dtype=np.intp)
        cell = float(max_distance)
        grid = self._grids.get(cell)
        if grid is None:
            grid = self._grids[cell] = self._grid(cell)
        if grid is False:
            distance, index = self.tree.query(points, distance_upper_bound=max_distance)
            return np.where(np.isfinite(distance), index, -1).astype(np.intp)
        from scanmatch._lines_kernel import grid_nearest

        order, start, x0, y0, nx, ny = grid
        return grid_nearest(self.points, order, start, cell, x0, y0, nx, ny, points, cell)

    def _grid(self, cell: float) -> tuple | bool:
        """The bucket grid of the target points for :meth:`nearest` (False: too many
        cells, e.g. a tiny distance over a large map)."""
        from scanmatch._lines_kernel import grid_build

        if not (np.isfinite(cell) and cell > 0.0):
            return False
        low = self.points.min(axis=0)
        extent = self.points.max(axis=0) - low
        nx, ny = (int(v) for v in np.floor(extent / cell) + 1)
        if nx * ny > _MAX_GRID_CELLS:
            return False
        order, start = grid_build(self.points, cell, float(low[0]), float(low[1]), nx, ny)
        return order, start, float(low[0]), float(low[1]), nx, ny

    def ensure_lines(self, indices: np.ndarray) -> None:
        """Fit the local lines of the target points ``indices`` not fitted yet."""
        missing = indices[~self._done[indices]]
        if len(missing):
            self._fit_lines(np.unique(missing))

    def line_geometry(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mean (K, 2), normal (K, 2), is_line (K,))`` of the lines of ``indices``: the
        part of :meth:`lines` the registration iterations need (fitted on demand)."""
        indices = np.asarray(indices, dtype=np.intp)
        self.ensure_lines(indices)
        return self._mean[indices], self._normal[indices], self._is_line[indices]

    def lines(self, indices: np.ndarray) -> LocalLines:
        """The local lines of the target points ``indices`` ``(K,)`` (computed once, cached)."""
        indices = np.asarray(indices, dtype=np.intp)
        self.ensure_lines(indices)
        return LocalLines(
            mean=self._mean[indices], normal=self._normal[indices],
            tangent=self._tangent[indices], neighbors=self._neighbors[indices],
            neighbor_mask=self._mask[indices], along=self._along[indices],
            along_sq_sum=self._along_sq[indices], count=self._count[indices],
            is_line=self._is_line[indices], scatter=self._scatter[indices])

    def _fit_lines(self, indices: np.ndarray) -> None:
        cfg = self.config
        k = min(cfg.normal_neighbors, len(self.points))
        distances, neighbors = self.tree.query(self.points[indices], k=k,
                                               distance_upper_bound=cfg.normal_radius)
        distances = distances.reshape(len(indices), k)
        neighbors = neighbors.reshape(len(indices), k)
        mask = np.isfinite(distances)
        neighbors = np.where(mask, neighbors, 0)
        rows = fit_rows(self.points, neighbors, mask, cfg.sigma_floor, cfg.max_line_flatness)
        mean, normal, tangent, mask, along, along_sq, count, is_line, scatter = rows
        kk = self._neighbors.shape[1]
        if k < kk:  # fewer target points than neighbours asked for: pad the cache rows
            pad = ((0, 0), (0, kk - k))
            neighbors, mask, along = (np.pad(a, pad) for a in (neighbors, mask, along))
        self._mean[indices] = mean
        self._normal[indices] = normal
        self._tangent[indices] = tangent
        self._neighbors[indices] = neighbors
        self._mask[indices] = mask
        self._along[indices] = along
        self._along_sq[indices] = along_sq
        self._count[indices] = count
        self._is_line[indices] = is_line
        self._scatter[indices] = scatter
        self._done[indices] = True


def fit_rows(points: np.ndarray, neighbors: np.ndarray, mask: np.ndarray, sigma_floor: float,
             max_line_flatness: float) -> tuple[np.ndarray, ...]:
    """The local line of each neighbourhood ``neighbors (K, k)`` (indices into
    ``points (M, 2)``, target frame, m; valid where ``mask``).

    Returns ``(mean (K, 2), normal (K, 2), tangent (K, 2), mask (K, k), along (K, k),
    along_sq (K,), count (K,), is_line (K,), scatter (K,))`` as in :class:`LocalLines`.
    Which neighbours each line keeps (the robust least-median search, most of the cost)
    comes from the compiled kernel; the fit to them is the array code's, so the lines are
    bit-identical to :func:`fit_rows_reference`'s wherever the kernel keeps the same
    neighbours (a 1e-15 difference in a line moves a registration by as much and a
    filter's later decisions by more).
    """
    from scanmatch._lines_kernel import fit_lines

    n_rows, k = neighbors.shape
    out = (np.empty((n_rows, 2)), np.empty((n_rows, 2)), np.empty((n_rows, 2)),
           np.empty((n_rows, k), dtype=bool), np.empty((n_rows, k)), np.empty(n_rows),
           np.empty(n_rows, dtype=np.intp), np.empty(n_rows, dtype=bool), np.empty(n_rows))
    fit_lines(np.ascontiguousarray(points, dtype=np.float64),
              np.ascontiguousarray(neighbors, dtype=np.intp), np.ascontiguousarray(mask),
              float(sigma_floor), float(max_line_flatness), *out)
    return _line_rows(points[neighbors], out[3], max_line_flatness)


def fit_rows_reference(points: np.ndarray, neighbors: np.ndarray, mask: np.ndarray,
                       sigma_floor: float, max_line_flatness: float
                       ) -> tuple[np.ndarray, ...]:
    """:func:`fit_rows` in numpy array code (the reference the kernel is tested against)."""
    gathered = points[neighbors]                      # (K, k, 2)
    fit = _fit(gathered, mask)
    # The robust search is needed only where the plain fit may straddle two walls: a
    # neighbourhood that is not thin, or has a point far off the line for its scatter.
    offset = np.abs(np.einsum("ijc,ic->ij", fit.centred, fit.normal))
    robust = _MAD_TO_SIGMA * _masked_median(offset, mask)
    gate = _INLIER_GATE * np.maximum(robust, sigma_floor)
    with np.errstate(divide="ignore", invalid="ignore"):
        thin = fit.minor <= _CLEAN_FLATNESS * fit.major
    suspect = ~(thin & np.all(~mask | (offset <= gate[:, None]), axis=1))
    if np.any(suspect):
        mask = mask.copy()
        mask[suspect] = _dominant_line_inliers(gathered[suspect], mask[suspect], sigma_floor)
    return _line_rows(gathered, mask, max_line_flatness)


def _line_rows(gathered: np.ndarray, mask: np.ndarray, max_line_flatness: float
               ) -> tuple[np.ndarray, ...]:
    """The lines through the kept neighbours ``mask (K, k)`` of ``gathered (K, k, 2)``."""
    fit = _fit(gathered, mask)
    count = mask.sum(axis=1)
    along = np.einsum("ijk,ik->ij", fit.centred, fit.tangent)
    with np.errstate(divide="ignore", invalid="ignore"):
        flatness = np.where(fit.major > 0.0, fit.minor / fit.major, 1.0)
        # minor = (1/n) sum of squared offsets across the line; n - 2 dof remain after
        # fitting its offset and angle.
        scatter = np.where(count > 2, np.maximum(fit.minor, 0.0) * count / (count - 2), 0.0)
    is_line = (count >= 3) & (flatness <= max_line_flatness)
    return (fit.mean, fit.normal, fit.tangent, mask, along, np.sum(along**2, axis=1), count,
            is_line, scatter)


# Cells a nearest-neighbour grid may have (8 MB of cell starts) before the tree is used.
_MAX_GRID_CELLS = 1 << 20

# Candidate directions tried per neighbourhood (through the point and its farthest
# neighbours) and the inlier gate around the chosen line, in robust noise scales.
_CANDIDATES = 8
_INLIER_GATE = 3.5
# A plain fit thinner than this (smallest / largest scatter) with no point beyond the gate
# is taken as clean and skips the robust search.
_CLEAN_FLATNESS = 0.005
_MAD_TO_SIGMA = 1.4826
# The least-median scale of n points with 2 fitted parameters is corrected by this
# small-sample factor (Rousseeuw and Leroy 1987): 1 + 5 / (n - 2).
_LMEDS_SMALL_SAMPLE = 5.0


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over the last axis of ``values`` where ``mask`` (lower median; inf if empty)."""
    masked = np.where(mask, values, np.inf)
    count = mask.sum(axis=-1)
    middle = np.maximum(count - 1, 0) // 2
    full = count == values.shape[-1]
    if np.all(full):
        # The common case, every neighbourhood full: a partition is enough.
        kth = int(middle.flat[0]) if middle.size else 0
        return np.partition(masked, kth, axis=-1)[..., kth]
    ordered = np.sort(masked, axis=-1)
    return np.take_along_axis(ordered, middle[..., None], axis=-1)[..., 0]


def _dominant_line_inliers(gathered: np.ndarray, mask: np.ndarray,
                           sigma_floor: float) -> np.ndarray:
    """``(K, k)`` mask of the neighbours on the dominant line of each neighbourhood.

    A neighbourhood at the end of a wall reaches round the corner onto the next wall; a
    least-squares line through all of it tilts between the two. The dominant line is found
    by least median of squares (robust to up to half the points off it): among lines
    through the point itself (``gathered[:, 0]``, the nearest neighbour of a query is the
    point) and one of its farthest neighbours, the one with the smallest median offset.
    Its inliers are the neighbours within ``_INLIER_GATE`` robust scales, refined once
    by a least-squares fit to them.
    """
    n_rows, k, _ = gathered.shape
    count = mask.sum(axis=1)
    centre = gathered[:, 0, :]
    m = min(_CANDIDATES, k - 1)
    picks = np.arange(k - m, k)
    # Farthest valid neighbours: the query returns them sorted, invalid ones last.
    last_valid = np.maximum(count - 1, 1)
    cand_index = np.clip(last_valid[:, None] - (k - 1 - picks)[None, :], 1, k - 1)
    cand_valid = (np.take_along_axis(mask, cand_index, axis=1)
                  & (cand_index <= last_valid[:, None]))
    direction = np.take_along_axis(gathered, cand_index[..., None], axis=1) - centre[:, None]
    length = np.linalg.norm(direction, axis=2)
    cand_valid &= length > 0.0
    direction /= np.maximum(length, 1e-12)[..., None]
    normal = np.stack((-direction[..., 1], direction[..., 0]), axis=-1)        # (K, m, 2)
    relative = gathered - centre[:, None, :]                                   # (K, k, 2)
    offsets = np.abs(np.einsum("imc,ijc->imj", normal, relative))              # (K, m, k)
    median = _masked_median(offsets, np.broadcast_to(mask[:, None, :], offsets.shape))
    median = np.where(cand_valid, median, np.inf)
    best = np.argmin(median, axis=1)
    best_median = median[np.arange(n_rows), best]
    best_offsets = offsets[np.arange(n_rows), best]                            # (K, k)
    dof = np.maximum(count - 2, 1)
    scale = _MAD_TO_SIGMA * (1.0 + _LMEDS_SMALL_SAMPLE / dof) * np.where(
        np.isfinite(best_median), best_median, 0.0)
    gate = _INLIER_GATE * np.maximum(scale, sigma_floor)[:, None]
    inliers = mask & (best_offsets <= gate)
    fit = _fit(gathered, inliers)
    refined = np.abs(np.einsum("ijc,ic->ij", gathered - fit.mean[:, None, :], fit.normal))
    refined_inliers = mask & (refined <= gate)
    # Rows with no valid candidate (fewer than two points) keep what they had.
    return np.where(np.isfinite(best_median)[:, None], refined_inliers, mask)


@dataclass(frozen=True)
class _Fit:
    mean: np.ndarray        # (K, 2)
    tangent: np.ndarray     # (K, 2)
    normal: np.ndarray      # (K, 2)
    major: np.ndarray       # (K,) scatter along the line, m²
    minor: np.ndarray       # (K,) scatter across the line, m²
    centred: np.ndarray     # (K, k, 2) neighbours minus the mean (0 where masked)


def _fit(gathered: np.ndarray, mask: np.ndarray) -> _Fit:
    """Total-least-squares lines through the masked rows of ``gathered`` ``(K, k, 2)``."""
    count = mask.sum(axis=1)
    weights = mask / np.maximum(count, 1)[:, None]
    mean = np.einsum("ij,ijk->ik", weights, gathered)
    centred = (gathered - mean[:, None, :]) * mask[..., None]
    sxx = np.einsum("ij,ij->i", weights, centred[..., 0] ** 2)
    syy = np.einsum("ij,ij->i", weights, centred[..., 1] ** 2)
    sxy = np.einsum("ij,ij,ij->i", weights, centred[..., 0], centred[..., 1])
    # Closed-form eigen-decomposition of the 2x2 scatter matrix.
    half_gap = np.hypot(0.5 * (sxx - syy), sxy)
    phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    tangent = np.column_stack((np.cos(phi), np.sin(phi)))
    normal = np.column_stack((-tangent[:, 1], tangent[:, 0]))
    return _Fit(mean=mean, tangent=tangent, normal=normal,
                major=0.5 * (sxx + syy) + half_gap, minor=0.5 * (sxx + syy) - half_gap,
                centred=centred)
