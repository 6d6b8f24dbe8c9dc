"""Map files of a run and their readers.

* ``local_maps.npz``: one ``(N, 2)`` float64 array per feature, key ``f<id>``, points in
  that feature's frame (m); ``(0, 2)`` for a feature without points.
* ``cells.geojson``: the Voronoi cells of the final features clipped to the map extent
  (a FeatureCollection of Polygons; properties ``id``, ``x``, ``y``, ``phi``, ``points``
  = voxels of the feature's local map, ``count`` = laser points they average).
* ``map.pgm`` + ``map.yaml``: an occupancy grid (built by :mod:`vorslam.mapping`) in the
  ROS ``map_server`` format (P5 binary PGM, first row = max y; 0 = occupied, 254 = free,
  205 = unknown).

Malformed files raise :class:`~vorslam.errors.LogFormatError` naming file and line.
"""

from __future__ import annotations

import json
import os
import re
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.geometry import wrap_angle
from vorslam.mapping import FREE_THRESH, OCCUPIED_THRESH, OccupancyGrid
from vorslam.voronoi import LocalMaps, cell_polygons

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
# map.pgm + map.yaml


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
