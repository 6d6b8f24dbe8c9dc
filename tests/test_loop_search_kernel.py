"""The compiled correlative search against its array-code reference: bit-identical peaks,
scores and node counts on random targets, sources and windows (seeded), with and without
clipped lookups; numpy's pairwise summation order reproduced exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vorslam.geometry import inverse_transform_points
from vorslam.loops._search_kernel import pairwise_sum
from vorslam.loops.search import (
    LikelihoodField,
    SearchWindow,
    correlative_search,
    correlative_search_reference,
)


@pytest.mark.parametrize("n", [1, 7, 8, 9, 31, 127, 128, 129, 150, 257, 1000])
def test_pairwise_sum_is_numpys_row_sum(n: int) -> None:
    rng = np.random.default_rng(n)
    rows = rng.random((20, n)) * rng.exponential(1.0, (20, n))
    expected = rows.sum(axis=1)
    got = np.array([pairwise_sum(row, 0, n) for row in rows])
    np.testing.assert_array_equal(got, expected)


def random_case(rng: np.random.Generator) -> tuple[np.ndarray, LikelihoodField, SearchWindow,
                                                   dict]:
    """A cluttered room of walls and blobs, a noisy partial view of it from a random pose,
    and a window around a perturbed guess."""
    walls = []
    for _ in range(rng.integers(3, 8)):
        start = rng.uniform(-5.0, 5.0, 2)
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        t = np.linspace(0.0, rng.uniform(1.0, 6.0), 120)[:, None]
        walls.append(start + t * direction)
    walls.append(rng.uniform(-5.0, 5.0, (rng.integers(10, 80), 2)))
    target = np.vstack(walls)
    true_pose = np.array([*rng.uniform(-1.0, 1.0, 2), rng.uniform(-0.5, 0.5)])
    source = inverse_transform_points(true_pose, target)
    source = source[rng.random(len(source)) < 0.6][: rng.integers(40, 200)]
    source = source + rng.normal(0.0, 0.02, source.shape)
    guess = true_pose + np.array([*rng.normal(0.0, 0.3, 2), rng.normal(0.0, 0.05)])
    half = np.array([rng.uniform(0.2, 1.5), rng.uniform(0.2, 1.5),
                     math.radians(rng.uniform(0.0, 10.0))])
    window = SearchWindow(guess, half)
    levels = int(rng.integers(1, 4))
    if rng.random() < 0.5:  # the closer's way: a field grown over the region searched
        region = (source.min(axis=0) + guess[:2] - 8.0, source.max(axis=0) + guess[:2] + 8.0)
        field = LikelihoodField(target, 0.05, 0.07, 4, levels, region=region)
    else:  # tight to the target: lookups must be clipped
        field = LikelihoodField(target, 0.05, 0.07, int(rng.integers(2, 5)), levels)
    kwargs = dict(exclusion_xy=float(rng.uniform(0.2, 0.8)),
                  exclusion_theta=math.radians(float(rng.uniform(3.0, 15.0))),
                  ratio_of_interest=float(rng.uniform(0.2, 0.9)),
                  min_score=float(rng.choice([0.0, 0.1, 0.3, 0.6])),
                  max_peaks=int(rng.integers(1, 5)), batch=int(rng.choice([1, 7, 32])))
    return source, field, window, kwargs


@pytest.mark.parametrize("seed", range(12))
def test_compiled_search_equals_the_reference(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    source, field, window, kwargs = random_case(rng)
    step = math.radians(float(rng.choice([0.5, 1.0, 2.0])))
    expected = correlative_search_reference(source, field, window, step, **kwargs)
    got = correlative_search(source, field, window, step, **kwargs)
    np.testing.assert_array_equal(got.scores, expected.scores)
    np.testing.assert_array_equal(got.poses, expected.poses)
    assert got.nodes == expected.nodes and got.headings == expected.headings


def test_compiled_search_finds_several_peaks_like_the_reference() -> None:
    """A periodic corridor: competitors exist, so the exclusion test is exercised."""
    wall = np.column_stack([np.linspace(-10.0, 10.0, 800), np.zeros(800)])
    pilasters = [np.column_stack([np.full(20, x), np.linspace(0.0, 0.4, 20)])
                 for x in np.arange(-9.6, 10.0, 2.4)]
    target = np.vstack([wall] + pilasters)
    visible = target[np.abs(target[:, 0]) < 4.0][::3]
    field = LikelihoodField(target, 0.05, 0.07, 4, 3)
    window = SearchWindow(np.array([0.1, 0.0, 0.0]), np.array([3.0, 0.3, 0.05]))
    expected = correlative_search_reference(visible, field, window, math.radians(1.0),
                                            ratio_of_interest=0.5, max_peaks=4)
    got = correlative_search(visible, field, window, math.radians(1.0),
                             ratio_of_interest=0.5, max_peaks=4)
    assert len(expected.scores) >= 3
    np.testing.assert_array_equal(got.scores, expected.scores)
    np.testing.assert_array_equal(got.poses, expected.poses)
    assert got.nodes == expected.nodes


def scipy_field_levels(points: np.ndarray, resolution: float, sigma: float, factor: int,
                       levels: int, region: tuple[np.ndarray, np.ndarray] | None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The likelihood field's origin and levels ``(L + 1, H, W)`` as built with scipy's
    distance transform and maximum filter (the construction the compiled one replaced)."""
    from scipy.ndimage import distance_transform_edt, maximum_filter

    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if region is not None:
        low_r = np.asarray(region[0]) - 4.0 * sigma
        high_r = np.asarray(region[1]) + 4.0 * sigma
        points = points[np.all((points >= low_r) & (points <= high_r), axis=1)]
    factor = max(int(factor), 2)
    pad = int(math.ceil(4.0 * sigma / resolution)) + 2
    low, high = points.min(axis=0), points.max(axis=0)
    if region is not None:
        extra = factor ** int(levels) * resolution
        low = np.minimum(low, np.asarray(region[0]) - extra)
        high = np.maximum(high, np.asarray(region[1]) + extra)
    origin = low - pad * resolution
    shape = np.ceil((high - origin) / resolution).astype(int) + pad + 1
    cells = np.floor((points - origin) / resolution).astype(int)
    margin = int(math.ceil(8.0 * sigma / resolution)) + 1
    low_cell = np.maximum(cells.min(axis=0) - margin, 0)
    high_cell = np.minimum(cells.max(axis=0) + margin + 1, shape)
    box = (slice(low_cell[0], high_cell[0]), slice(low_cell[1], high_cell[1]))
    free = np.ones(high_cell - low_cell, dtype=bool)
    free[cells[:, 0] - low_cell[0], cells[:, 1] - low_cell[1]] = False
    distance = distance_transform_edt(free) * resolution
    near = distance < 8.0 * sigma
    fine = np.zeros(shape)
    fine_box = np.zeros(free.shape)
    fine_box[near] = np.exp(-0.5 * (distance[near] / sigma) ** 2)
    fine[box] = fine_box
    fine[0, :] = fine[-1, :] = fine[:, 0] = fine[:, -1] = 0.0
    out = [fine]
    for level in range(1, int(levels) + 1):
        size = factor**level
        start = np.maximum(low_cell - (size - 1), 0)
        reach = (slice(start[0], high_cell[0]), slice(start[1], high_cell[1]))
        block = np.zeros(shape)
        block[reach] = maximum_filter(fine[reach], size=size, origin=-(size // 2),
                                      mode="constant", cval=0.0)
        out.append(block)
    return origin, np.array(out)


@pytest.mark.parametrize("seed", range(10))
def test_compiled_field_equals_scipys(seed: int) -> None:
    """Bit-identical fine and coarse levels, with and without a region, for any factor."""
    rng = np.random.default_rng(200 + seed)
    clusters = [rng.normal(rng.uniform(-4.0, 4.0, 2), rng.uniform(0.05, 1.5), (80, 2))
                for _ in range(rng.integers(1, 5))]
    points = np.vstack(clusters)
    resolution = float(rng.choice([0.03, 0.05, 0.1]))
    sigma = float(rng.uniform(0.03, 0.15))
    factor, levels = int(rng.integers(2, 5)), int(rng.integers(0, 4))
    region = None
    if seed % 2:
        centre = rng.uniform(-2.0, 2.0, 2)
        region = (centre - rng.uniform(0.5, 6.0, 2), centre + rng.uniform(0.5, 6.0, 2))
    field = LikelihoodField(points, resolution, sigma, factor, levels, region=region)
    origin, expected = scipy_field_levels(points, resolution, sigma, factor, levels, region)
    np.testing.assert_array_equal(field.origin, origin)
    assert field.shape == expected.shape[1:]
    assert len(field.grids) == levels + 1
    for level in range(levels + 1):
        np.testing.assert_array_equal(field.grids[level].reshape(field.shape),
                                      expected[level])
    assert np.count_nonzero(expected[0]) > 0


@pytest.mark.parametrize("radius", [1, 3, 8, 100])
def test_squared_distance_within_a_radius_is_exact(radius: int) -> None:
    """Against brute force on a sparse random grid: the minimum squared cell distance
    where it is below radius², inf elsewhere."""
    from vorslam.loops._search_kernel import squared_distance_within

    rng = np.random.default_rng(radius)
    occupied = rng.random((37, 53)) < 0.01
    occupied[5, 7] = True
    got = squared_distance_within(occupied, radius)
    filled = np.argwhere(occupied)
    cells = np.indices(occupied.shape).reshape(2, -1).T
    brute = ((cells[:, None, :] - filled[None, :, :]) ** 2).sum(axis=2).min(axis=1)
    brute = brute.reshape(occupied.shape).astype(float)
    brute[brute >= radius**2] = np.inf
    assert np.isfinite(brute).any() and (radius == 100 or np.isinf(brute).any())
    np.testing.assert_array_equal(got, brute)


def fresh_submap(closer, candidate: int, current: int) -> np.ndarray:
    """The submap built from scratch from the closer's keyframes and poses (no cache)."""
    from vorslam.geometry import relative, transform_points
    from vorslam.loops.closer import voxel_subsample

    poses = closer.graph.poses
    parts = [transform_points(relative(poses[candidate], poses[k]),
                              closer._keyframes[k].points_robot)
             for k in closer._submap_members(candidate, current)]
    return voxel_subsample(np.concatenate(parts), closer.config.submap_voxel)


def test_cached_submap_equals_a_fresh_one_and_follows_moved_keyframes() -> None:
    """The submap cache returns the same object for the same keyframes at the same poses,
    and a rebuilt submap, equal to one built from scratch, once a member keyframe moves
    (by as little as 1e-12 m) or the candidate does."""
    from vorslam.geometry import compose
    from vorslam.loops import LoopCloser, LoopConfig

    rng = np.random.default_rng(21)
    closer = LoopCloser(LoopConfig(enabled=False, min_separation_steps=5,
                                   min_separation_distance=1.0))
    pose = np.zeros(3)
    for k in range(60):
        increment = np.array([0.3, 0.0, 0.05])
        pose = compose(pose, increment) if k else pose
        closer.add_scan(k, pose, np.eye(3) * 0.01, rng.uniform(-4.0, 4.0, (200, 2)),
                        increment, np.eye(3) * 1e-4)
    current = closer.num_keyframes - 1
    candidate = 3
    members = closer._submap_members(candidate, current)
    assert len(members) > 3 and candidate in members
    first = closer._cached_submap(candidate, current)
    np.testing.assert_array_equal(first[0], fresh_submap(closer, candidate, current))
    assert closer._cached_submap(candidate, current) is first
    for moved in (members[-1], candidate):
        closer.graph.set_pose(moved, closer.graph.poses[moved] + [1e-12, 0.0, 0.0])
        again = closer._cached_submap(candidate, current)
        assert again is not first
        np.testing.assert_array_equal(again[0], fresh_submap(closer, candidate, current))
        first = again
    closer.graph.set_pose(members[-1], closer.graph.poses[members[-1]] + [0.5, 0.2, 0.1])
    moved = closer._cached_submap(candidate, current)[0]
    np.testing.assert_array_equal(moved, fresh_submap(closer, candidate, current))
    assert not np.array_equal(moved, first[0])


def test_a_reused_icp_target_registers_like_a_fresh_one() -> None:
    """The cached submap's Target has lines fitted by earlier registrations; a later one
    gives bit-identically what a fresh Target gives (its lines do not depend on which
    were fitted before)."""
    from scanmatch import Target, match_target
    from vorslam.loops import LoopConfig

    rng = np.random.default_rng(31)
    t = np.linspace(0.0, 6.0, 400)
    room = np.vstack([np.column_stack([t, 0 * t]), np.column_stack([0 * t, t * 0.7]),
                      np.column_stack([t, 0 * t + 4.2]),
                      np.column_stack([3.0 + 0.3 * np.cos(t), 2.0 + 0.3 * np.sin(t)])])
    room = room + rng.normal(0.0, 0.01, room.shape)
    config = LoopConfig().icp_config()
    used = Target(room, config)
    for guess in ([0.3, 0.2, 0.05], [1.5, 1.0, -0.1], [2.0, 2.0, 0.2]):
        scan = inverse_transform_points(np.array(guess), room[rng.random(len(room)) < 0.3])
        match_target(scan, used, np.array(guess) + 0.05, config)
    truth = np.array([1.0, 0.5, 0.1])
    scan = inverse_transform_points(truth, room[::3]) + rng.normal(0.0, 0.01, (len(room[::3]), 2))
    fresh_result = match_target(scan, Target(room, config), truth + [0.1, -0.05, 0.03], config)
    used_result = match_target(scan, used, truth + [0.1, -0.05, 0.03], config)
    assert fresh_result.failure is None
    np.testing.assert_array_equal(used_result.pose, fresh_result.pose)
    np.testing.assert_array_equal(used_result.covariance, fresh_result.covariance)
    assert used_result.correspondences == fresh_result.correspondences


def test_pose_arithmetic_on_arrays_is_the_per_pose_arithmetic() -> None:
    """compose(after, inverse(before)) on (K, 3) arrays equals it row by row, bit for bit
    (the loop event's corrections are computed on the arrays)."""
    from vorslam.geometry import compose, inverse

    rng = np.random.default_rng(41)
    after = rng.uniform([-50.0, -50.0, -4.0], [50.0, 50.0, 4.0], (3000, 3))
    before = after + rng.normal(0.0, [0.3, 0.3, 0.05], after.shape)
    rows = np.array([compose(after[k], inverse(before[k])) for k in range(len(after))])
    np.testing.assert_array_equal(compose(after, inverse(before)), rows)


@pytest.mark.parametrize("mode", ["min", "graph", "pose"])
def test_relative_covariances_at_once_equal_candidate_by_candidate(mode: str) -> None:
    """The stacked computation of the candidates' covariances equals the per-candidate
    reference bit for bit, on a chain with a loop edge (graph paths of both kinds)."""
    from vorslam.geometry import compose
    from vorslam.loops import LoopCloser, LoopConfig
    from vorslam.loops.graph import LOOP

    rng = np.random.default_rng(51)
    closer = LoopCloser(LoopConfig(enabled=False, search_covariance=mode))
    pose = np.zeros(3)
    for k in range(80):
        increment = rng.normal([0.3, 0.0, 0.08], [0.05, 0.02, 0.05])
        pose = compose(pose, increment) if k else pose
        cov = np.diag(rng.uniform(0.001, 0.05, 3))
        closer.add_scan(k, pose, cov, np.zeros((0, 2)), increment,
                        np.diag(rng.uniform(1e-5, 1e-3, 3)))
    current = closer.num_keyframes - 1
    closer._add_edge(2, current - 3, np.array([0.1, 0.2, 0.3]), np.eye(3) * 1e-3, LOOP)
    closer._tree = None
    candidates = list(range(0, current - 2))
    pose_cov = np.diag([0.02, 0.03, 0.004])
    expected = closer._relative_covariances_each(current, candidates, pose_cov)
    got = closer._relative_covariances(current, candidates, pose_cov)
    assert list(got) == list(expected)
    assert sum(v is not None for v in expected.values()) > 5
    for node in candidates:
        if expected[node] is None:
            assert got[node] is None
        else:
            np.testing.assert_array_equal(got[node], expected[node])


def test_reversed_edge_covariance_cache_equals_the_inversion() -> None:
    """The cached covariance of an inverted edge is J Σ Jᵀ of its measurement (J of the
    inverse), computed once; the propagation tree reads it for edges walked backwards."""
    from vorslam.geometry import compose, inverse_jacobian
    from vorslam.loops import LoopCloser, LoopConfig

    rng = np.random.default_rng(61)
    closer = LoopCloser(LoopConfig(enabled=False))
    pose = np.zeros(3)
    for k in range(30):
        increment = rng.normal([0.4, 0.0, 0.1], [0.05, 0.02, 0.05])
        pose = compose(pose, increment) if k else pose
        closer.add_scan(k, pose, np.eye(3) * 0.01, np.zeros((0, 2)), increment,
                        np.diag(rng.uniform(1e-5, 1e-3, 3)))
    # From the last keyframe every path runs backwards along the odometry edges.
    tree = closer._full_tree(closer.num_keyframes - 1)
    assert len(tree.nodes) > 3
    assert len(closer._edge_cov_reversed) >= len(tree.nodes) - 1
    for edge, cached in list(closer._edge_cov_reversed.items()):
        jac = inverse_jacobian(closer.graph.edge_z[edge])
        np.testing.assert_array_equal(cached, jac @ closer._edge_cov[edge] @ jac.T)
        assert closer._reversed_edge_cov(edge) is cached
