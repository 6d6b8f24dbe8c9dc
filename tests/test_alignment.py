"""SE(2) alignment from paired positions: exact recovery on noiseless pairs (property
test), the first-order covariance against Monte Carlo (with a negative control) and
against a finite-difference Jacobian, and the refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vorslam.alignment import (
    AlignmentConfig,
    AlignmentRefused,
    align_se2,
    align_to_fixes,
    principal_extent,
)
from vorslam.geometry import compose, inverse, transform_points, wrap_angle

finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(tx=finite, ty=finite, theta=st.floats(-math.pi, math.pi), seed=st.integers(0, 2**31))
def test_noiseless_pairs_give_the_transform_exactly(tx, ty, theta, seed):
    rng = np.random.default_rng(seed)
    source = rng.uniform(-20, 20, (int(rng.integers(3, 30)), 2))
    source[0], source[1] = (-15, 0), (15, 0)  # a baseline of at least 30 m
    truth = np.array([tx, ty, theta])
    target = transform_points(truth, source)
    result = align_se2(source, target, rng.uniform(0.05, 2.0, len(source)))
    np.testing.assert_allclose(result.transform[:2], truth[:2], atol=1e-9)
    assert abs(wrap_angle(result.transform[2] - theta)) < 1e-11
    assert result.rms < 1e-9 and result.chi2 < 1e-12
    cov = result.covariance
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0
    # The inverse direction gives the inverse transform.
    back = align_se2(target, source, 1.0)
    np.testing.assert_allclose(compose(back.transform, result.transform), np.zeros(3),
                               atol=1e-9)


def test_collinear_pairs_over_a_baseline_are_enough_in_2d():
    # A straight run: rigid planar motion is fixed by two distinct points.
    source = np.column_stack((np.linspace(0, 20, 11), np.zeros(11)))
    truth = np.array([3.0, -4.0, 2.5])
    result = align_se2(source, transform_points(truth, source), 0.5)
    np.testing.assert_allclose(result.transform, truth, atol=1e-12)
    assert result.baseline == pytest.approx(20.0)
    # sigma(theta) of n points at spacing d: sigma / sqrt(sum (x - mean)^2)
    expected = 0.5 / math.sqrt(np.sum((source[:, 0] - 10.0) ** 2))
    assert math.sqrt(result.covariance[2, 2]) == pytest.approx(expected, rel=1e-12)


def geometry_for_monte_carlo():
    rng = np.random.default_rng(7)
    source = np.column_stack((np.linspace(0, 30, 12), 3 * np.sin(np.linspace(0, 3, 12))))
    sigma = rng.uniform(0.1, 0.8, len(source))
    truth = np.array([12.0, -7.0, 0.9])
    return source, sigma, truth


def test_covariance_matches_monte_carlo():
    source, sigma, truth = geometry_for_monte_carlo()
    clean = transform_points(truth, source)
    rng = np.random.default_rng(11)
    runs = 4000
    estimates = np.empty((runs, 3))
    nees = np.empty(runs)
    chi2 = np.empty(runs)
    for k in range(runs):
        noisy = clean + sigma[:, None] * rng.standard_normal(clean.shape)
        result = align_se2(source, noisy, sigma)
        error = result.transform - truth
        error[2] = wrap_angle(error[2])
        estimates[k] = error
        nees[k] = error @ np.linalg.solve(result.covariance, error)
        chi2[k] = result.chi2
    predicted = align_se2(source, clean, sigma).covariance
    sample = np.cov(estimates.T)
    # Unbiased: the mean error within 4 standard errors of zero.
    assert (np.abs(estimates.mean(axis=0)) < 4 * np.sqrt(np.diag(predicted) / runs)).all()
    # Each standard deviation within 5 % and each correlation within 0.05 of the sample's
    # (4000 runs: the standard error of a sample std is 1.1 %).
    np.testing.assert_allclose(np.sqrt(np.diag(sample)), np.sqrt(np.diag(predicted)),
                               rtol=0.05)
    corr = sample / np.sqrt(np.outer(np.diag(sample), np.diag(sample)))
    corr_predicted = predicted / np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    np.testing.assert_allclose(corr, corr_predicted, atol=0.05)
    # NEES: chi-square(3), mean 3 +- 3 sd of the mean (sqrt(6 / 4000)); the residual is
    # chi-square(2n - 3).
    assert abs(nees.mean() - 3.0) < 3 * math.sqrt(6 / runs)
    dof = 2 * len(source) - 3
    assert abs(chi2.mean() - dof) < 3 * math.sqrt(2 * dof / runs)
    # Negative control: a covariance half as large (or unweighted) fails the same test.
    assert abs((2 * nees).mean() - 3.0) > 3 * math.sqrt(6 / runs)
    unweighted = align_se2(source, clean, float(np.sqrt(np.mean(sigma**2)))).covariance
    assert not np.allclose(np.sqrt(np.diag(sample)), np.sqrt(np.diag(unweighted)), rtol=0.05)


def test_covariance_is_the_inverse_information_of_a_finite_difference_jacobian():
    source, sigma, truth = geometry_for_monte_carlo()
    result = align_se2(source, transform_points(truth, source), sigma)
    step = 1e-6
    columns = []
    for i in range(3):
        delta = np.zeros(3)
        delta[i] = step
        plus = transform_points(result.transform + delta, source).reshape(-1)
        minus = transform_points(result.transform - delta, source).reshape(-1)
        columns.append((plus - minus) / (2 * step))
    jacobian = np.column_stack(columns)
    weight = np.repeat(1.0 / sigma**2, 2)
    expected = np.linalg.inv(jacobian.T @ (weight[:, None] * jacobian))
    np.testing.assert_allclose(result.covariance, expected, rtol=1e-6)


def test_source_sigma_adds_in_quadrature():
    source, sigma, truth = geometry_for_monte_carlo()
    target = transform_points(truth, source)
    both = align_se2(source, target, sigma, source_sigma=0.3)
    combined = align_se2(source, target, np.sqrt(sigma**2 + 0.09))
    np.testing.assert_allclose(both.covariance, combined.covariance, rtol=1e-12)


def test_too_few_or_bunched_pairs_are_refused():
    truth = np.array([1.0, 2.0, 0.3])
    two = np.array([[0.0, 0.0], [10.0, 0.0]])
    with pytest.raises(AlignmentRefused, match="2 paired position.*at least 3"):
        align_se2(two, transform_points(truth, two), 0.1)
    # Two pairs are enough when the configuration allows it.
    result = align_se2(two, transform_points(truth, two), 0.1, AlignmentConfig(min_pairs=2))
    np.testing.assert_allclose(result.transform, truth, atol=1e-12)
    short = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 0.2], [3.0, 0.0]])
    with pytest.raises(AlignmentRefused, match="spread over 3.00 m; at least 5 m"):
        align_se2(short, transform_points(truth, short), 0.1)
    assert align_se2(short, transform_points(truth, short), 0.1,
                     AlignmentConfig(min_baseline=2.5)).pairs == 4
    same = np.tile([[4.0, 4.0]], (5, 1))
    with pytest.raises(AlignmentRefused, match="spread over 0.00 m"):
        align_se2(same, transform_points(truth, same), 0.1, AlignmentConfig(min_baseline=0.0))


def test_bad_inputs_are_value_errors():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 1.0]])
    with pytest.raises(ValueError, match="must both be"):
        align_se2(pts, pts[:2], 0.1)
    with pytest.raises(ValueError, match="sigma > 0"):
        align_se2(pts, pts, 0.0)
    bad = pts.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        align_se2(bad, pts, 0.1)
    with pytest.raises(ValueError, match="min_pairs"):
        from vorslam.params import check_section

        check_section(AlignmentConfig(min_pairs=1), "alignment")


def test_principal_extent():
    assert principal_extent(np.array([[0.0, 0.0], [3.0, 4.0], [1.5, 2.0]])) == pytest.approx(5)
    assert principal_extent(np.zeros((1, 2))) == 0.0
    inverse_pose = inverse(np.array([1.0, 2.0, 0.5]))
    pts = transform_points(inverse_pose, np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 1.0]]))
    assert principal_extent(pts) == pytest.approx(
        principal_extent(np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 1.0]])))


# --------------------------------------------------------------------------- with fixes


def corridor_truth(worlds_dir):
    from vorslam.sim.motion import true_poses
    from vorslam.sim.world import load_world

    world = load_world(worlds_dir / "arched_corridor.geojson")
    poses = true_poses(world.path, world.speed, world.closed, world.laps, steps=300)
    return np.round(np.arange(300) * 0.2, 9), poses[:, :2]


def test_alignment_to_simulated_fixes_is_consistent(worlds_dir):
    from vorslam.fixes import interpolate_fixes
    from vorslam.sim.simulate import FixModel, simulate_fixes

    times, truth = corridor_truth(worlds_dir)
    transform = np.array([5.0, -3.0, 0.6])  # the trajectory's frame in the fixes' frame
    positions = transform_points(inverse(transform), truth)
    model = FixModel(rate=1.0, sigma=0.5)
    rng = np.random.default_rng(5)
    runs = 300
    nees = np.empty(runs)
    nees_all_scans = np.empty(runs)
    for k in range(runs):
        fixes = simulate_fixes(times, truth, model, rng)
        result = align_to_fixes(times, positions, fixes)
        assert result.pairs == len(fixes) == 60  # one pair per fix: the scans at its time
        error = result.transform - transform
        error[2] = wrap_angle(error[2])
        nees[k] = error @ np.linalg.solve(result.covariance, error)
        # Negative control: every scan paired, the fixes' errors counted up to five times.
        at = interpolate_fixes(fixes, times, 2.0)
        every = align_se2(positions[at.valid], at.xy[at.valid], at.sigma[at.valid])
        error = every.transform - transform
        error[2] = wrap_angle(error[2])
        nees_all_scans[k] = error @ np.linalg.solve(every.covariance, error)
    bound = 3 * math.sqrt(6 / runs)
    assert abs(nees.mean() - 3.0) < bound
    assert nees_all_scans.mean() > 3.0 + bound


def test_alignment_to_fixes_with_an_outage_and_sparse_keyframes(worlds_dir):
    from vorslam.sim.simulate import FixModel, TimeWindow, simulate_fixes

    times, truth = corridor_truth(worlds_dir)
    transform = np.array([-2.0, 7.0, -1.2])
    positions = transform_points(inverse(transform), truth)
    # exact fixes, none from 10 s to 50 s: only the first 10 s and last 10 s pair
    model = FixModel(rate=2.0, sigma=0.0, outages=(TimeWindow(10.0, 40.0),))
    fixes = simulate_fixes(times, truth, model, None)
    keyframes = np.arange(0, 300, 7)  # 1.4 s apart: each between its own two fixes
    result = align_to_fixes(times[keyframes], positions[keyframes], fixes)
    np.testing.assert_allclose(result.transform, transform, atol=1e-9)
    inside = (times[keyframes] >= 10.0) & (times[keyframes] < 50.0)
    assert result.pairs == int((~inside).sum()) - 1  # not the keyframe past the last fix
    with pytest.raises(AlignmentRefused, match="at least 3"):
        align_to_fixes(times[:10], positions[:10], fixes.__class__(
            fixes.timestamps[:2], fixes.xy[:2], np.ones(2)))
