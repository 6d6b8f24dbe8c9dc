"""Map files of a run (DESIGN section 5) and the readers ``vorslam plot`` uses.

* ``local_maps.npz``: one ``(N, 2)`` float64 array per feature, key ``f<id>``, points in
  that feature's frame (m); ``(0, 2)`` for a feature without points.
* ``cells.geojson``: the Voronoi cells of the final features clipped to the map extent
  (a FeatureCollection of Polygons; properties ``id``, ``x``, ``y``, ``phi``, ``points``
  = voxels of the feature's local map, ``count`` = laser points they average).
* ``map.pgm`` + ``map.yaml``: an occupancy grid in the ROS ``map_server`` format (P5
  binary PGM, first row = max y; 0 = occupied, 254 = free, 205 = unknown).

Readers of the other run files (``features.csv``, ``trajectory.tum``) and of a simulation
directory (``groundtruth.tum``, ``corners.csv``) are here too, so plots need no parsing.
Malformed files raise :class:`~vorslam.errors.LogFormatError` naming file and line.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.geometry import quaternion_to_yaw, transform_points, wrap_angle
from vorslam.voronoi import LocalMaps, cell_polygons

PGM_OCCUPIED = 0
PGM_FREE = 254
PGM_UNKNOWN = 205
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196
_KEY = re.compile(r"^f(-?\d+)$")


def _replace_atomically(path: Path, write) -> None:
    """Write through a temporary file beside ``path`` and rename it into place, so a reader
    never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as handle:
            write(handle)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# ----------------------------------------------------------------------------------------
# local_maps.npz


def write_local_maps_npz(path: str | Path, local_maps: LocalMaps | None,
                         feature_ids: Iterable[int] | None = None) -> None:
    """Write ``local_maps.npz``: key ``f<id>`` -> ``(N, 2)`` voxel means in feature ``id``'s
    frame (m).

    Args:
        path: the file to write (written as given; no ``.npz`` is appended).
        local_maps: the maps, or None for a method without local maps.
        feature_ids: the features to write (the final map); a feature without a local
            map gets a ``(0, 2)`` array. Default: every feature that has a local map.
    """
    if feature_ids is None:
        feature_ids = local_maps.ids() if local_maps is not None else []
    arrays = {}
    for fid in sorted(int(f) for f in feature_ids):
        points = local_maps.points(fid) if local_maps is not None else np.empty((0, 2))
        arrays[f"f{fid}"] = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    _replace_atomically(Path(path), lambda handle: np.savez_compressed(handle, **arrays))


def read_local_maps_npz(path: str | Path) -> dict[int, np.ndarray]:
    """Read ``local_maps.npz``: feature id -> ``(N, 2)`` points in that feature's frame."""
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise LogFormatError(str(path), 0, f"not a readable .npz file: {error}") from error
    maps: dict[int, np.ndarray] = {}
    with archive:
        for key in archive.files:
            match = _KEY.match(key)
            if not match:
                raise LogFormatError(str(path), 0, f"key {key!r} is not of the form f<id>")
            array = archive[key]
            if array.ndim != 2 or array.shape[1] != 2 or not np.issubdtype(array.dtype,
                                                                              np.floating):
                raise LogFormatError(str(path), 0, f"{key}: expected an (N, 2) float array, "
                                                   f"got {array.dtype} {array.shape}")
            maps[int(match.group(1))] = array.astype(np.float64)
    return maps


# ----------------------------------------------------------------------------------------
# cells.geojson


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


