"""Voronoi cells of the feature map and the dense local maps they hold (docs/method.md
section 1, steps 3 and 9).

The plane is divided by the Voronoi diagram of the corner features' vertices: the global
cell ``VP_i`` of feature ``i`` holds the points nearer to its vertex ``(x_i, y_i)`` than to
any other feature's vertex (Euclidean, positions only; ``phi`` plays no part). Every
feature owns one **local dense map**, a voxel grid in its own frame ``F_fi`` that keeps,
per voxel, the running mean of the points that fell in it and their count. Because the
points are relative to their feature, an EKF correction of the feature moves its map
rigidly and no stored point is ever rewritten.

Nothing here needs polygons: cell membership is a nearest-vertex query (``cKDTree``),
or, for points around one feature, a half-plane test against the few vertices near
enough to compete. :func:`cell_polygons` builds the clipped cells as polygons for
exports and plots only.

Storage of one local map: sorted ``int64`` voxel keys ``(V,)``, the per-voxel sums of the
points ``(V, 2)`` (feature frame, m) and counts ``(V,)``; the voxel mean is sum / count
(32 bytes per voxel, so the default cap of 2000 voxels bounds a cell at 64 kB).
Moving a voxel to another map moves its sum and count, i.e. a mean of count ``c`` moves
as one point of weight ``c``, so the total count is conserved by every re-partition.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from vorslam.errors import StateFormatError
from vorslam.geometry import inverse_transform_points, transform_points
from vorslam.params import check_section, param

# Below this many sites a dense distance matrix beats building a KD-tree (a scan has 3-6
# corners; the map has hundreds of features).
_BRUTE_FORCE_SITES = 32
_LOW32 = np.int64(0xFFFFFFFF)

STATS_KEYS = (
    "integrated",             # points added to local maps by integrate()
    "dropped_outside_cell",   # points given to integrate() that lay outside the feature's cell
    "dropped_far",            # points farther than max_point_distance from their feature
    "dropped_capped",         # points that would have opened a voxel beyond the cap
    "transferred_voxels",     # voxels moved to another map (transfer, repartition, removal)
    "transferred_count",      # their total count (points of weight)
    "merged_voxels",          # moved voxels that landed in an occupied voxel of the target
    "repartitions",           # calls of repartition()
    "removed_features",       # calls of remove_feature()
    "dropped_on_remove",      # count lost because the last feature of the map was removed
    "retracted",              # points removed again by take_out() (a retracted association)
    "retracted_not_found",    # points take_out() did not find (merged away by a transfer)
)


@dataclass(frozen=True)
class LocalMapConfig:
    """Local dense maps: voxel size, per-cell cap, re-partition period (docs/method.md step 9)."""

    voxel_size: float = param(
        0.05, unit="m", min=0.005, max=1.0,
        doc="edge of a local-map voxel in its feature's frame; each voxel keeps the mean of "
            "its points. 5 cm: about the laser noise at 2-4 m and 3-4 URG beams per voxel on "
            "a wall at 2 m, so the mean averages noise without blurring a corner")
    max_voxels_per_cell: int = param(
        2000, unit="voxels", min=1,
        doc="cap on the voxels one local map opens from observations (100 m of wall at 5 cm); "
            "points that would open more are dropped and counted (re-partition moves may "
            "exceed it, so no point is lost)")
    repartition_every: int = param(
        50, unit="steps", min=1,
        doc="re-partition all local maps every this many steps, as EKF corrections move the "
            "cell borders (docs/method.md step 9)")
    max_point_distance: float = param(
        10.0, unit="m", min=0.0,
        doc="points farther than this from their feature's vertex are not stored (the "
            "feature's heading error moves them by distance x angle); 0 = no limit")

    # The paper stores every point of the cell: no distance limit.
    PAPER = {"max_point_distance": 0.0}

    def __post_init__(self) -> None:
        check_section(self, "local_maps")


@dataclass(frozen=True)
class RepartitionStats:
    """What one re-partition moved: voxels, their total count, and how many merged."""

    moved_voxels: int
    moved_count: int
    merged_voxels: int
    features: int


# ----------------------------------------------------------------------------------------
# Cell membership


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=float)
    if array.size == 0:
        return np.empty((0, 2))
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{name}: expected an (N, 2) array, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: contains non-finite coordinates")
    return array


def _nearest_brute(points: np.ndarray, sites: np.ndarray) -> np.ndarray:
    # argmin_j |p - s_j|² = argmin_j (|s_j|² - 2 p·s_j): one matrix product; coordinates
    # relative to the first site keep the cancellation error at the scale of the map
    origin = sites[0]
    sites = sites - origin
    score = (sites * sites).sum(axis=1) - 2.0 * ((points - origin) @ sites.T)
    return np.argmin(score, axis=1)


def partition_scan(points_robot: np.ndarray, corners_robot: np.ndarray) -> np.ndarray:
    """Split a scan by the Voronoi diagram of its observed corners (docs/method.md step 3).

    Args:
        points_robot: ``(N, 2)`` scan points, robot frame, m.
        corners_robot: ``(m, 2)`` (or ``(m, 3)``; only x, y are used) observed corner
            vertices, robot frame, m.

    Returns:
        ``(N,)`` int: for every point the index (row of ``corners_robot``) of its nearest
        corner; all ``-1`` when ``m == 0``. Ties go to the lower index (up to 32 corners;
        beyond, the KD-tree picks one).
    """
    points = _as_points(points_robot, "points_robot")
    corners = np.asarray(corners_robot, dtype=float)
    corners = corners.reshape(-1, corners.shape[-1] if corners.ndim > 1 else 2)[:, :2]
    if len(corners) == 0:
        return np.full(len(points), -1, dtype=np.int64)
    return nearest_feature(points, corners)


def nearest_feature(points_world: np.ndarray, features_xy: np.ndarray) -> np.ndarray:
    """Global cell of every point: the row of the nearest feature vertex.

    Args:
        points_world: ``(N, 2)`` points, world frame, m.
        features_xy: ``(n, 2)`` feature vertices (or ``(n, 3)`` features; ``phi`` ignored),
            world frame, m.

    Returns:
        ``(N,)`` int64 rows of ``features_xy``; all ``-1`` when ``n == 0``. With fewer than
        32 features ties go to the lower row; above that the KD-tree picks one.
    """
    points = _as_points(points_world, "points_world")
    sites = np.asarray(features_xy, dtype=float)
    sites = sites.reshape(-1, sites.shape[-1] if sites.ndim > 1 else 2)[:, :2]
    if len(sites) == 0:
        return np.full(len(points), -1, dtype=np.int64)
    if len(points) == 0:
        return np.empty(0, dtype=np.int64)
    if len(sites) <= _BRUTE_FORCE_SITES:
        return _nearest_brute(points, sites).astype(np.int64)
    _, rows = cKDTree(sites).query(points)
    return rows.astype(np.int64)


class _FeatureIndex:
    """The features of one map state: poses ``(n, 3)``, ids, and (built when first needed)
    a KD-tree over the vertices and an id -> row table."""

    def __init__(self, features_world: np.ndarray, ids: np.ndarray) -> None:
        if not np.isfinite(features_world).all():
            raise ValueError("features_world: contains non-finite values")
        self.features = features_world
        self.xy = np.ascontiguousarray(features_world[:, :2])
        self.ids = ids
        if len(np.unique(ids)) != len(ids):
            raise ValueError("ids: feature ids must be unique")
        self._row_of: dict[int, int] | None = None
        self._tree: cKDTree | None = None

    @property
    def row_of(self) -> dict[int, int]:
        if self._row_of is None:
            self._row_of = {fid: row for row, fid in enumerate(self.ids.tolist())}
        return self._row_of

    def row(self, fid: int) -> int:
        if self._row_of is not None:
            row = self._row_of.get(int(fid))
        else:
            hits = (self.ids == int(fid)).nonzero()[0]
            row = int(hits[0]) if len(hits) else None
        if row is None:
            raise ValueError(f"feature {fid} is not among the ids given")
        return row

    def nearest_rows(self, points_world: np.ndarray) -> np.ndarray:
        if len(points_world) == 0:
            return np.empty(0, dtype=np.int64)
        if len(self.ids) <= _BRUTE_FORCE_SITES:
            return _nearest_brute(points_world, self.xy)
        if self._tree is None:
            self._tree = cKDTree(self.xy)
        return self._tree.query(points_world)[1]

    def in_cell(self, row: int, points_feature: np.ndarray, reach: float) -> np.ndarray:
        """``(N,)`` bool: which points, given in feature ``row``'s frame and all within
        ``reach`` (m) of its vertex, lie in that feature's cell (ties count as inside).

        Only vertices nearer than ``2 * reach`` can claim such a point (triangle
        inequality). For a rival vertex ``r`` (in the same frame) the point ``p`` is on the
        own side of the bisector iff ``2 p·r <= |r|²``: one small matrix product, no
        transform of the points and no query of the whole map.
        """
        x0, y0, phi = self.features[row].tolist()
        dx = self.xy[:, 0] - x0
        dy = self.xy[:, 1] - y0
        d2 = dx * dx + dy * dy
        d2[row] = np.inf
        near = (d2 < 4.0 * reach * reach).nonzero()[0]
        if len(near) == 0:
            return np.ones(len(points_feature), dtype=bool)
        c, s = math.cos(phi), math.sin(phi)
        dx, dy = dx[near], dy[near]
        rivals_feature = np.empty((2, len(near)))       # columns R^T r
        rivals_feature[0] = c * dx + s * dy
        rivals_feature[1] = c * dy - s * dx
        score = points_feature @ rivals_feature
        score *= 2.0
        score -= d2[near]
        return score.max(axis=1) <= 0.0

    def rows_within(self, xy: np.ndarray, radius: float) -> np.ndarray:
        d2 = ((self.xy - xy) ** 2).sum(axis=1)
        return (d2 <= radius * radius).nonzero()[0]


def _features_and_ids(features_world: np.ndarray,
                      ids: Iterable[int]) -> tuple[np.ndarray, np.ndarray]:
    features = features_world
    if not (isinstance(features, np.ndarray) and features.dtype == np.float64
            and features.ndim == 2 and features.shape[1] == 3):
        features = np.asarray(features_world, dtype=float).reshape(-1, 3)
    id_array = ids
    if not (isinstance(id_array, np.ndarray) and id_array.dtype == np.int64
            and id_array.ndim == 1):
        id_array = np.asarray(list(ids) if not isinstance(ids, np.ndarray) else ids,
                              dtype=np.int64).reshape(-1)
    if len(features) != len(id_array):
        raise ValueError(f"features_world has {len(features)} rows but ids has {len(id_array)}")
    return features, id_array


# ----------------------------------------------------------------------------------------
# Voxel grids


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """``(N,)`` int64 keys of the voxels holding ``(N, 2)`` points (grid index pairs packed
    as ``ix << 32 | iy``; unique while ``|ix|, |iy| < 2**31``)."""
    index = np.floor(points / voxel_size).astype(np.int64)
    return (index[:, 0] << 32) | (index[:, 1] & _LOW32)


class _VoxelGrid:
    """One local map: sorted voxel keys ``(V,)``, point sums ``(V, 2)`` and counts ``(V,)``."""

    __slots__ = ("keys", "sums", "counts")

    def __init__(self) -> None:
        self.keys = np.empty(0, dtype=np.int64)
        self.sums = np.empty((0, 2))
        self.counts = np.empty(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.keys)

    def means(self) -> np.ndarray:
        return self.sums / self.counts[:, None]

    def keep(self, mask: np.ndarray) -> None:
        self.keys = self.keys[mask]
        self.sums = self.sums[mask]
        self.counts = self.counts[mask]

    def accumulate(self, keys: np.ndarray, sums: np.ndarray, counts: np.ndarray,
                   cap: int | None) -> tuple[int, int]:
        """Add weighted points (``keys (K,)``, ``sums (K, 2)``, ``counts (K,)``).

        Returns ``(voxels opened, count dropped by the cap)``. Without a cap nothing is
        dropped; with one, the new voxels with the most points are opened first.
        """
        if len(keys) == 0:
            return 0, 0
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        first = np.empty(len(keys), dtype=bool)
        first[0] = True
        np.not_equal(keys[1:], keys[:-1], out=first[1:])
        starts = first.nonzero()[0]
        unique_keys = keys[starts]
        unique_sums = np.add.reduceat(sums[order], starts, axis=0)
        unique_counts = np.add.reduceat(counts[order], starts)

        size = len(self.keys)
        pos = np.searchsorted(self.keys, unique_keys)
        if size:
            found = self.keys[np.minimum(pos, size - 1)] == unique_keys
            hit = pos[found]
            # keys are unique, so plain fancy-index addition is safe (no np.add.at needed)
            self.sums[hit] += unique_sums[found]
            self.counts[hit] += unique_counts[found]
            new = (~found).nonzero()[0]
        else:
            new = np.arange(len(unique_keys))
        dropped = 0
        if cap is not None and size + len(new) > cap:
            room = max(cap - size, 0)
            ranked = new[np.argsort(-unique_counts[new], kind="stable")]
            kept = np.sort(ranked[:room])
            dropped = int(unique_counts[new].sum() - unique_counts[kept].sum())
            new = kept
        if len(new) == 0:
            return 0, dropped
        if size == 0:
            self.keys, self.sums, self.counts = (unique_keys[new], unique_sums[new],
                                                 unique_counts[new])
            return len(new), dropped
        # merge two sorted key lists: the k-th new key lands at its insertion point + k
        total = size + len(new)
        slots = pos[new] + np.arange(len(new))
        old = np.ones(total, dtype=bool)
        old[slots] = False
        keys_out = np.empty(total, dtype=np.int64)
        sums_out = np.empty((total, 2))
        counts_out = np.empty(total, dtype=np.int64)
        keys_out[slots], keys_out[old] = unique_keys[new], self.keys
        sums_out[slots], sums_out[old] = unique_sums[new], self.sums
        counts_out[slots], counts_out[old] = unique_counts[new], self.counts
        self.keys, self.sums, self.counts = keys_out, sums_out, counts_out
        return len(new), dropped

    def subtract(self, keys: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Take the ``(K, 2)`` points out of their voxels ``keys (K,)``; a voxel left with
        no count goes. Returns ``(K,)`` bool, the points taken: not those whose voxel is
        not here, nor those beyond their voxel's count (a transfer merged it away)."""
        taken = np.zeros(len(keys), dtype=bool)
        if len(keys) == 0 or len(self.keys) == 0:
            return taken
        unique_keys, inverse = np.unique(keys, return_inverse=True)
        pos = np.minimum(np.searchsorted(self.keys, unique_keys), len(self.keys) - 1)
        found = self.keys[pos] == unique_keys
        available = np.where(found, self.counts[pos], 0)
        order = np.argsort(inverse, kind="stable")
        group_start = np.searchsorted(inverse[order], np.arange(len(unique_keys)))
        rank = np.empty(len(keys), dtype=np.int64)
        rank[order] = np.arange(len(keys)) - group_start[inverse[order]]
        taken = rank < available[inverse]
        wanted = np.bincount(inverse[taken], minlength=len(unique_keys))
        sums = np.zeros((len(unique_keys), 2))
        np.add.at(sums, inverse[taken], points[taken])
        touched = found & (wanted > 0)
        hit = pos[touched]
        self.sums[hit] -= sums[touched]
        self.counts[hit] -= wanted[touched]
        if (self.counts[hit] <= 0).any():
            self.keep(self.counts > 0)
        return taken

    @property
    def nbytes(self) -> int:
        return self.keys.nbytes + self.sums.nbytes + self.counts.nbytes


