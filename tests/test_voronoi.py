"""Voronoi cells and local maps: against brute force, conservation laws and the containment
theorem (docs/method.md steps 3 and 9)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from vorslam import geometry as g
from vorslam.errors import ConfigError, StateFormatError
from vorslam.voronoi import (
    STATS_KEYS,
    LocalMapConfig,
    LocalMaps,
    cell_polygons,
    nearest_feature,
    partition_scan,
)


def brute_nearest(points: np.ndarray, sites: np.ndarray) -> np.ndarray:
    """Nearest site by an explicit double loop (the reference)."""
    out = np.empty(len(points), dtype=int)
    for k, p in enumerate(points):
        best, best_d = -1, np.inf
        for j, s in enumerate(sites):
            d = (p[0] - s[0]) ** 2 + (p[1] - s[1]) ** 2
            if d < best_d:
                best, best_d = j, d
        out[k] = best
    return out


def sorted_rows(points: np.ndarray) -> np.ndarray:
    """Rows of an (N, 2) array in lexicographic order (to compare point sets)."""
    points = np.asarray(points, dtype=float)
    return points[np.lexsort((points[:, 1], points[:, 0]))]


def random_features(rng: np.random.Generator, n: int, size: float = 10.0) -> np.ndarray:
    return np.c_[rng.uniform(0.0, size, (n, 2)), rng.uniform(-np.pi, np.pi, n)]


def filled_maps(rng: np.random.Generator, features: np.ndarray, ids: np.ndarray,
                points_per_feature: int = 200, config: LocalMapConfig | None = None,
                size: float = 10.0) -> LocalMaps:
    """Local maps grown the way the pipeline grows them: each feature offered random points
    around it, in its own frame; integrate keeps those of its cell."""
    maps = LocalMaps(config or LocalMapConfig(voxel_size=0.1))
    for fid, f in zip(ids, features, strict=True):
        maps.add_feature(int(fid))
        world = f[:2] + rng.uniform(-3.0, 3.0, (points_per_feature, 2))
        world = np.clip(world, -1.0, size + 1.0)
        maps.integrate(int(fid), g.inverse_transform_points(f, world), features, ids)
    return maps


def assert_every_mean_in_its_cell(maps: LocalMaps, features: np.ndarray, ids: np.ndarray) -> None:
    for fid in maps.ids():
        row = int(np.flatnonzero(ids == fid)[0])
        world = maps.world_points(fid, features[row])
        if len(world) == 0:
            continue
        d2 = ((world[:, None, :] - features[None, :, :2]) ** 2).sum(axis=2)
        own = d2[:, row]
        assert np.all(own <= d2.min(axis=1) + 1e-9), f"feature {fid}: a mean outside its cell"


# ---------------------------------------------------------------------------- cells


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 60))
def test_containment_theorem(seed: int, n: int) -> None:
    """VP_f (nearest in the full map) lies inside f's cell among any subset S holding f."""
    rng = np.random.default_rng(seed)
    sites = rng.uniform(-5.0, 5.0, (n, 2))
    subset = np.flatnonzero(rng.random(n) < 0.4)
    if len(subset) == 0:
        subset = np.array([int(rng.integers(n))])
    samples = rng.uniform(-7.0, 7.0, (400, 2))
    full = nearest_feature(samples, sites)
    in_subset = subset[nearest_feature(samples, sites[subset])]
    owned = np.isin(full, subset)
    # nearest in the full set = f and f in S  =>  nearest in S = f
    assert np.array_equal(in_subset[owned], full[owned])


@pytest.mark.parametrize("m", [1, 2, 5, 33, 80])
def test_partition_scan_equals_brute_force(m: int) -> None:
    rng = np.random.default_rng(m)
    points = rng.uniform(-4.0, 4.0, (300, 2))
    corners = np.c_[rng.uniform(-4.0, 4.0, (m, 2)), rng.uniform(-np.pi, np.pi, m)]
    assert np.array_equal(partition_scan(points, corners), brute_nearest(points, corners))
    assert np.array_equal(partition_scan(points, corners[:, :2]), brute_nearest(points, corners))


def test_partition_without_corners_is_all_minus_one() -> None:
    labels = partition_scan(np.ones((7, 2)), np.empty((0, 2)))
    assert labels.shape == (7,) and np.all(labels == -1)
    assert partition_scan(np.empty((0, 2)), np.ones((3, 2))).shape == (0,)
    assert np.all(nearest_feature(np.ones((4, 2)), np.empty((0, 3))) == -1)


