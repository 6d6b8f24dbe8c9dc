"""Map exports: local_maps.npz, cells.geojson, map.pgm/map.yaml, the occupancy grid they
are drawn from (vorslam.mapping), and the readers of run and simulation directories."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
from shapely.geometry import shape

from vorslam import geometry as g
from vorslam.errors import LogFormatError
from vorslam.io.maps import (
    read_cells_geojson,
    read_local_maps_npz,
    read_map_yaml,
    read_pgm,
    write_cells_geojson,
    write_local_maps_npz,
    write_map_pgm_yaml,
)
from vorslam.io.runs import read_feature_table
from vorslam.io.tum import read_tum
from vorslam.mapping import (
    PGM_FREE,
    PGM_OCCUPIED,
    PGM_UNKNOWN,
    OccupancyGridBuilder,
    map_bounds,
    occupancy_grid,
)
from vorslam.voronoi import LocalMapConfig, LocalMaps


def grown_maps(rng: np.random.Generator, n: int) -> tuple[LocalMaps, np.ndarray, np.ndarray]:
    features = np.c_[rng.uniform(0, 10, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    ids = np.arange(n) * 7 + 3
    maps = LocalMaps(LocalMapConfig(voxel_size=0.1))
    for fid, f in zip(ids, features, strict=True):
        world = f[:2] + rng.uniform(-2, 2, (150, 2))
        maps.integrate(int(fid), g.inverse_transform_points(f, world), features, ids)
    return maps, features, ids


# ---------------------------------------------------------------------------- npz


def test_local_maps_npz_keys_shapes_and_values(tmp_path) -> None:
    rng = np.random.default_rng(0)
    maps, features, ids = grown_maps(rng, 6)
    path = tmp_path / "local_maps.npz"
    final_ids = list(ids) + [500]                 # a feature without a local map
    write_local_maps_npz(path, maps, final_ids)
    with np.load(path) as archive:
        assert sorted(archive.files) == sorted(f"f{i}" for i in final_ids)
        for fid in ids:
            array = archive[f"f{fid}"]
            assert array.dtype == np.float64 and array.ndim == 2 and array.shape[1] == 2
            np.testing.assert_array_equal(array, maps.points(int(fid)))
        assert archive["f500"].shape == (0, 2)
    read = read_local_maps_npz(path)
    assert set(read) == set(int(i) for i in final_ids)


def test_local_maps_npz_without_maps_writes_empty_arrays(tmp_path) -> None:
    path = tmp_path / "local_maps.npz"
    write_local_maps_npz(path, None, [4, 2])
    with np.load(path) as archive:
        assert sorted(archive.files) == ["f2", "f4"]
        assert archive["f2"].shape == (0, 2)


def test_bad_npz_is_reported(tmp_path) -> None:
    path = tmp_path / "local_maps.npz"
    np.savez(path, points=np.zeros((3, 2)))
    with pytest.raises(LogFormatError, match="f<id>"):
        read_local_maps_npz(path)
    np.savez(path, f1=np.zeros((3, 3)))
    with pytest.raises(LogFormatError, match=r"\(N, 2\)"):
        read_local_maps_npz(path)
    path.write_text("not a zip")
    with pytest.raises(LogFormatError, match="local_maps.npz"):
        read_local_maps_npz(path)


# ---------------------------------------------------------------------------- geojson


@pytest.mark.parametrize("n", [0, 1, 2, 3, 25])
def test_cells_geojson_tiles_the_bounds(tmp_path, n: int) -> None:
    rng = np.random.default_rng(n)
    maps, features, ids = grown_maps(rng, n) if n else (LocalMaps(), np.empty((0, 3)),
                                                         np.empty(0, int))
    bounds = (-1.0, -2.0, 11.0, 12.0)
    path = tmp_path / "cells.geojson"
    write_cells_geojson(path, features, ids, bounds, maps)
    document = json.loads(path.read_text())
    assert document["type"] == "FeatureCollection" and len(document["features"]) == n
    polygons = []
    for item, fid, f in zip(document["features"], ids, features, strict=True):
        props = item["properties"]
        assert props["id"] == fid
        assert (props["x"], props["y"]) == pytest.approx(tuple(f[:2]))
        assert props["points"] == len(maps.points(int(fid)))
        assert props["count"] == int(maps.counts(int(fid)).sum())
        polygon = shape(item["geometry"])
        assert polygon.is_valid and polygon.geom_type == "Polygon"
        assert polygon.covers(shapely.Point(f[:2]))
        polygons.append(polygon)
    if n == 0:
        return
    area = (bounds[2] - bounds[0]) * (bounds[3] - bounds[1])
    assert sum(p.area for p in polygons) == pytest.approx(area, rel=1e-9)
    assert shapely.union_all(polygons).area == pytest.approx(area, rel=1e-9)
    # and the reader gives back the same outlines
    cells = read_cells_geojson(path)
    for polygon, fid in zip(polygons, ids, strict=True):
        assert shapely.Polygon(cells[int(fid)]).equals_exact(polygon, 1e-12)


def test_cells_geojson_collinear_features(tmp_path) -> None:
    features = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [3.0, 3.0, 0.0]])
    path = tmp_path / "cells.geojson"
    write_cells_geojson(path, features, [1, 2, 3, 4], (-1.0, -1.0, 4.0, 4.0))
    polygons = [shape(item["geometry"]) for item in json.loads(path.read_text())["features"]]
    assert sum(p.area for p in polygons) == pytest.approx(25.0, rel=1e-9)
    # neighbouring strips share an edge, so no two overlap
    for a in range(4):
        for b in range(a + 1, 4):
            assert polygons[a].intersection(polygons[b]).area == pytest.approx(0.0, abs=1e-12)


def test_map_bounds() -> None:
    assert map_bounds(np.array([[0.0, 1.0], [2.0, 5.0]]), margin=1.0) == (-1.0, 0.0, 3.0, 6.0)
    assert map_bounds(np.empty((0, 2)), margin=1.0) == (-1.5, -1.5, 1.5, 1.5)
    x0, y0, x1, y1 = map_bounds(np.array([[1.0, 1.0]]), margin=0.0)
    assert x1 > x0 and y1 > y0


# ---------------------------------------------------------------------------- PGM / YAML


def parse_pgm_independently(data: bytes) -> np.ndarray:
    """A second, minimal reader of the layout the writer promises: ``P5``, one comment
    line, ``W H``, ``255``, each ended by a newline, then W x H bytes."""
    magic, comment, size, maxval, pixels = data.split(b"\n", 4)
    assert magic == b"P5" and comment.startswith(b"#") and maxval == b"255"
    width, height = (int(v) for v in size.split())
    assert len(pixels) == width * height
    return np.frombuffer(pixels, dtype=np.uint8).reshape(height, width)


def test_pgm_yaml_round_trip(tmp_path) -> None:
    image = np.full((3, 5), PGM_UNKNOWN, dtype=np.uint8)
    image[0, 4] = PGM_OCCUPIED
    image[2, 0] = PGM_FREE
    image[1, 2] = 10                           # a newline byte inside the pixels
    pgm, yaml = write_map_pgm_yaml(tmp_path / "map", image, 0.05, (-1.5, 2.25, 0.0))
    assert pgm.name == "map.pgm" and yaml.name == "map.yaml"
    data = pgm.read_bytes()
    np.testing.assert_array_equal(parse_pgm_independently(data), image)
    np.testing.assert_array_equal(read_pgm(pgm), image)
    meta = read_map_yaml(yaml)
    assert meta["image"] == "map.pgm"
    assert meta["resolution"] == 0.05
    assert meta["origin"] == [-1.5, 2.25, 0.0]
    assert meta["negate"] == 0 and meta["occupied_thresh"] == 0.65
    assert meta["free_thresh"] == 0.196
    text = yaml.read_text()
    assert "origin: [-1.5, 2.25, 0.0]\n" in text and "negate: 0\n" in text


def test_write_map_rejects_a_bad_image(tmp_path) -> None:
    with pytest.raises(ValueError, match="uint8"):
        write_map_pgm_yaml(tmp_path / "map", np.zeros((3, 3)), 0.05, (0.0, 0.0, 0.0))


def test_a_ray_frees_its_cells_and_hits_its_end(tmp_path) -> None:
    resolution = 0.1
    pose = np.array([1.0, 2.0, 0.3])
    end_robot = np.array([[2.33, 0.71]])                    # an oblique ray, 2.4 m
    builder = OccupancyGridBuilder(resolution)
    for _ in range(4):                                      # 4 misses make a cell free
        builder.add_scan(pose, end_robot)
    grid = builder.grid()
    start = pose[:2]
    end = g.transform_points(pose, end_robot)[0]
    # the exact cells the segment crosses and the length of segment inside each
    t = np.linspace(0.0, 1.0, 200001)
    fine = start + t[:, None] * (end - start)
    fine_step = np.linalg.norm(end - start) / (len(t) - 1)
    cells, chord = np.unique(np.floor(fine / resolution).astype(int), axis=0, return_counts=True)
    chord = chord * fine_step
    end_cell = np.floor(end / resolution).astype(int)
    image = grid.image
    rows, cols = grid.cell_of((cells + 0.5) * resolution)
    values = image[rows, cols]
    is_end = np.all(cells == end_cell, axis=1)
    # the end cell is occupied
    assert values[is_end].tolist() == [PGM_OCCUPIED]
    # every crossed cell with a chord longer than the sampling step is free; none is occupied
    long_chord = (chord > 0.5 * resolution + 2 * fine_step) & ~is_end
    near_end = np.linalg.norm((cells + 0.5) * resolution - end, axis=1) < 1.5 * resolution
    assert np.all(values[long_chord & ~near_end] == PGM_FREE)
    assert np.all(values[~is_end] != PGM_OCCUPIED)
    # every other cell of the image is unknown
    on_ray = np.zeros(image.shape, dtype=bool)
    on_ray[rows, cols] = True
    assert np.all(image[~on_ray] == PGM_UNKNOWN)
    assert np.count_nonzero(image == PGM_FREE) > 15


def test_free_needs_four_misses_and_occupied_one_hit() -> None:
    pose = np.zeros(3)
    ray = np.array([[1.0, 0.05]])
    builder = OccupancyGridBuilder(0.1)
    for passes in range(1, 5):
        builder.add_scan(pose, ray)
        grid = builder.grid()
        r, c = grid.cell_of(np.array([[0.55, 0.03], [1.0, 0.05]]))
        free_value, end_value = grid.image[r, c]
        assert end_value == PGM_OCCUPIED
        # log-odds after k misses: k * log(0.4 / 0.6); free below p = 0.196
        assert free_value == (PGM_FREE if passes >= 4 else PGM_UNKNOWN)
        assert grid.log_odds[r[0], c[0]] == pytest.approx(passes * np.log(0.4 / 0.6), rel=1e-6)


def test_grid_orientation_top_row_is_max_y(tmp_path) -> None:
    # two rays from the origin: one up to y = 3, one right to x = 2
    scans = [(np.zeros(3), np.array([[0.02, 3.0], [2.0, 0.02]]))] * 4
    grid = occupancy_grid(iter(scans), resolution=0.05)
    r, c = grid.cell_of(np.array([[0.02, 3.0], [2.0, 0.02]]))
    height, width = grid.image.shape
    assert grid.image[r[0], c[0]] == PGM_OCCUPIED and grid.image[r[1], c[1]] == PGM_OCCUPIED
    occupied_rows = np.flatnonzero((grid.image == PGM_OCCUPIED).any(axis=1))
    assert occupied_rows[0] == r[0]                  # the highest point is the topmost one
    assert r[0] < r[1] and c[1] > c[0]
    # the written file keeps the orientation: the origin is the lower-left corner
    pgm, yaml = write_map_pgm_yaml(tmp_path / "map", grid)
    image = read_pgm(pgm)
    origin = read_map_yaml(yaml)["origin"]
    top_y = origin[1] + height * grid.resolution
    assert 3.0 < top_y <= 3.0 + 4 * grid.resolution  # 2-cell margin above the hit
    row_of_hit = int((top_y - 3.0) // grid.resolution)
    col_of_hit = int((0.02 - origin[0]) // grid.resolution)
    assert image[row_of_hit, col_of_hit] == PGM_OCCUPIED


def test_grid_grows_without_losing_evidence() -> None:
    builder = OccupancyGridBuilder(0.1)
    builder.add_scan(np.zeros(3), np.array([[1.0, 0.05]]))
    before = builder.grid()
    r, c = before.cell_of(np.array([[1.0, 0.05]]))
    value = before.log_odds[r[0], c[0]]
    builder.add_scan(np.array([40.0, -25.0, 0.0]), np.array([[1.0, 0.0]]))   # far away
    after = builder.grid()
    r, c = after.cell_of(np.array([[1.0, 0.05]]))
    assert after.log_odds[r[0], c[0]] == value
    assert after.image.shape[1] * 0.1 > 40.0 and after.image.shape[0] * 0.1 > 25.0


def test_grid_memory_is_bounded_by_the_area_not_the_scans() -> None:
    rng = np.random.default_rng(1)
    builder = OccupancyGridBuilder(0.05)

    def scans(count: int):
        for _ in range(count):
            angles = rng.uniform(-np.pi, np.pi, 100)
            yield rng.normal(0, 0.05, 3), 2.0 * np.c_[np.cos(angles), np.sin(angles)]

    for item in scans(20):
        builder.add_scan(*item)
    shape_after_20 = builder._log_odds.shape
    for item in scans(300):
        builder.add_scan(*item)
    assert builder._log_odds.shape == shape_after_20
    assert builder.scans == 320


def test_local_map_points_mark_occupied_cells() -> None:
    grid = occupancy_grid([], 0.1, map_points_world=np.array([[1.05, 1.05], [3.0, -2.0]]))
    r, c = grid.cell_of(np.array([[1.05, 1.05], [3.0, -2.0], [2.0, 0.0]]))
    assert grid.image[r, c].tolist() == [PGM_OCCUPIED, PGM_OCCUPIED, PGM_UNKNOWN]


def test_max_range_clears_without_a_hit() -> None:
    grid = occupancy_grid([(np.zeros(3), np.array([[5.0, 0.02]]))] * 4, 0.1, max_range=2.0)
    r, c = grid.cell_of(np.array([[1.0, 0.02], [1.99, 0.02]]))
    assert grid.image[r[0], c[0]] == PGM_FREE
    assert not np.any(grid.image == PGM_OCCUPIED)


# ---------------------------------------------------------------------------- readers


def test_read_feature_table_and_errors(tmp_path) -> None:
    path = tmp_path / "features.csv"
    path.write_text("id,x,y,phi,kind,angle,sx,sy,sphi\n3,1.5,2,0.5,concave,1.57,0.01,0.02,0.03\n"
                    "8,-1,0.25,-3,convex,4.7,0.1,0.1,0.1\n")
    table = read_feature_table(path)
    assert table.ids.tolist() == [3, 8] and table.kinds == ["concave", "convex"]
    np.testing.assert_array_equal(table.features_world, [[1.5, 2.0, 0.5], [-1.0, 0.25, -3.0]])
    np.testing.assert_array_equal(table.sigmas[0], [0.01, 0.02, 0.03])
    path.write_text("id,x,y,phi,kind,angle,sx,sy,sphi\n3,1.5,abc,0.5,concave,1.57,0,0,0\n")
    with pytest.raises(LogFormatError, match=r"features\.csv:2: column y"):
        read_feature_table(path)
    path.write_text("id,x,phi\n")
    with pytest.raises(LogFormatError, match=r"features\.csv:1: header lacks column\(s\) y"):
        read_feature_table(path)
    path.write_text("id,x,y,phi,kind\n1,0,0,0,round\n")
    with pytest.raises(LogFormatError, match=":2: column kind"):
        read_feature_table(path)


def test_read_tum_and_errors(tmp_path) -> None:
    path = tmp_path / "trajectory.tum"
    q = g.yaw_to_quaternion(np.array([0.3, -2.0]))
    path.write_text(f"# comment\n0.5 1 2 0 {' '.join(map(str, q[0]))}\n"
                    f"1.0 3 4 0 {' '.join(map(str, q[1]))}\n")
    trajectory = read_tum(path)
    assert trajectory.timestamps.tolist() == [0.5, 1.0]
    np.testing.assert_allclose(trajectory.poses, [[1, 2, 0.3], [3, 4, -2.0]], atol=1e-12)
    path.write_text("0.5 1 2 0 0 0 0\n")
    with pytest.raises(LogFormatError, match=r"trajectory\.tum:1: expected 8 columns"):
        read_tum(path)


def test_compiled_ray_marks_equal_the_array_formula() -> None:
    """The compiled ray marking sets exactly the cells of the array formula it replaced,
    floor((origin + k step unit) / resolution) per axis, on random rays (bit for bit: a
    fused multiply-add would move samples that lie on a cell boundary)."""
    from vorslam._grid_kernel import mark_free

    rng = np.random.default_rng(7)
    resolution, step = 0.05, 0.025
    for _ in range(20):
        origin = rng.uniform(-30.0, 30.0, 2)
        ends = origin + rng.uniform(-12.0, 12.0, (181, 2))
        delta = ends - origin
        length = np.hypot(delta[:, 0], delta[:, 1])
        unit = delta / np.maximum(length, 1e-12)[:, None]
        samples = np.maximum(np.ceil((length - 0.5 * resolution) / step), 0).astype(np.int64)
        ray = np.repeat(np.arange(len(ends)), samples)
        first = np.cumsum(samples) - samples
        t = (np.arange(int(samples.sum())) - np.repeat(first, samples)) * step
        cells = np.stack([np.floor((origin[a] + t * unit[ray, a]) / resolution)
                          for a in (0, 1)], axis=1).astype(np.int64)
        corners = np.floor(np.vstack((origin, ends)) / resolution).astype(np.int64)
        low, high = corners.min(axis=0), corners.max(axis=0)
        width = int(high[0] - low[0]) + 1
        expected = np.zeros(width * (int(high[1] - low[1]) + 1), dtype=bool)
        expected[(cells[:, 1] - low[1]) * width + (cells[:, 0] - low[0])] = True
        marks = np.zeros_like(expected)
        mark_free(float(origin[0]), float(origin[1]), unit, samples, step, resolution,
                  int(low[0]), int(low[1]), width, marks)
        np.testing.assert_array_equal(marks, expected)


def test_a_reserved_grid_gives_the_grown_grids_map() -> None:
    """Allocated once for the extent the scans can reach, the grid marks the same cells and
    exports the same image, origin and log-odds as one grown scan by scan."""
    rng = np.random.default_rng(5)
    angles = np.linspace(-1.5, 1.5, 90)
    scans = []
    for k in range(12):
        pose = np.array([0.4 * k, 0.1 * np.sin(k), 0.2 * k])
        ranges = rng.uniform(0.5, 6.0, len(angles))
        scans.append((pose, np.column_stack((ranges * np.cos(angles),
                                             ranges * np.sin(angles)))))
    grown = OccupancyGridBuilder(0.05, max_range=4.0)
    reserved = OccupancyGridBuilder(0.05, max_range=4.0)
    xy = np.array([p[:2] for p, _ in scans])
    reserved.reserve(xy.min(axis=0) - 4.5, xy.max(axis=0) + 4.5)
    before = reserved._log_odds.shape
    for pose, points in scans:
        grown.add_scan(pose, points)
        reserved.add_scan(pose, points)
    assert reserved._log_odds.shape == before  # never grown
    a, b = grown.grid(), reserved.grid()
    assert np.array_equal(a.image, b.image) and np.array_equal(a.origin, b.origin)
    assert np.array_equal(a.log_odds, b.log_odds)
    with pytest.raises(ValueError, match="before the first scan"):
        reserved.reserve(np.zeros(2), np.ones(2))


def test_a_map_too_large_for_the_cell_cap_is_drawn_with_larger_cells(tmp_path) -> None:
    from pathlib import Path

    from vorslam.config import Config, with_overrides
    from vorslam.runner import run_log

    sample = Path(__file__).resolve().parents[1] / "data" / "samples" / "square_room"
    config = with_overrides(Config(), {"output.occupancy_max_cells": 20_000})
    result = run_log(sample / "log.clf", tmp_path / "run", config, handle_sigterm=False,
                     stop_after=20)
    resolution = result.summary["map_resolution_m"]
    assert resolution > 0.05
    meta = dict(line.split(":", 1) for line in
                (tmp_path / "run" / "map.yaml").read_text().splitlines() if ":" in line)
    assert float(meta["resolution"]) == pytest.approx(resolution)
    header = (tmp_path / "run" / "map.pgm").read_bytes().split(b"\n")
    width, height = (int(v) for v in next(h for h in header[1:] if not h.startswith(b"#")
                                          ).split())
    assert width * height <= 20_000
    default = run_log(sample / "log.clf", tmp_path / "default", Config(),
                      handle_sigterm=False, stop_after=20)
    assert default.summary["map_resolution_m"] == 0.05