def cells_feature_collection(features_world: np.ndarray, ids: Iterable[int],
                             bounds: tuple[float, float, float, float],
                             local_maps: LocalMaps | None = None) -> dict:
    """The Voronoi cells of the features ``(n, 3)`` clipped to ``bounds`` as a GeoJSON
    FeatureCollection (a cell that misses the box has geometry ``null``)."""
    features = np.asarray(features_world, dtype=float).reshape(-1, 3)
    id_list = [int(i) for i in ids]
    if len(id_list) != len(features):
        raise ValueError(f"features_world has {len(features)} rows but ids has {len(id_list)}")
    cells = cell_polygons(features[:, :2], bounds)
    items = []
    for fid, feature, cell in zip(id_list, features, cells, strict=True):
        if len(cell) >= 3:
            ring = [[float(x), float(y)] for x, y in cell] + [[float(cell[0, 0]),
                                                              float(cell[0, 1])]]
            geometry: dict | None = {"type": "Polygon", "coordinates": [ring]}
        else:
            geometry = None
        counts = local_maps.counts(fid) if local_maps is not None else np.empty(0)
        items.append({
            "type": "Feature",
            "geometry": geometry,
            "properties": {
                "id": fid, "x": float(feature[0]), "y": float(feature[1]),
                "phi": float(wrap_angle(feature[2])),
                "points": int(len(counts)), "count": int(counts.sum()),
            },
        })
    return {"type": "FeatureCollection", "bbox": [float(b) for b in bounds], "features": items}


def write_cells_geojson(path: str | Path, features_world: np.ndarray, ids: Iterable[int],
                        bounds: tuple[float, float, float, float],
                        local_maps: LocalMaps | None = None) -> None:
    """Write ``cells.geojson``: the Voronoi cells of the final features (``(n, 3)`` world
    frame, with their ``ids``) clipped to ``bounds = (xmin, ymin, xmax, ymax)`` (m), with
    the size of each feature's local map when ``local_maps`` is given."""
    document = cells_feature_collection(features_world, ids, bounds, local_maps)
    text = json.dumps(document, separators=(",", ":"))
    _replace_atomically(Path(path), lambda handle: handle.write(text.encode("utf-8")))


def read_cells_geojson(path: str | Path) -> dict[int, np.ndarray]:
    """Read ``cells.geojson``: feature id -> ``(K, 2)`` cell outline (world frame, m;
    ``(0, 2)`` for a null geometry)."""
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise LogFormatError(str(path), 0, f"cannot read: {error.strerror or error}") from error
    except json.JSONDecodeError as error:
        raise LogFormatError(str(path), error.lineno, f"not valid JSON: {error.msg}") from error
    if not isinstance(document, dict) or document.get("type") != "FeatureCollection":
        raise LogFormatError(str(path), 0, "expected a GeoJSON FeatureCollection")
    cells: dict[int, np.ndarray] = {}
    for k, item in enumerate(document.get("features", [])):
        try:
            fid = int(item["properties"]["id"])
            geometry = item.get("geometry")
            if geometry is None:
                cells[fid] = np.empty((0, 2))
                continue
            if geometry.get("type") != "Polygon":
                raise ValueError(f"geometry type {geometry.get('type')!r}, expected Polygon")
            ring = np.asarray(geometry["coordinates"][0], dtype=float)
            if ring.ndim != 2 or ring.shape[1] != 2:
                raise ValueError("polygon ring is not a list of [x, y]")
        except (KeyError, TypeError, ValueError, IndexError) as error:
            raise LogFormatError(str(path), 0, f"feature {k}: {error}") from error
        cells[fid] = ring[:-1] if len(ring) > 1 and np.array_equal(ring[0], ring[-1]) else ring
    return cells


# ----------------------------------------------------------------------------------------
# occupancy grid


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
        total = int(samples.sum())
        ray = np.repeat(np.arange(len(ends)), samples)
        first = np.cumsum(samples) - samples
        t = (np.arange(total) - np.repeat(first, samples)) * step
        unit = delta / np.maximum(length, 1e-12)[:, None]
        # Per axis (the same arithmetic as on (M, 2) arrays, without the copies).
        free_cells = np.empty((total, 2), dtype=np.int64)
        for axis in (0, 1):
            free_cells[:, axis] = np.floor((origin[axis] + t * unit[ray, axis])
                                           / self.resolution)
        end_cells = self._cells(ends[hit])
        origin_cell = self._cells(origin[None, :])[0]
        low, high = origin_cell.copy(), origin_cell.copy()
        for cells in (end_cells, free_cells):
            if len(cells):
                low = np.minimum(low, cells.min(axis=0))
                high = np.maximum(high, cells.max(axis=0))
        self._ensure(low, high)
        # Each touched cell once: marks in the scan's own box instead of sorting the
        # ~10⁵ ray samples (np.unique was most of a scan's cost).
        box_width = int(high[0] - low[0]) + 1
        box_cells = box_width * (int(high[1] - low[1]) + 1)
        hit_mark = np.zeros(box_cells, dtype=bool)
        hit_mark[(end_cells[:, 1] - low[1]) * box_width + (end_cells[:, 0] - low[0])] = True
        free_mark = np.zeros(box_cells, dtype=bool)
        free_mark[(free_cells[:, 1] - low[1]) * box_width + (free_cells[:, 0] - low[0])] = True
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
        # The crop plus its margin, copied once (the grid keeps growth room beyond it).
        height, width = self._log_odds.shape
        shape = (r1 - r0, c1 - c0)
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