def test_bad_points_are_an_error() -> None:
    with pytest.raises(ValueError, match="points_robot"):
        partition_scan(np.ones((4, 3)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        partition_scan(np.array([[0.0, np.nan]]), np.ones((2, 2)))


def test_cell_polygons_hold_exactly_the_nearest_points() -> None:
    rng = np.random.default_rng(3)
    sites = rng.uniform(0.0, 10.0, (40, 2))
    cells = cell_polygons(sites, (0.0, 0.0, 10.0, 10.0))
    samples = rng.uniform(0.0, 10.0, (3000, 2))
    owner = brute_nearest(samples, sites)
    for i, cell in enumerate(cells):
        inside = shapely.contains_xy(shapely.Polygon(cell), samples[:, 0], samples[:, 1])
        assert np.all(owner[inside] == i)
        assert np.all(inside[owner == i] | on_boundary(cell, samples[owner == i]))


def on_boundary(cell: np.ndarray, points: np.ndarray) -> np.ndarray:
    ring = shapely.Polygon(cell).exterior
    return np.array([ring.distance(shapely.Point(p)) < 1e-9 for p in points], dtype=bool)


@pytest.mark.parametrize(
    "sites",
    [
        np.empty((0, 2)),
        np.array([[2.0, 3.0]]),
        np.array([[2.0, 3.0], [7.0, 6.0]]),
        np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [8.0, 8.0]]),   # collinear
        np.array([[1.0, 5.0], [3.0, 5.0], [5.0, 5.0], [9.0, 5.0]]),   # collinear, horizontal
        np.array([[4.0, 4.0], [4.0, 4.0], [6.0, 2.0]]),               # coincident
        np.array([[-5.0, 5.0], [5.0, 5.0], [20.0, 5.0]]),             # outside the box
    ],
    ids=["empty", "one", "two", "diagonal", "horizontal", "coincident", "outside"],
)
def test_cell_polygons_tile_the_box_in_degenerate_cases(sites: np.ndarray) -> None:
    cells = cell_polygons(sites, (0.0, 0.0, 10.0, 10.0))
    assert len(cells) == len(sites)
    polygons = [shapely.Polygon(c) for c in cells if len(c)]
    if len(sites) == 0:
        assert polygons == []
        return
    assert all(p.is_valid for p in polygons)
    assert sum(p.area for p in polygons) == pytest.approx(100.0, rel=1e-9)
    assert shapely.union_all(polygons).area == pytest.approx(100.0, rel=1e-9)


def test_cell_polygons_of_coincident_sites_go_to_the_first() -> None:
    cells = cell_polygons(np.array([[4.0, 4.0], [4.0, 4.0], [6.0, 2.0]]), (0, 0, 10, 10))
    assert len(cells[0]) >= 3 and cells[1].shape == (0, 2)


# ---------------------------------------------------------------------------- local maps


def test_running_mean_of_one_voxel() -> None:
    voxel = 0.1
    maps = LocalMaps(LocalMapConfig(voxel_size=voxel))
    features, ids = np.array([[0.0, 0.0, 0.3]]), np.array([7])
    rng = np.random.default_rng(0)
    batches = [0.5 * voxel + voxel * rng.uniform(0.0, 1.0, (k, 2)) for k in (1, 5, 12)]
    for batch in batches:
        assert maps.integrate(7, batch, features, ids) == len(batch)
    everything = np.concatenate(batches)
    # voxel [0, 0.1) x [0, 0.1) and its neighbours: compare every voxel with its own points
    keys = np.floor(everything / voxel).astype(int)
    means = maps.points(7)
    counts = maps.counts(7)
    assert counts.sum() == len(everything)
    for mean, count in zip(means, counts, strict=True):
        cell = np.floor(mean / voxel).astype(int)
        mine = np.all(keys == cell, axis=1)
        assert mine.sum() == count
        np.testing.assert_allclose(mean, everything[mine].mean(axis=0), atol=1e-12)


def test_running_mean_keeps_voxel_means_inside_their_voxels() -> None:
    rng = np.random.default_rng(1)
    maps = LocalMaps(LocalMapConfig(voxel_size=0.05))
    features, ids = np.array([[0.0, 0.0, 0.0]]), np.array([0])
    for _ in range(10):
        maps.integrate(0, rng.normal(0.0, 0.5, (200, 2)), features, ids)
    means = maps.points(0)
    assert maps.total_count() == 2000
    # means are unique per voxel: no two means share a voxel
    keys = np.floor(means / 0.05).astype(int)
    assert len(np.unique(keys, axis=0)) == len(means)


