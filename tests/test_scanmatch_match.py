"""scanmatch: recovery of known offsets, failure detection, the kiss-icp voxel pitfall,
Jacobians by finite differences, and the reusable target."""

from __future__ import annotations

import dataclasses
import doctest

import numpy as np
import pytest

import scanmatch
from scanmatch import ICPConfig, Target, match, match_target
from scanmatch._kiss import KissRegistration, KissVoxelMap
from scanmatch._se2 import pose_from_matrix, pose_to_matrix, wrap_angle
from scanmatch.covariance import target_coefficients
from scanmatch.icp import _jacobian, _pair
from scanmatch.synthetic import CELLS, scan, scan_world

SIGMA = 0.01  # range noise, m
# Known source poses relative to the target's sensor: up to 0.2 m and 8 degrees.
OFFSETS = [
    (0.2, 0.0, 0.0),
    (0.0, -0.2, np.deg2rad(8.0)),
    (0.14, 0.14, np.deg2rad(-8.0)),
    (-0.2, 0.05, np.deg2rad(5.0)),
    (-0.1, -0.15, np.deg2rad(-3.0)),
    (0.05, 0.1, np.deg2rad(2.0)),
]


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translational (m) and absolute rotational (rad) error."""
    return (float(np.hypot(*(estimate[:2] - truth[:2]))),
            abs(float(wrap_angle(estimate[2] - truth[2]))))


@pytest.mark.parametrize("cell", ["corner", "corridor", "cluttered"])
def test_recovers_known_offsets(cell: str) -> None:
    walls, sensor = CELLS[cell]
    rng = np.random.default_rng(11)
    for offset in OFFSETS:
        true_pose = sensor + np.asarray(offset)
        target = scan_world(walls, sensor, rng, sigma=SIGMA)
        source = scan(walls, true_pose, rng, sigma=SIGMA)
        result = match(source, target, initial_guess=sensor)
        assert result.failure is None, (cell, offset, result.failure)
        translation, rotation = pose_error(result.pose, true_pose)
        assert translation <= 0.005, (cell, offset, translation)
        assert rotation <= np.deg2rad(0.2), (cell, offset, np.rad2deg(rotation))
        assert result.converged and not result.degenerate
        assert result.inlier_ratio > 0.8
        # The residual noise it reports is the simulated one (range noise across walls).
        assert 0.5 * SIGMA < result.sigma_source < 1.5 * SIGMA


def test_covariance_is_symmetric_positive_definite() -> None:
    rng = np.random.default_rng(2)
    for cell in ("corner", "corridor", "cluttered"):
        walls, sensor = CELLS[cell]
        result = match(scan(walls, sensor + [0.05, 0.0, 0.02], rng), scan_world(walls, sensor, rng),
                       sensor)
        cov = result.covariance
        assert np.array_equal(cov, cov.T)
        assert np.all(np.linalg.eigvalsh(cov) > 0.0)


def test_identical_noise_free_scans_give_identity_and_floored_covariance() -> None:
    # Zero motion and zero noise: nothing to correct, and the covariance must not collapse.
    walls, sensor = CELLS["cluttered"]
    points = scan(walls, sensor)
    config = ICPConfig()
    result = match(points, points, np.zeros(3), config)
    assert result.failure is None
    # Within a hundredth of the noise floor (points near a corner are not exactly on the
    # dominant line their neighbourhood is fitted with, so the balance is at the µm level).
    np.testing.assert_allclose(result.pose, np.zeros(3), atol=0.01 * config.sigma_floor)
    assert result.sigma_source == pytest.approx(config.sigma_floor)
    assert np.all(np.linalg.eigvalsh(result.covariance) > 0.0)


def test_straight_wall_is_degenerate() -> None:
    walls, sensor = CELLS["wall"]
    rng = np.random.default_rng(3)
    result = match(scan(walls, sensor + [0.1, 0.05, 0.03], rng), scan_world(walls, sensor, rng),
                   sensor)
    assert result.degenerate
    assert result.failure == "degenerate"
    assert result.min_eigenvalue < ICPConfig().degenerate_eigenvalue
    # The corner next to it is well constrained (an L corner gives about 1/8).
    walls, sensor = CELLS["corner"]
    corner = match(scan(walls, sensor + [0.1, 0.05, 0.03], rng), scan_world(walls, sensor, rng),
                   sensor)
    assert not corner.degenerate and corner.min_eigenvalue > 0.1


def test_too_few_points() -> None:
    walls, sensor = CELLS["corner"]
    target = scan_world(walls, sensor)
    source = scan(walls, sensor)
    config = ICPConfig()
    few = match(source[: config.min_points - 1], target, sensor, config)
    assert few.failure == "too_few_points"
    assert np.all(np.isnan(few.covariance))
    np.testing.assert_array_equal(few.pose, sensor)
    assert match(source, target[:10], sensor, config).failure == "too_few_points"
    # The threshold is configurable.
    relaxed = dataclasses.replace(config, min_points=10)
    assert match(source[::20], target, sensor, relaxed).failure != "too_few_points"


@pytest.mark.parametrize("offset", [(0.35, 0.0, 0.0), (0.0, 0.0, np.deg2rad(12.0))])
def test_large_correction(offset: tuple[float, float, float]) -> None:
    walls, sensor = CELLS["corner"]
    rng = np.random.default_rng(4)
    true_pose = sensor + np.asarray(offset)
    result = match(scan(walls, true_pose, rng), scan_world(walls, sensor, rng), sensor)
    # Registered correctly, but further from the guess than a refinement may move.
    assert pose_error(result.pose, true_pose)[0] < 0.005
    assert result.failure == "large_correction"
    # Configurable: a looser limit accepts the same registration.
    loose = ICPConfig(max_correction_xy=0.5, max_correction_theta=np.deg2rad(15.0))
    assert match(scan(walls, true_pose, rng), scan_world(walls, sensor, rng), sensor,
                 loose).failure is None


def test_low_inlier_ratio() -> None:
    walls, sensor = CELLS["cluttered"]
    rng = np.random.default_rng(5)
    source = scan(walls, sensor, rng)
    far_away = rng.uniform(-3.0, 3.0, size=(len(source) + 10, 2)) + 20.0
    result = match(np.vstack((source, far_away)), scan_world(walls, sensor, rng), sensor)
    assert result.inlier_ratio < 0.5
    assert result.failure == "low_inlier_ratio"


def test_kiss_voxel_pitfall_raw_adapter_stops_short() -> None:
    """kiss-icp searches only the 27 voxels around a point: with a correspondence distance
    beyond the voxel size it loses the true neighbours silently and ends far off."""
    walls, sensor = CELLS["corner"]
    target = scan_world(walls, sensor)
    true_pose = sensor + np.array([0.3, -0.25, 0.0])           # 0.39 m away from the guess
    source = scan(walls, true_pose)
    registration = KissRegistration(max_iterations=200, convergence=1e-6, max_threads=1)
    errors = {}
    for voxel_size in (0.1, 0.6):
        voxel_map = KissVoxelMap(voxel_size, max_points_per_voxel=int((voxel_size / 0.02) ** 2))
        voxel_map.add_points(target)
        pose, failure = registration.align(source, voxel_map, sensor,
                                           max_correspondence_distance=0.6, kernel=0.6 / 9)
        assert failure is None  # kiss-icp itself reports nothing
        errors[voxel_size] = pose_error(pose, true_pose)[0]
    assert errors[0.6] < 0.005          # voxel >= distance: recovered
    assert errors[0.1] > 0.1            # voxel < distance: silently wrong


def test_kiss_voxel_pitfall_forbidden_by_config() -> None:
    with pytest.raises(ValueError, match="kiss_distance.*27 voxels"):
        ICPConfig(voxel_size=0.1, kiss_distance=0.6)
    ICPConfig(voxel_size=0.6, kiss_distance=0.6)  # equal is allowed


def test_config_rejects_out_of_range_values_naming_the_key() -> None:
    with pytest.raises(ValueError, match="min_inlier_ratio"):
        ICPConfig(min_inlier_ratio=1.5)
    with pytest.raises(ValueError, match="target_noise"):
        ICPConfig(target_noise="guess")
    with pytest.raises(ValueError, match="min_points"):
        ICPConfig(min_points=2.5)


def test_adapter_result_is_planar_and_round_trips() -> None:
    pose = np.array([0.3, -1.2, 2.9])
    np.testing.assert_allclose(pose_from_matrix(pose_to_matrix(pose)), pose)
    walls, sensor = CELLS["cluttered"]
    voxel_map = KissVoxelMap(0.5, 100)
    voxel_map.add_points(scan_world(walls, sensor))
    assert len(voxel_map.points()) > 100
    np.testing.assert_array_equal(voxel_map.points()[:, :2].shape[1], 2)
    registration = KissRegistration(50, 1e-6, 1)
    estimate, failure = registration.align(scan(walls, sensor + [0.05, 0.02, 0.03]), voxel_map,
                                           sensor, 0.5, 0.05)
    assert failure is None
    assert pose_error(estimate, sensor + [0.05, 0.02, 0.03])[0] < 0.02
    empty = KissVoxelMap(0.5, 10)
    assert registration.align(scan(walls, sensor), empty, sensor, 0.5, 0.05)[1] == "empty_target"


def test_pose_jacobian_matches_finite_differences() -> None:
    walls, sensor = CELLS["cluttered"]
    rng = np.random.default_rng(6)
    config = ICPConfig()
    target = Target.from_points(scan_world(walls, sensor, rng), config)
    source = scan(walls, sensor + [0.01, -0.02, 0.01], rng)
    pose = sensor + np.array([0.012, -0.018, 0.011])
    pairs = _pair(source, target, pose, config, config.fine_distance, True, np.zeros(2))
    jac = _jacobian(pairs, pose)
    rows = pairs.inlier
    step = 1e-7
    for axis in range(3):
        delta = np.zeros(3)
        delta[axis] = step
        moved = []
        for sign in (1.0, -1.0):
            p = pose + sign * delta
            c, s = np.cos(p[2]), np.sin(p[2])
            pts = source[rows] @ np.array([[c, -s], [s, c]]).T + p[:2]
            moved.append(np.einsum("ij,ij->i", pairs.normal, pts - pairs.mean))
        numeric = (moved[0] - moved[1]) / (2 * step)
        np.testing.assert_allclose(jac[:, axis], numeric, rtol=1e-6, atol=1e-8)


def test_target_coefficients_match_finite_differences() -> None:
    """The covariance's target term: d residual / d (target point moved along the normal),
    through the centroid and the rotation of the refitted local line."""
    rng = np.random.default_rng(7)
    config = ICPConfig(sigma_floor=0.05)  # wide inlier gate: the neighbour set stays put
    along = np.linspace(-0.15, 0.15, 15)
    points = np.column_stack((along, 0.3 * along + rng.normal(0.0, 0.003, along.size)))
    index = np.array([7])
    source_point = np.array([[0.04, 0.3 * 0.04 + 0.01]])

    def residual(pts: np.ndarray) -> tuple[float, np.ndarray]:
        lines = Target.from_points(pts, config).lines(index)
        return float(lines.normal[0] @ (source_point[0] - lines.mean[0])), lines.normal[0]

    lines = Target.from_points(points, config).lines(index)
    coefficients = target_coefficients(source_point, lines)[0]
    base, normal = residual(points)
    step = 1e-6
    assert lines.count[0] == len(points)
    for slot in range(lines.count[0]):
        moved = points.copy()
        moved[lines.neighbors[0, slot]] += step * lines.normal[0]
        value, moved_normal = residual(moved)
        value *= np.sign(moved_normal @ normal)
        assert (value - base) / step == pytest.approx(coefficients[slot], abs=2e-4)


def test_local_lines_ignore_the_other_wall_at_a_corner() -> None:
    # Points of an L corner, noise-free: the line of a point near the vertex must be its
    # own wall's, not a least-squares compromise between the two walls.
    along = np.arange(0.0, 1.0, 0.02)
    points = np.vstack((np.column_stack((along, np.zeros_like(along))),
                        np.column_stack((np.zeros_like(along[1:]), along[1:]))))
    target = Target.from_points(points, ICPConfig())
    near_vertex = np.array([3, 52])  # (0.06, 0) on the x wall, (0, 0.06) on the y wall
    lines = target.lines(near_vertex)
    assert np.all(lines.is_line)
    np.testing.assert_allclose(np.abs(lines.normal[0]), [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(np.abs(lines.normal[1]), [1.0, 0.0], atol=1e-9)


def test_reusable_target_gives_the_same_result_as_a_fresh_one() -> None:
    walls, sensor = CELLS["corridor"]
    rng = np.random.default_rng(8)
    config = ICPConfig()
    target_points = scan_world(walls, sensor, rng)
    target = Target.from_points(target_points, config)
    for offset in OFFSETS[:3]:
        source = scan(walls, sensor + np.asarray(offset), rng)
        reused = match_target(source, target, sensor, config)
        fresh = match(source, target_points, sensor, config)
        np.testing.assert_allclose(reused.pose, fresh.pose, atol=1e-12)
        np.testing.assert_allclose(reused.covariance, fresh.covariance, rtol=1e-9)
        assert reused.failure == fresh.failure


def test_package_docstring_example_runs() -> None:
    assert doctest.testmod(scanmatch).failed == 0


def _compare_line_kernel(points: np.ndarray, config: ICPConfig) -> int:
    """Fit every point's local line with the compiled kernel and with the array reference;
    assert they are identical; return how many neighbourhoods took the robust (suspect) path."""
    from scipy.spatial import cKDTree

    from scanmatch.target import _dominant_line_inliers, fit_rows, fit_rows_reference

    distances, neighbors = cKDTree(points).query(points, k=config.normal_neighbors,
                                                 distance_upper_bound=config.normal_radius)
    mask = np.isfinite(distances)
    neighbors = np.where(mask, neighbors, 0)
    compiled = fit_rows(points, neighbors, mask, config.sigma_floor, config.max_line_flatness)
    reference = fit_rows_reference(points, neighbors, mask, config.sigma_floor,
                                   config.max_line_flatness)
    names = ("mean", "normal", "tangent", "mask", "along", "along_sq", "count", "is_line",
             "scatter")
    for name, got, want in zip(names, compiled, reference, strict=True):
        # Bit for bit: a 1e-15 difference in a line is amplified by the filter downstream.
        np.testing.assert_array_equal(got, want, err_msg=name)
    robust = _dominant_line_inliers(points[neighbors], mask, config.sigma_floor)
    return int(np.sum(np.any(robust != mask, axis=1)))


def test_compiled_line_fits_match_the_array_reference_on_noisy_corners() -> None:
    # Noisy corridors and corners, so that both the clean and the robust path are taken.
    rng = np.random.default_rng(3)
    points = np.vstack([scan_world(*CELLS[cell], rng) for cell in CELLS])
    assert _compare_line_kernel(points, ICPConfig()) > 0


def test_compiled_line_fits_match_the_array_reference_on_intel_scans(shared_data) -> None:
    from vorslam.io.logs import open_log
    from vorslam.io.options import LogOptions

    reader = open_log(shared_data / "intel" / "intel-910scans-odom.clf", LogOptions())
    points = np.vstack([s.points_robot() for k, s in zip(range(300), reader, strict=False)
                        if k % 30 == 0])
    assert _compare_line_kernel(points, ICPConfig()) > 0


def test_line_kernel_uses_the_reference_constants() -> None:
    from scanmatch import _lines_kernel as kernel
    from scanmatch import target

    assert (kernel.CANDIDATES, kernel.INLIER_GATE, kernel.CLEAN_FLATNESS, kernel.MAD_TO_SIGMA,
            kernel.LMEDS_SMALL_SAMPLE) == (
        target._CANDIDATES, target._INLIER_GATE, target._CLEAN_FLATNESS,
        target._MAD_TO_SIGMA, target._LMEDS_SMALL_SAMPLE)


@pytest.mark.parametrize("cell", ["corner", "cluttered"])
def test_match_without_covariance_gives_the_same_pose(cell: str) -> None:
    walls, sensor = CELLS[cell]
    rng = np.random.default_rng(11)
    target_points = scan_world(walls, sensor, rng)
    source = scan(walls, sensor + np.array([0.05, -0.03, 0.02]), rng)
    full = match(source, target_points, sensor, ICPConfig())
    bare = match(source, target_points, sensor, ICPConfig(), with_covariance=False)
    assert full.failure is None
    np.testing.assert_array_equal(bare.pose, full.pose)
    assert bare.correspondences == full.correspondences and bare.cost == full.cost
    assert np.all(np.isnan(bare.covariance))


@pytest.mark.parametrize("max_distance", [0.05, 0.3, 1.0, 1e-7])
def test_target_nearest_matches_the_kd_tree(max_distance: float) -> None:
    rng = np.random.default_rng(5)
    points = np.vstack([scan_world(*CELLS[cell], rng) for cell in CELLS])
    target = Target.from_points(points, ICPConfig())
    # Queries near the points, far outside the map, and exactly on target points.
    queries = np.vstack((points[rng.integers(0, len(points), 300)]
                         + rng.normal(scale=max_distance, size=(300, 2)),
                         rng.uniform(-50.0, 50.0, size=(100, 2)), points[:20]))
    distance, index = target.tree.query(queries, distance_upper_bound=max_distance)
    expected = np.where(np.isfinite(distance), index, -1)
    got = target.nearest(queries, max_distance)
    np.testing.assert_array_equal(got, expected)
    assert np.any(got >= 0) and np.any(got < 0)


def test_target_nearest_of_an_empty_target_and_a_huge_spread() -> None:
    empty = Target.from_points(np.zeros((0, 2)), ICPConfig())
    np.testing.assert_array_equal(empty.nearest(np.ones((3, 2)), 0.3), [-1, -1, -1])
    # Two points a kilometre apart at a millimetre: too many cells, the tree answers.
    far = Target.from_points(np.array([[0.0, 0.0], [1000.0, 1000.0]]), ICPConfig())
    np.testing.assert_array_equal(far.nearest(np.array([[0.0, 0.0005], [5.0, 5.0],
                                                        [1000.0, 999.9995]]), 0.001),
                                  [0, -1, 1])