def write_map_pgm_yaml(path_stem: str | Path, grid: np.ndarray | OccupancyGrid,
                       resolution: float | None = None,
                       origin: np.ndarray | None = None) -> tuple[Path, Path]:
    """Write ``<stem>.pgm`` (P5 binary) and ``<stem>.yaml`` for ROS ``map_server``.

    Args:
        path_stem: path without suffix, e.g. ``run/map``.
        grid: ``(H, W)`` uint8 image, row 0 = top = largest y (0 occupied, 254 free, 205
            unknown), or an :class:`OccupancyGrid` (then resolution and origin come with it).
        resolution: cell edge, m.
        origin: ``(x, y[, yaw])`` world position of the lower-left corner of the image.

    Returns:
        The two paths written.
    """
    if isinstance(grid, OccupancyGrid):
        resolution = grid.resolution if resolution is None else resolution
        origin = grid.origin if origin is None else origin
        grid = grid.image
    if resolution is None or origin is None:
        raise ValueError("write_map_pgm_yaml: resolution and origin are needed with an image")
    image = np.asarray(grid)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"grid: expected an (H, W) uint8 image, got {image.dtype} {image.shape}")
    stem = Path(path_stem)
    if stem.suffix in (".pgm", ".yaml"):
        stem = stem.with_suffix("")
    pgm, yaml = stem.with_name(stem.name + ".pgm"), stem.with_name(stem.name + ".yaml")
    height, width = image.shape
    header = f"P5\n# vorslam occupancy grid, {float(resolution)} m/cell\n{width} {height}\n255\n"
    _replace_atomically(pgm, lambda handle: handle.write(header.encode("ascii")
                                                         + np.ascontiguousarray(image).tobytes()))
    ox, oy = float(origin[0]), float(origin[1])
    text = (f"image: {pgm.name}\nresolution: {float(resolution)!r}\n"
            f"origin: [{ox!r}, {oy!r}, 0.0]\nnegate: 0\n"
            f"occupied_thresh: {OCCUPIED_THRESH}\nfree_thresh: {FREE_THRESH}\n")
    _replace_atomically(yaml, lambda handle: handle.write(text.encode("utf-8")))
    return pgm, yaml


def read_pgm(path: str | Path) -> np.ndarray:
    """Read a binary (P5, 8-bit) PGM image as an ``(H, W)`` uint8 array, row 0 = top."""
    path = Path(path)
    data = path.read_bytes()
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.find(b"\n", pos) + 1 or len(data)
            continue
        end = pos
        while end < len(data) and not data[end:end + 1].isspace():
            end += 1
        if end == pos:
            raise LogFormatError(str(path), 0, "truncated PGM header")
        tokens.append(data[pos:end])
        pos = end
    if tokens[0] != b"P5":
        raise LogFormatError(str(path), 1, f"expected a binary PGM (P5), got {tokens[0]!r}")
    try:
        width, height, maxval = (int(t) for t in tokens[1:])
    except ValueError:
        raise LogFormatError(str(path), 0, "bad PGM size or maximum value") from None
    if maxval != 255:
        raise LogFormatError(str(path), 0, f"expected an 8-bit PGM (max 255), got {maxval}")
    pixels = data[pos + 1:]
    if len(pixels) != width * height:
        raise LogFormatError(str(path), 0, f"expected {width * height} pixels, got {len(pixels)}")
    return np.frombuffer(pixels, dtype=np.uint8).reshape(height, width).copy()