def test_cap_bounds_the_voxels_and_counts_what_it_drops() -> None:
    maps = LocalMaps(LocalMapConfig(voxel_size=0.1, max_voxels_per_cell=30))
    features, ids = np.array([[0.0, 0.0, 0.0]]), np.array([1])
    grid = 0.05 + 0.1 * np.stack(np.meshgrid(np.arange(10), np.arange(10)), -1).reshape(-1, 2)
    added = maps.integrate(1, grid, features, ids)
    assert maps.total_points() == 30 and added == 30
    assert maps.stats["dropped_capped"] == 70
    # points in voxels already open still update their means
    assert maps.integrate(1, maps.points(1), features, ids) == 30
    assert maps.total_points() == 30 and maps.total_count() == 60


def test_integrate_keeps_only_the_points_of_the_features_cell() -> None:
    rng = np.random.default_rng(2)
    features = random_features(rng, 12)
    ids = np.arange(12) * 3 + 5
    maps = LocalMaps(LocalMapConfig(voxel_size=0.02, max_point_distance=0.0))
    world = rng.uniform(0.0, 10.0, (500, 2))
    row = 4
    added = maps.integrate(int(ids[row]), g.inverse_transform_points(features[row], world),
                           features, ids)
    expected = int(np.sum(brute_nearest(world, features) == row))
    assert added == expected == maps.total_count()
    assert maps.stats["dropped_outside_cell"] == 500 - expected
    assert_every_mean_in_its_cell(maps, features, ids)


def test_points_beyond_max_distance_are_dropped_and_counted() -> None:
    maps = LocalMaps(LocalMapConfig(max_point_distance=2.0))
    features, ids = np.array([[0.0, 0.0, 0.0]]), np.array([0])
    points = np.array([[1.0, 0.0], [0.0, 1.9], [2.5, 0.0], [0.0, -3.0]])
    assert maps.integrate(0, points, features, ids) == 2
    assert maps.stats["dropped_far"] == 2


def test_integrate_needs_the_feature_among_ids() -> None:
    maps = LocalMaps()
    with pytest.raises(ValueError, match="feature 9"):
        maps.integrate(9, np.zeros((1, 2)), np.zeros((1, 3)), [1])
    with pytest.raises(ValueError, match="rows"):
        maps.integrate(1, np.zeros((1, 2)), np.zeros((2, 3)), [1])


def test_rigid_motion_under_a_correction() -> None:
    rng = np.random.default_rng(4)
    features = random_features(rng, 8)
    ids = np.arange(8)
    maps = filled_maps(rng, features, ids)
    fid = 3
    local_before = maps.points(fid).copy()
    world_before = maps.world_points(fid, features[fid])
    correction = np.array([0.12, -0.07, np.deg2rad(3.0)])      # in the world frame
    corrected = g.compose(correction, features[fid])
    world_after = maps.world_points(fid, corrected)
    np.testing.assert_array_equal(maps.points(fid), local_before)
    np.testing.assert_allclose(world_after, g.transform_points(correction, world_before),
                               atol=1e-12)
    # distances between the map's points are unchanged (a rigid motion)
    d_before = np.linalg.norm(world_before[:, None] - world_before[None], axis=2)
    d_after = np.linalg.norm(world_after[:, None] - world_after[None], axis=2)
    np.testing.assert_allclose(d_after, d_before, atol=1e-12)


def test_repartition_conserves_points_and_puts_each_in_its_cell() -> None:
    rng = np.random.default_rng(5)
    n = 60
    features = random_features(rng, n)
    ids = np.arange(n) + 1000
    maps = filled_maps(rng, features, ids)
    assert_every_mean_in_its_cell(maps, features, ids)
    moved_features = features.copy()
    moved_features[:, :2] += rng.normal(0.0, 0.4, (n, 2))
    moved_features[:, 2] += rng.normal(0.0, 0.1, n)
    count, voxels = maps.total_count(), maps.total_points()
    merged_before = maps.stats["merged_voxels"]
    result = maps.repartition(moved_features, ids)
    assert result.moved_voxels > 0
    assert maps.total_count() == count
    assert voxels - maps.total_points() == result.merged_voxels
    assert maps.stats["merged_voxels"] - merged_before == result.merged_voxels
    assert_every_mean_in_its_cell(maps, moved_features, ids)
    # a second pass finds nothing left to move
    assert maps.repartition(moved_features, ids).moved_voxels == 0