# ----------------------------------------------------------------------------------------
# Local maps


class LocalMaps:
    """The local dense maps of all features, each in its feature's frame (docs/method.md step 9).

    Feature poses are never stored here: every call that needs them takes the current map
    estimate ``features_world (n, 3)`` (world frame, m, rad) with the feature ``ids (n,)``,
    so EKF corrections need no call at all. Within one step the pipeline passes the same
    arrays to several calls; the KD-tree over them is built once and reused.
    """

    def __init__(self, config: LocalMapConfig | None = None) -> None:
        self.config = config if config is not None else LocalMapConfig()
        self._grids: dict[int, _VoxelGrid] = {}
        self._stats = dict.fromkeys(STATS_KEYS, 0)
        self._cache: _FeatureIndex | None = None
        # integrate(keep_as=(step, id)): -> (feature id, (N, 2) float32 points in its frame)
        self._kept: dict[tuple[int, int], tuple[int, np.ndarray]] = {}
        # an upper bound of the distance of any stored voxel mean from its feature's vertex
        self._reach = 0.0

    # -- feature index ------------------------------------------------------------------

    def _index(self, features_world: np.ndarray, ids: Iterable[int]) -> _FeatureIndex:
        features, id_array = _features_and_ids(features_world, ids)
        cached = self._cache
        if (cached is not None and cached.features.shape == features.shape
                and (cached.ids == id_array).all() and (cached.features == features).all()):
            return cached
        self._cache = _FeatureIndex(features.copy(), id_array.copy())
        return self._cache

    def _grid(self, fid: int) -> _VoxelGrid:
        grid = self._grids.get(int(fid))
        if grid is None:
            grid = self._grids[int(fid)] = _VoxelGrid()
        return grid

    # -- growing ------------------------------------------------------------------------

    def add_feature(self, fid: int) -> None:
        """Give feature ``fid`` an empty local map (no-op if it has one)."""
        self._grid(fid)

    def cell_mask(self, fid: int, points_world: np.ndarray, features_world: np.ndarray,
                  ids: Iterable[int]) -> np.ndarray:
        """``(N,)`` bool: which of the ``(N, 2)`` world points lie in feature ``fid``'s
        global cell ``VP_fid`` of the map ``features_world (n, 3)`` / ``ids (n,)``."""
        index = self._index(features_world, ids)
        row = index.row(fid)
        points = _as_points(points_world, "points_world")
        return index.nearest_rows(points) == row

    def integrate(self, fid: int, points_feature: np.ndarray, features_world: np.ndarray,
                  ids: Iterable[int], keep_as: tuple[int, int] | None = None) -> int:
        """Add observed points to feature ``fid``'s local map (docs/method.md step 9).

        Args:
            fid: the feature the points were observed around (it must be among ``ids``).
            points_feature: ``(N, 2)`` points in ``fid``'s frame ``F_fid`` (m), e.g. the
                scan part ``o'_j`` of the observed corner it was matched with.
            features_world: ``(n, 3)`` current map features ``(x, y, phi)``, world frame.
            ids: ``(n,)`` their ids.
            keep_as: a key ``(step, association id)`` under which the points added are kept, so that
                :meth:`take_out` can remove them again (an association retracted later).

        Returns:
            The number of points added. Points outside ``VP_fid`` (judged with ``fid``'s
            pose in ``features_world``), farther than ``max_point_distance`` from the
            vertex, or beyond the voxel cap are dropped and counted in :attr:`stats`.
        """
        index = self._index(features_world, ids)
        row = index.row(fid)
        points = _as_points(points_feature, "points_feature")
        grid = self._grid(fid)
        if len(points) == 0:
            return 0
        distance2 = (points * points).sum(axis=1)
        limit = self.config.max_point_distance
        if limit > 0:
            near = distance2 <= limit * limit
            if not near.all():
                self._stats["dropped_far"] += int(len(points) - near.sum())
                points, distance2 = points[near], distance2[near]
                if len(points) == 0:
                    return 0
        reach = float(np.sqrt(distance2.max()))
        inside = index.in_cell(row, points, reach)
        self._stats["dropped_outside_cell"] += int(len(points) - inside.sum())
        points = points[inside]
        if len(points) == 0:
            return 0
        if keep_as is not None:
            self._kept[(int(keep_as[0]), int(keep_as[1]))] = (int(fid), points.astype(np.float32))
        _, capped = grid.accumulate(voxel_keys(points, self.config.voxel_size), points,
                                    np.ones(len(points), dtype=np.int64),
                                    self.config.max_voxels_per_cell)
        self._reach = max(self._reach, reach)
        added = len(points) - capped
        self._stats["dropped_capped"] += capped
        self._stats["integrated"] += added
        return added

    def kept_points(self) -> int:
        """How many points :meth:`integrate` keeps for a later :meth:`take_out`."""
        return sum(len(points) for _, points in self._kept.values())

    def forget_kept(self) -> None:
        """Drop every point kept for :meth:`take_out` (when no retraction can follow)."""
        self._kept.clear()

    def take_out(self, keep_as: tuple[int, int], features_world: np.ndarray,
                 ids: Iterable[int]) -> tuple[int, int]:
        """Remove the points an :meth:`integrate` call kept as ``keep_as`` added, from the
        map that holds them now (their feature's, or the one a transfer moved them to,
        found through the map ``features_world (n, 3)`` / ``ids (n,)``, world frame).

        Returns ``(points removed, points not found)``; a transfer that merged a point's
        voxel into another leaves it unfound. Unknown keys give ``(0, 0)``.
        """
        kept = self._kept.pop((int(keep_as[0]), int(keep_as[1])), None)
        if kept is None:
            return 0, 0
        fid, points = kept[0], kept[1].astype(float)
        size = self.config.voxel_size
        left = np.ones(len(points), dtype=bool)
        grid = self._grids.get(fid)
        if grid is not None:
            left = ~grid.subtract(voxel_keys(points, size), points)
        index = self._index(features_world, ids)
        if left.any() and fid in index.row_of:
            # moved by a transfer: now in the map of the feature whose cell holds them
            world = transform_points(index.features[index.row(fid)], points[left])
            rows = index.nearest_rows(world)
            still = np.ones(len(world), dtype=bool)
            for row in np.unique(rows).tolist():
                other = int(index.ids[row])
                if other == fid or other not in self._grids:
                    continue
                mine = rows == row
                local = inverse_transform_points(index.features[row], world[mine])
                still[mine] = ~self._grids[other].subtract(voxel_keys(local, size), local)
            left[left] = still
        removed = int(len(points) - left.sum())
        self._stats["retracted"] += removed
        self._stats["retracted_not_found"] += len(points) - removed
        return removed, len(points) - removed

    # -- moving points between maps -----------------------------------------------------

    def _deliver(self, index: _FeatureIndex, target_rows: np.ndarray, means_world: np.ndarray,
                 counts: np.ndarray) -> int:
        """Merge voxel means (world frame) of the given counts into the maps of the target
        rows, re-expressed in each target's frame. Returns the number of merged voxels."""
        merged = 0
        order = np.argsort(target_rows, kind="stable")
        target_rows, means_world, counts = target_rows[order], means_world[order], counts[order]
        starts = np.flatnonzero(np.concatenate(([True], target_rows[1:] != target_rows[:-1])))
        ends = np.append(starts[1:], len(target_rows))
        for start, end in zip(starts.tolist(), ends.tolist(), strict=True):
            row = int(target_rows[start])
            local = inverse_transform_points(index.features[row], means_world[start:end])
            self._reach = max(self._reach, float(np.sqrt((local * local).sum(axis=1).max())))
            weight = counts[start:end]
            opened, _ = self._grid(int(index.ids[row])).accumulate(
                voxel_keys(local, self.config.voxel_size), local * weight[:, None], weight,
                None)
            merged += (end - start) - opened
        self._stats["transferred_voxels"] += len(target_rows)
        self._stats["transferred_count"] += int(counts.sum())
        self._stats["merged_voxels"] += merged
        return merged

    def _move_out(self, index: _FeatureIndex, fids: list[int],
                  only_to_row: int | None = None) -> tuple[int, int, int]:
        """Move the voxels of the maps ``fids`` whose means lie in another feature's cell.

        With ``only_to_row`` only voxels now in that feature's cell move (a new feature:
        elsewhere nothing changed). Returns ``(moved voxels, moved count, merged voxels)``.
        """
        # per map, a cheap test in its own frame finds the voxels that may leave; only
        # those are brought to the world frame and looked up in the whole map
        leaving = []
        for fid in fids:
            grid = self._grids.get(fid)
            if grid is None or len(grid) == 0:
                continue
            row = index.row(fid)
            means = grid.means()
            if only_to_row is not None:
                x0, y0, phi = index.features[row].tolist()
                dx, dy = index.xy[only_to_row, 0] - x0, index.xy[only_to_row, 1] - y0
                c, s = math.cos(phi), math.sin(phi)
                rx, ry = c * dx + s * dy, c * dy - s * dx      # the new vertex in this frame
                out = 2.0 * (means[:, 0] * rx + means[:, 1] * ry) > rx * rx + ry * ry
            else:
                reach = float(np.sqrt((means * means).sum(axis=1).max()))
                out = ~index.in_cell(row, means, reach)
            if out.any():
                leaving.append((fid, row, out.nonzero()[0], means))
        if not leaving:
            return 0, 0, 0
        world = np.concatenate([transform_points(index.features[row], means[slots])
                                for _, row, slots, means in leaving])
        own_rows = np.concatenate([np.full(len(slots), row) for _, row, slots, _ in leaving])
        counts = np.concatenate([self._grids[fid].counts[slots] for fid, _, slots, _ in leaving])
        labels = index.nearest_rows(world)
        # a voxel nearer to a third feature than to the new one is stale, not the new
        # feature's business: it stays until the next full repartition
        moving = labels == only_to_row if only_to_row is not None else labels != own_rows
        if not moving.any():
            return 0, 0, 0
        start = 0
        for fid, _, slots, _ in leaving:
            gone = slots[moving[start:start + len(slots)]]
            start += len(slots)
            if len(gone):
                stay = np.ones(len(self._grids[fid]), dtype=bool)
                stay[gone] = False
                self._grids[fid].keep(stay)
        moved_counts = counts[moving]
        merged = self._deliver(index, labels[moving], world[moving], moved_counts)
        return int(moving.sum()), int(moved_counts.sum()), merged

    def transfer_to_new(self, new_fid: int, features_world: np.ndarray, ids: Iterable[int],
                        radius: float | None = None) -> int:
        """Re-partition after feature ``new_fid`` was added (docs/method.md step 9).

        The voxels of the maps of the features within ``radius`` (m) of the new vertex
        that now lie in ``VP_new`` move to ``new_fid``'s map, re-expressed in its frame; a
        voxel mean of count ``c`` moves as a point of weight ``c``. A feature ``j`` can only
        give a point ``p`` if ``|f_j - f_new| < 2 |p - f_j|``, so twice the largest distance
        of a stored point from its feature (:meth:`reach`) suffices; that is the default.
        Returns the voxels moved.
        """
        if radius is None:
            radius = 2.0 * self._reach * (1.0 + 1e-9)
        index = self._index(features_world, ids)
        new_row = index.row(new_fid)
        self.add_feature(new_fid)
        rows = index.rows_within(index.features[new_row, :2], float(radius))
        neighbours = [int(index.ids[r]) for r in rows.tolist() if r != new_row]
        moved, _, _ = self._move_out(index, neighbours, only_to_row=new_row)
        return moved

    def repartition(self, features_world: np.ndarray, ids: Iterable[int]) -> RepartitionStats:
        """Move every voxel to the map of the feature whose cell holds its mean.

        Every local map must belong to a feature among ``ids`` (remove features with
        :meth:`remove_feature`). Total count is conserved; the voxel total drops by the
        number of merges, which the result reports.
        """
        index = self._index(features_world, ids)
        missing = [fid for fid in self._grids if fid not in index.row_of]
        if missing:
            raise ValueError(f"local maps of features {sorted(missing)[:10]} have no feature in "
                             "features_world (call remove_feature first)")
        moved, moved_count, merged = self._move_out(index, list(self._grids))
        self._stats["repartitions"] += 1
        return RepartitionStats(moved, moved_count, merged, len(index.ids))

    def remove_feature(self, fid: int, features_world: np.ndarray, ids: Iterable[int],
                       feature_world: np.ndarray | None = None) -> int:
        """Delete feature ``fid``'s map; its voxels go to the features whose cells now hold
        them. Merging two features is removing one.

        Args:
            fid: the feature removed.
            features_world: ``(n, 3)`` the map's features (world frame); may still list
                ``fid``, which is then left out of the receivers and gives its pose.
            ids: ``(n,)`` their ids.
            feature_world: ``(3,)`` ``fid``'s last pose, needed when ``features_world``
                no longer lists it.

        Returns:
            The voxels moved. If no other feature remains, the points are lost and their
            count is added to ``stats["dropped_on_remove"]``.
        """
        features, id_array = _features_and_ids(features_world, ids)
        own_rows = np.flatnonzero(id_array == int(fid))
        if len(own_rows):
            own = features[own_rows[0]]
        elif feature_world is not None:
            own = np.asarray(feature_world, dtype=float).reshape(3)
        else:
            raise ValueError(f"remove_feature: feature {fid}'s pose is needed: list it in "
                             "features_world/ids or pass feature_world")
        grid = self._grids.pop(int(fid), None)
        self._stats["removed_features"] += 1
        if grid is None or len(grid) == 0:
            return 0
        keep = id_array != int(fid)
        if not keep.any():
            self._stats["dropped_on_remove"] += int(grid.counts.sum())
            return 0
        index = self._index(features[keep], id_array[keep])
        world = transform_points(own, grid.means())
        self._deliver(index, index.nearest_rows(world), world, grid.counts)
        return len(grid)

    def absorb(self, other: LocalMaps | None, merged: Mapping[int, int]) -> None:
        """Take every local map of ``other`` (a closed local map's, same configuration),
        then fold the map of each duplicate ``merged[dup] = survivor`` into the survivor's.

        Map joining: a duplicate is the same corner as its survivor, so both maps are in
        one feature frame and their voxels add directly (the counters add too).
        """
        if other is not None:
            for fid, grid in other._grids.items():
                self._grid(fid).accumulate(grid.keys, grid.sums, grid.counts, None)
            for key in STATS_KEYS:
                self._stats[key] += other._stats[key]
            self._reach = max(self._reach, other._reach)
        for dup, survivor in merged.items():
            if int(dup) == int(survivor):
                continue
            grid = self._grids.pop(int(dup), None)
            if grid is not None:
                self._grid(int(survivor)).accumulate(grid.keys, grid.sums, grid.counts, None)
            # points kept for a later take_out now lie in the survivor's map (same frame)
            for key, (fid, points) in list(self._kept.items()):
                if fid == int(dup):
                    self._kept[key] = (int(survivor), points)
        self._cache = None

    # -- reading ------------------------------------------------------------------------

    def points(self, fid: int) -> np.ndarray:
        """``(V, 2)`` voxel means of ``fid``'s map in its frame ``F_fid``, m."""
        grid = self._grids.get(int(fid))
        return grid.means() if grid is not None else np.empty((0, 2))

    def counts(self, fid: int) -> np.ndarray:
        """``(V,)`` int64 point counts of ``fid``'s voxels (same order as :meth:`points`)."""
        grid = self._grids.get(int(fid))
        return grid.counts.copy() if grid is not None else np.empty(0, dtype=np.int64)

    def world_points(self, fid: int, feature_world: np.ndarray) -> np.ndarray:
        """``(V, 2)`` voxel means of ``fid``'s map in the world frame, given its pose ``(3,)``."""
        return transform_points(np.asarray(feature_world, dtype=float), self.points(fid))

    def all_world_points(self, features_world: np.ndarray,
                         ids: Iterable[int]) -> tuple[np.ndarray, np.ndarray]:
        """Every voxel mean of the features ``ids`` in the world frame: ``(N, 2)`` points
        and ``(N,)`` the id of the map each belongs to."""
        features, id_array = _features_and_ids(features_world, ids)
        chunks = [self.world_points(int(fid), f) for f, fid in zip(features, id_array, strict=True)]
        owners = [np.full(len(c), int(fid), dtype=np.int64) for c, fid in zip(chunks, id_array,
                                                                              strict=True)]
        if not chunks:
            return np.empty((0, 2)), np.empty(0, dtype=np.int64)
        return np.concatenate(chunks), np.concatenate(owners)

    def reach(self) -> float:
        """An upper bound (m) of the distance of any stored voxel mean from its feature's
        vertex (it never shrinks; 0 for empty maps)."""
        return self._reach

    def ids(self) -> list[int]:
        """Ids of the features that have a local map, ascending."""
        return sorted(self._grids)

    def __contains__(self, fid: object) -> bool:
        return fid in self._grids

    def total_points(self) -> int:
        """Number of voxels over all maps."""
        return sum(len(g) for g in self._grids.values())

    def total_count(self) -> int:
        """Sum of the voxel counts over all maps (conserved by every re-partition)."""
        return int(sum(int(g.counts.sum()) for g in self._grids.values()))

    def memory_bytes(self) -> int:
        """Bytes held by the voxel arrays of all maps."""
        return sum(g.nbytes for g in self._grids.values())

    @property
    def stats(self) -> dict[str, int]:
        """Counters since creation (see ``STATS_KEYS``): points integrated and dropped
        (outside the cell, too far, capped), voxels transferred and merged."""
        return dict(self._stats)

    # -- saving -------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The maps as plain arrays (for ``np.savez``): ``ids (n,)``, ``offsets (n+1,)``,
        ``keys (V,)``, ``sums (V, 2)``, ``counts (V,)``, ``stats (len(STATS_KEYS),)``,
        ``reach ()``."""
        ids = self.ids()
        grids = [self._grids[fid] for fid in ids]
        sizes = [len(g) for g in grids]
        return {
            "ids": np.asarray(ids, dtype=np.int64),
            "offsets": np.r_[0, np.cumsum(sizes, dtype=np.int64)].astype(np.int64),
            "keys": np.concatenate([g.keys for g in grids] or [np.empty(0, np.int64)]),
            "sums": np.concatenate([g.sums for g in grids] or [np.empty((0, 2))]),
            "counts": np.concatenate([g.counts for g in grids] or [np.empty(0, np.int64)]),
            "stats": np.array([self._stats[k] for k in STATS_KEYS], dtype=np.int64),
            "reach": np.array(self._reach),
            **self._kept_state(),
        }

    def _kept_state(self) -> dict[str, np.ndarray]:
        """The points kept for :meth:`take_out`: ``kept_keys (K, 2)``, ``kept_fids (K,)``,
        ``kept_offsets (K+1,)``, ``kept_points (P, 2)`` float32."""
        keys = list(self._kept)
        chunks = [self._kept[k][1] for k in keys]
        return {
            "kept_keys": np.array(keys, dtype=np.int64).reshape(-1, 2),
            "kept_fids": np.array([self._kept[k][0] for k in keys], dtype=np.int64),
            "kept_offsets": np.r_[0, np.cumsum([len(c) for c in chunks], dtype=np.int64)
                                  ].astype(np.int64),
            "kept_points": np.concatenate(chunks or [np.empty((0, 2), np.float32)]
                                          ).astype(np.float32),
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, np.ndarray],
                        config: LocalMapConfig | None = None) -> LocalMaps:
        """Rebuild maps saved by :meth:`state_dict` (``config`` must be the one they used)."""
        try:
            ids = np.asarray(state["ids"], dtype=np.int64)
            offsets = np.asarray(state["offsets"], dtype=np.int64)
            keys = np.asarray(state["keys"], dtype=np.int64)
            sums = np.asarray(state["sums"], dtype=float).reshape(-1, 2)
            counts = np.asarray(state["counts"], dtype=np.int64)
            stats = np.asarray(state["stats"], dtype=np.int64)
        except KeyError as error:
            raise StateFormatError(f"local maps: missing array {error}") from None
        total = len(keys)
        if (len(offsets) != len(ids) + 1 or offsets[0] != 0 or offsets[-1] != total
                or np.any(np.diff(offsets) < 0) or len(sums) != total or len(counts) != total
                or len(stats) > len(STATS_KEYS)):
            raise StateFormatError("local maps: inconsistent array sizes in the saved state")
        if total and counts.min() < 1:
            raise StateFormatError("local maps: voxel counts must be positive")
        maps = cls(config)
        for k, fid in enumerate(ids.tolist()):
            grid = maps._grid(fid)
            part = slice(offsets[k], offsets[k + 1])
            grid.keys, grid.sums, grid.counts = keys[part].copy(), sums[part].copy(), counts[
                part].copy()
            if np.any(np.diff(grid.keys) <= 0):
                raise StateFormatError(f"local maps: voxel keys of feature {fid} not sorted")
        # a state saved before newer counters existed has fewer: they start at zero
        stats = np.r_[stats, np.zeros(len(STATS_KEYS) - len(stats), dtype=np.int64)]
        maps._stats = dict(zip(STATS_KEYS, (int(v) for v in stats), strict=True))
        if "kept_keys" in state:
            kept_keys = np.asarray(state["kept_keys"], dtype=np.int64).reshape(-1, 2)
            kept_fids = np.asarray(state["kept_fids"], dtype=np.int64)
            kept_offsets = np.asarray(state["kept_offsets"], dtype=np.int64)
            kept_points = np.asarray(state["kept_points"], dtype=np.float32).reshape(-1, 2)
            if (len(kept_fids) != len(kept_keys) or len(kept_offsets) != len(kept_keys) + 1
                    or kept_offsets[-1] != len(kept_points)):
                raise StateFormatError("local maps: inconsistent kept points in the saved state")
            for k, key in enumerate(kept_keys.tolist()):
                maps._kept[(key[0], key[1])] = (
                    int(kept_fids[k]), kept_points[kept_offsets[k]:kept_offsets[k + 1]].copy())
        if "reach" in state:
            maps._reach = float(state["reach"])
        elif total:
            means = sums / counts[:, None]
            maps._reach = float(np.sqrt((means * means).sum(axis=1).max()))
        return maps


# ----------------------------------------------------------------------------------------
# Polygons (exports and plots only)


def _clip(polygon: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """The part of a convex polygon ``(K, 2)`` where ``p · normal <= offset``."""
    side = polygon @ normal - offset
    inside = side <= 0.0
    if inside.all():
        return polygon
    if not inside.any():
        return np.empty((0, 2))
    out = []
    k = len(polygon)
    for i in range(k):
        j = (i + 1) % k
        if inside[i]:
            out.append(polygon[i])
        if inside[i] != inside[j]:
            t = side[i] / (side[i] - side[j])
            out.append(polygon[i] + t * (polygon[j] - polygon[i]))
    result = np.array(out)
    # drop consecutive duplicates that a vertex lying on the line produces
    keep = np.r_[True, np.any(np.abs(np.diff(result, axis=0)) > 1e-12, axis=1)]
    result = result[keep]
    if len(result) > 1 and np.all(np.abs(result[0] - result[-1]) <= 1e-12):
        result = result[:-1]
    return result if len(result) >= 3 else np.empty((0, 2))


def cell_polygons(features_xy: np.ndarray, bounds: tuple[float, float, float, float]
                  ) -> list[np.ndarray]:
    """The Voronoi cells of the feature vertices, clipped to a box, as polygons.

    Each cell is the box cut by the bisector half-planes of the nearby vertices (exact;
    works for any n, collinear or coincident vertices). Coincident vertices: the first row
    gets the cell, the others an empty polygon.

    Args:
        features_xy: ``(n, 2)`` vertices (or ``(n, 3)`` features), world frame, m.
        bounds: ``(xmin, ymin, xmax, ymax)`` of the box, m.

    Returns:
        One counter-clockwise ``(K, 2)`` vertex array per feature (``(0, 2)`` when its cell
        misses the box), in the row order of ``features_xy``.
    """
    sites = np.asarray(features_xy, dtype=float)
    sites = sites.reshape(-1, sites.shape[-1] if sites.ndim > 1 else 2)[:, :2]
    xmin, ymin, xmax, ymax = (float(b) for b in bounds)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"bounds: expected xmin < xmax and ymin < ymax, got {bounds}")
    box = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
    n = len(sites)
    if n == 0:
        return []
    tree = cKDTree(sites)
    cells = []
    for i in range(n):
        site = sites[i]
        polygon = box
        k = min(n, 16)
        done = 0
        finished = False
        while not finished:
            dist, rows = tree.query(site, k=k)
            dist, rows = np.atleast_1d(dist), np.atleast_1d(rows)
            for d, j in zip(dist[done:].tolist(), rows[done:].tolist(), strict=True):
                if j == i:
                    continue
                reach = np.sqrt(((polygon - site) ** 2).sum(axis=1).max()) if len(polygon) else 0.0
                if len(polygon) == 0 or d > 2.0 * reach:
                    finished = True
                    break
                if d == 0.0:
                    if j < i:
                        polygon = np.empty((0, 2))
                        finished = True
                        break
                    continue
                normal = sites[j] - site
                polygon = _clip(polygon, normal, float(normal @ (0.5 * (site + sites[j]))))
            else:
                if k >= n:
                    finished = True
                else:
                    done = k
                    k = min(n, 2 * k)
        cells.append(polygon)
    return cells