def read_map_yaml(path: str | Path) -> dict:
    """Read a ``map_server`` YAML file (flat ``key: value`` lines) into a dict."""
    path = Path(path)
    values: dict = {}
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        key, sep, value = text.partition(":")
        if not sep:
            raise LogFormatError(str(path), number, f"expected key: value, got {line!r}")
        value = value.strip()
        if value.startswith("["):
            try:
                values[key.strip()] = [float(v) for v in value.strip("[]").split(",")]
            except ValueError:
                raise LogFormatError(str(path), number, f"bad list {value!r}") from None
            continue
        try:
            values[key.strip()] = float(value) if key.strip() != "image" else value
        except ValueError:
            values[key.strip()] = value
    return values


# ----------------------------------------------------------------------------------------
# features.csv, trajectory.tum, corners.csv


@dataclass(frozen=True)
class FeatureTable:
    """Features read from ``features.csv`` (or true corners from ``corners.csv``).

    Attributes:
        ids: ``(n,)`` int64 feature ids.
        features_world: ``(n, 3)`` ``(x, y, phi)``, world frame (m, rad).
        kinds: ``n`` strings ``concave`` / ``convex``.
        angles: ``(n,)`` opening angles, rad.
        sigmas: ``(n, 3)`` marginal standard deviations ``sx, sy, sphi`` (NaN if absent).
    """

    ids: np.ndarray
    features_world: np.ndarray
    kinds: list[str]
    angles: np.ndarray
    sigmas: np.ndarray


def _read_csv_rows(path: Path, required: tuple[str, ...]) -> list[tuple[int, dict[str, str]]]:
    try:
        handle = open(path, newline="", encoding="utf-8")  # noqa: SIM115 - closed below
    except OSError as error:
        raise LogFormatError(str(path), 0, f"cannot read: {error.strerror or error}") from error
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise LogFormatError(str(path), 1, "empty file: expected a header line")
        header = [h.strip() for h in header]
        missing = [c for c in required if c not in header]
        if missing:
            raise LogFormatError(str(path), 1, f"header lacks column(s) {', '.join(missing)}")
        rows = []
        for number, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) < len(header):
                raise LogFormatError(str(path), number,
                                     f"expected {len(header)} fields, got {len(row)}")
            rows.append((number, dict(zip(header, (c.strip() for c in row), strict=False))))
    return rows


def _number(path: Path, line: int, row: dict[str, str], column: str,
            default: float | None = None) -> float:
    text = row.get(column, "")
    if text == "" and default is not None:
        return default
    try:
        value = float(text)
    except ValueError:
        raise LogFormatError(str(path), line, f"column {column}: not a number: {text!r}") from None
    if not math.isfinite(value) and default is None:
        raise LogFormatError(str(path), line, f"column {column}: not finite: {text!r}")
    return value