def test_repartition_rejects_maps_of_unknown_features() -> None:
    rng = np.random.default_rng(6)
    features = random_features(rng, 3)
    maps = filled_maps(rng, features, np.arange(3))
    with pytest.raises(ValueError, match="remove_feature"):
        maps.repartition(features[:2], np.arange(2))


@pytest.mark.parametrize("radius", [30.0, None], ids=["wide", "default"])
def test_transfer_to_new_equals_a_full_repartition(radius: float | None) -> None:
    rng = np.random.default_rng(7)
    n = 40
    features = random_features(rng, n)
    ids = np.arange(n)
    maps = filled_maps(rng, features, ids, points_per_feature=400)
    reference = LocalMaps.from_state_dict(maps.state_dict(), maps.config)
    new = np.array([[5.0, 5.0, 0.4]])
    features_new = np.r_[features, new]
    ids_new = np.r_[ids, 99]
    count, voxels = maps.total_count(), maps.total_points()
    merged_before = maps.stats["merged_voxels"]
    assert maps.reach() <= 3.0 * np.sqrt(2.0) + 1e-9     # points offered within a 3 m box
    moved = maps.transfer_to_new(99, features_new, ids_new, radius=radius)
    assert moved > 0 and maps.counts(99).sum() > 0
    assert maps.total_count() == count
    assert voxels - maps.total_points() == maps.stats["merged_voxels"] - merged_before
    assert_every_mean_in_its_cell(maps, features_new, ids_new)
    reference.repartition(features_new, ids_new)
    for fid in ids_new:
        np.testing.assert_allclose(sorted_rows(maps.points(int(fid))),
                                   sorted_rows(reference.points(int(fid))), atol=1e-9)


def test_transfer_radius_limits_which_maps_give() -> None:
    features = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    ids = np.array([0, 1])
    maps = LocalMaps(LocalMapConfig(voxel_size=0.1))
    maps.integrate(0, np.array([[2.0, 0.0], [4.0, 0.5]]), features, ids)
    maps.integrate(1, np.array([[-4.0, 0.0], [-2.0, 0.0]]), features, ids)
    features_new = np.r_[features, [[5.0, 0.0, np.pi]]]
    ids_new = np.array([0, 1, 2])
    # both old vertices are 5 m from the new one
    assert maps.transfer_to_new(2, features_new, ids_new, radius=4.9) == 0
    assert maps.transfer_to_new(2, features_new, ids_new, radius=6.0) == 2
    np.testing.assert_allclose(sorted_rows(maps.world_points(2, features_new[2])),
                               [[4.0, 0.5], [6.0, 0.0]], atol=1e-12)


def test_transfer_moves_a_voxel_with_its_weight() -> None:
    features = np.array([[0.0, 0.0, 0.0]])
    maps = LocalMaps(LocalMapConfig(voxel_size=0.5))
    points = np.array([[3.1, 0.1], [3.2, 0.2], [3.3, 0.3]])        # one voxel, mean (3.2, 0.2)
    maps.integrate(0, points, features, [0])
    features_new = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.5 * np.pi]])
    maps.transfer_to_new(1, features_new, [0, 1], radius=10.0)
    assert maps.counts(1).tolist() == [3] and maps.counts(0).size == 0
    np.testing.assert_allclose(maps.world_points(1, features_new[1]), [[3.2, 0.2]], atol=1e-12)
    # one more point in the same voxel of the new frame (local (0.3, 0.6)): the mean weighs
    # the moved voxel by its count of 3, not as one point
    maps.integrate(1, g.inverse_transform_points(features_new[1], [[3.4, 0.3]]), features_new,
                   [0, 1])
    assert maps.counts(1).tolist() == [4]
    np.testing.assert_allclose(maps.world_points(1, features_new[1]), [[3.25, 0.225]],
                               atol=1e-12)


def test_take_out_leaves_the_map_that_the_other_observations_made() -> None:
    """Points kept by integrate(keep_as=...) and taken out again: the map is the one the
    remaining observations would have made alone (voxels, counts and means)."""
    rng = np.random.default_rng(3)
    features = np.array([[1.0, 2.0, 0.3]])
    config = LocalMapConfig(voxel_size=0.1)
    right = rng.uniform(-2.0, 2.0, (300, 2))
    wrong = rng.uniform(-2.0, 2.0, (120, 2))
    maps, alone = LocalMaps(config), LocalMaps(config)
    maps.integrate(0, right[:150], features, [0])
    maps.integrate(0, wrong, features, [0], keep_as=(7, 0))
    maps.integrate(0, right[150:], features, [0])
    alone.integrate(0, right, features, [0])
    assert maps.take_out((7, 0), features, [0]) == (120, 0)
    assert sorted(maps.counts(0).tolist()) == sorted(alone.counts(0).tolist())
    np.testing.assert_allclose(sorted_rows(maps.points(0)), sorted_rows(alone.points(0)),
                               atol=1e-9)
    assert maps.stats["retracted"] == 120 and maps.stats["retracted_not_found"] == 0
    assert maps.take_out((7, 0), features, [0]) == (0, 0)  # taken once


def test_take_out_finds_points_a_new_feature_took_over() -> None:
    """A kept voxel moved by transfer_to_new into a new feature's map is taken from there;
    a point whose voxel a transfer merged away is counted as not found."""
    features = np.array([[0.0, 0.0, 0.0]])
    maps = LocalMaps(LocalMapConfig(voxel_size=0.5))
    kept = np.array([[3.25, 0.25], [0.75, 0.25]])          # two voxel centres in F_0
    maps.integrate(0, kept, features, [0], keep_as=(5, 0))
    maps.integrate(0, np.array([[0.7, 0.2]]), features, [0])
    features_new = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    maps.transfer_to_new(1, features_new, [0, 1], radius=10.0)
    assert maps.counts(1).tolist() == [1]                   # (3.25, 0.25) moved to F_1
    assert maps.take_out((5, 0), features_new, [0, 1]) == (2, 0)
    assert maps.counts(1).size == 0 and maps.counts(0).tolist() == [1]
    np.testing.assert_allclose(maps.points(0), [[0.7, 0.2]], atol=1e-12)

    merged = LocalMaps(LocalMapConfig(voxel_size=0.5))
    merged.integrate(0, np.array([[3.05, 0.45]]), features, [0], keep_as=(5, 0))
    merged.integrate(0, np.array([[3.45, 0.05]]), features, [0])
    # both points share one voxel in F_0, of mean (3.25, 0.25); in F_1 (a quarter turn)
    # the mean is at (0.15, 0.85), voxel (0, 1), the kept point at (0.35, 1.05), voxel (0, 2)
    rotated = np.array([[0.0, 0.0, 0.0], [4.1, 0.1, 0.5 * np.pi]])
    merged.transfer_to_new(1, rotated, [0, 1], radius=10.0)
    assert merged.counts(1).tolist() == [2]
    assert merged.take_out((5, 0), rotated, [0, 1]) == (0, 1)
    assert merged.total_count() == 2 and merged.stats["retracted_not_found"] == 1


def test_remove_feature_gives_its_points_to_the_cells_that_hold_them() -> None:
    rng = np.random.default_rng(8)
    n = 30
    features = random_features(rng, n)
    ids = np.arange(n) + 10
    maps = filled_maps(rng, features, ids)
    count, voxels = maps.total_count(), maps.total_points()
    removed = 17
    lost_world = maps.world_points(removed, features[ids == removed][0])
    merged_before = maps.stats["merged_voxels"]
    maps.remove_feature(removed, features, ids)
    assert removed not in maps.ids()
    assert maps.total_count() == count
    assert voxels - maps.total_points() == maps.stats["merged_voxels"] - merged_before
    keep = ids != removed
    assert_every_mean_in_its_cell(maps, features[keep], ids[keep])
    # each of the removed feature's voxels went to the feature nearest to it
    receivers = ids[keep][brute_nearest(lost_world, features[keep])]
    assert set(receivers.tolist()) <= set(maps.ids())
    # the pose may be passed separately once the feature is gone from the map
    other = 12
    pose = features[ids == other][0]
    maps.remove_feature(other, features[keep & (ids != other)], ids[keep & (ids != other)],
                        feature_world=pose)
    assert maps.total_count() == count
    with pytest.raises(ValueError, match="pose"):
        maps.remove_feature(13, features[ids != 13], ids[ids != 13])