def read_feature_table(path: str | Path) -> FeatureTable:
    """Read ``features.csv`` (``id,x,y,phi,kind,angle,sx,sy,sphi``) or ``corners.csv``
    (``id,x,y,phi,kind,angle``)."""
    path = Path(path)
    rows = _read_csv_rows(path, ("id", "x", "y", "phi"))
    ids, features, kinds, angles, sigmas = [], [], [], [], []
    for line, row in rows:
        try:
            ids.append(int(row["id"]))
        except ValueError:
            raise LogFormatError(str(path), line, f"column id: not an integer: "
                                                  f"{row['id']!r}") from None
        features.append([_number(path, line, row, c) for c in ("x", "y", "phi")])
        kind = row.get("kind", "")
        if kind not in ("concave", "convex", ""):
            raise LogFormatError(str(path), line, f"column kind: expected concave or convex, "
                                                  f"got {kind!r}")
        kinds.append(kind)
        angles.append(_number(path, line, row, "angle", math.nan))
        sigmas.append([_number(path, line, row, c, math.nan) for c in ("sx", "sy", "sphi")])
    if len(set(ids)) != len(ids):
        raise LogFormatError(str(path), 0, "feature ids are not unique")
    return FeatureTable(np.asarray(ids, dtype=np.int64),
                        np.asarray(features, dtype=float).reshape(-1, 3), kinds,
                        np.asarray(angles, dtype=float), np.asarray(sigmas, float).reshape(-1, 3))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory (``timestamp x y z qx qy qz qw`` per line): ``(T,)``
    timestamps (s) and ``(T, 3)`` planar poses ``(x, y, yaw)`` (m, rad)."""
    path = Path(path)
    stamps, poses = [], []
    try:
        handle = open(path, encoding="utf-8")  # noqa: SIM115 - closed below
    except OSError as error:
        raise LogFormatError(str(path), 0, f"cannot read: {error.strerror or error}") from error
    with handle:
        for number, line in enumerate(handle, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = text.split()
            if len(fields) != 8:
                raise LogFormatError(str(path), number, f"expected 8 fields (timestamp x y z "
                                                        f"qx qy qz qw), got {len(fields)}")
            try:
                values = [float(f) for f in fields]
            except ValueError:
                raise LogFormatError(str(path), number, "a field is not a number") from None
            stamps.append(values[0])
            poses.append((values[1], values[2], float(quaternion_to_yaw(np.array(values[4:])))))
    return np.asarray(stamps, dtype=float), np.asarray(poses, dtype=float).reshape(-1, 3)


@dataclass(frozen=True)
class RunMaps:
    """What ``vorslam plot`` draws from a run directory.

    Attributes:
        features: the final features (``features.csv``).
        trajectory: ``(T, 3)`` estimated robot poses (``trajectory.tum``), world frame.
        local_maps: feature id -> ``(N, 2)`` points in that feature's frame (empty if the
            run has no ``local_maps.npz``).
        cells: feature id -> ``(K, 2)`` cell outline (world frame), or None without
            ``cells.geojson``.
        missing: names of the optional files that were absent.
    """

    features: FeatureTable
    trajectory: np.ndarray
    local_maps: dict[int, np.ndarray]
    cells: dict[int, np.ndarray] | None
    missing: tuple[str, ...]

    def local_points_world(self) -> dict[int, np.ndarray]:
        """Feature id -> ``(N, 2)`` its local-map points in the world frame."""
        poses = dict(zip(self.features.ids.tolist(), self.features.features_world, strict=True))
        return {fid: transform_points(poses[fid], points)
                for fid, points in self.local_maps.items() if fid in poses}


def read_run_maps(run_dir: str | Path) -> RunMaps:
    """Read ``features.csv`` and ``trajectory.tum`` (required) and ``local_maps.npz``,
    ``cells.geojson`` (optional) from a run directory."""
    run = Path(run_dir)
    if not run.is_dir():
        raise LogFormatError(str(run), 0, "run directory not found")
    for name in ("features.csv", "trajectory.tum"):
        if not (run / name).is_file():
            raise LogFormatError(str(run / name), 0, "not found (is this a 'vorslam run' "
                                                     "output directory?)")
    features = read_feature_table(run / "features.csv")
    _, trajectory = read_tum(run / "trajectory.tum")
    missing = []
    local_maps: dict[int, np.ndarray] = {}
    if (run / "local_maps.npz").is_file():
        local_maps = read_local_maps_npz(run / "local_maps.npz")
    else:
        missing.append("local_maps.npz")
    cells = None
    if (run / "cells.geojson").is_file():
        cells = read_cells_geojson(run / "cells.geojson")
    else:
        missing.append("cells.geojson")
    return RunMaps(features, trajectory, local_maps, cells, tuple(missing))


@dataclass(frozen=True)
class SimTruth:
    """Ground truth of a simulation directory: ``(T, 3)`` true poses and the true corners."""

    poses: np.ndarray
    corners: FeatureTable | None


def read_sim_truth(sim_dir: str | Path) -> SimTruth:
    """Read ``groundtruth.tum`` (required) and ``corners.csv`` (optional) of ``vorslam
    simulate``'s output directory."""
    sim = Path(sim_dir)
    if not (sim / "groundtruth.tum").is_file():
        raise LogFormatError(str(sim / "groundtruth.tum"), 0,
                             "not found (is this a 'vorslam simulate' output directory?)")
    _, poses = read_tum(sim / "groundtruth.tum")
    corners = read_feature_table(sim / "corners.csv") if (sim / "corners.csv").is_file() else None
    return SimTruth(poses, corners)