def test_removing_the_last_feature_counts_what_is_lost() -> None:
    maps = LocalMaps()
    maps.integrate(0, np.array([[0.5, 0.0]]), np.zeros((1, 3)), [0])
    maps.remove_feature(0, np.zeros((1, 3)), [0])
    assert maps.total_count() == 0 and maps.stats["dropped_on_remove"] == 1


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_random_operation_sequences_conserve_points(seed: int) -> None:
    """Interleaved integrate / new feature / removal / correction / repartition never lose
    or invent a point, and the voxel total falls only by counted merges."""
    rng = np.random.default_rng(seed)
    features = random_features(rng, 6)
    ids = list(range(6))
    maps = filled_maps(rng, features, np.array(ids), points_per_feature=50,
                       config=LocalMapConfig(voxel_size=0.2))
    next_id = 6
    expected = maps.total_count()
    for _ in range(12):
        op = rng.integers(4)
        id_array = np.array(ids)
        voxels, merged = maps.total_points(), maps.stats["merged_voxels"]
        if op == 0:
            row = int(rng.integers(len(ids)))
            world = features[row, :2] + rng.uniform(-2.0, 2.0, (40, 2))
            expected += maps.integrate(ids[row], g.inverse_transform_points(features[row], world),
                                       features, id_array)
            continue
        if op == 1:
            features = np.r_[features, random_features(rng, 1)]
            ids.append(next_id)
            maps.transfer_to_new(next_id, features, np.array(ids), radius=50.0)
            next_id += 1
        elif op == 2 and len(ids) > 2:
            row = int(rng.integers(len(ids)))
            maps.remove_feature(ids[row], features, id_array)
            features = np.delete(features, row, axis=0)
            del ids[row]
        else:
            features = features + rng.normal(0.0, 0.2, features.shape)
            maps.repartition(features, np.array(ids))
        assert maps.total_count() == expected
        assert voxels - maps.total_points() == maps.stats["merged_voxels"] - merged
    maps.repartition(features, np.array(ids))
    assert_every_mean_in_its_cell(maps, features, np.array(ids))


def test_state_dict_round_trip() -> None:
    rng = np.random.default_rng(9)
    features = random_features(rng, 10)
    ids = np.arange(10) * 2
    maps = filled_maps(rng, features, ids)
    maps.add_feature(77)
    restored = LocalMaps.from_state_dict(maps.state_dict(), maps.config)
    assert restored.ids() == maps.ids() and restored.stats == maps.stats
    assert restored.reach() == maps.reach() > 0
    for fid in maps.ids():
        np.testing.assert_array_equal(restored.points(fid), maps.points(fid))
        np.testing.assert_array_equal(restored.counts(fid), maps.counts(fid))
    # the restored maps keep growing exactly as the original
    extra = rng.uniform(-2, 2, (100, 2))
    assert (restored.integrate(4, extra, features, ids) == maps.integrate(4, extra, features, ids))
    np.testing.assert_array_equal(restored.points(4), maps.points(4))
    # points kept for a later retraction survive the round trip and are taken out alike
    wrong = rng.uniform(-2, 2, (60, 2))
    maps.integrate(6, wrong, features, ids, keep_as=(30, 6))
    restored = LocalMaps.from_state_dict(maps.state_dict(), maps.config)
    assert restored.kept_points() == maps.kept_points() > 0
    assert restored.take_out((30, 6), features, ids) == maps.take_out((30, 6), features, ids)
    np.testing.assert_array_equal(restored.points(6), maps.points(6))
    assert maps.memory_bytes() == sum(a.nbytes for k, a in maps.state_dict().items()
                                      if k in ("keys", "sums", "counts"))


def test_state_dict_errors() -> None:
    state = LocalMaps().state_dict()
    del state["sums"]
    with pytest.raises(StateFormatError, match="sums"):
        LocalMaps.from_state_dict(state)
    state = LocalMaps().state_dict()
    state["offsets"] = np.array([0, 3])
    with pytest.raises(StateFormatError, match="sizes"):
        LocalMaps.from_state_dict(state)


def test_stats_keys_are_reported() -> None:
    assert set(LocalMaps().stats) == set(STATS_KEYS)


def test_config_is_validated_when_built() -> None:
    with pytest.raises(ConfigError, match="local_maps.voxel_size"):
        LocalMapConfig(voxel_size=-0.1)
    with pytest.raises(ConfigError, match="local_maps.max_voxels_per_cell"):
        LocalMapConfig(max_voxels_per_cell=0)
