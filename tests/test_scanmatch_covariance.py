"""scanmatch covariance calibration by Monte Carlo: mean NEES inside the 95 % chi-square
band, both source and target noisy (independent range noise), over three geometries."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from scanmatch import ICPConfig, match
from scanmatch._se2 import wrap_angle
from scanmatch.synthetic import CELLS, scan, scan_world

SIGMA = 0.01       # range noise of both scans, m
TRIALS = 200


def nees_study(cell: str, config: ICPConfig, trials: int, seed: int) -> tuple[np.ndarray, dict]:
    """NEES of ``trials`` registrations of a noisy scan onto another noisy scan of ``cell``,
    from a random pose up to 0.2 m and 8 degrees away; returns the NEES and failures."""
    walls, sensor = CELLS[cell]
    rng = np.random.default_rng(seed)
    nees, failures = [], {}
    for _ in range(trials):
        target = scan_world(walls, sensor, rng, sigma=SIGMA)
        offset = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2),
                           np.deg2rad(rng.uniform(-8.0, 8.0))])
        true_pose = sensor + offset
        source = scan(walls, true_pose, rng, sigma=SIGMA)
        result = match(source, target, sensor, config)
        if result.failure is not None:
            failures[result.failure] = failures.get(result.failure, 0) + 1
            continue
        cov = result.covariance
        assert np.array_equal(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0.0)
        error = result.pose - true_pose
        error[2] = wrap_angle(error[2])
        nees.append(float(error @ np.linalg.solve(cov, error)))
    return np.array(nees), failures


def band(n: int) -> tuple[float, float]:
    """95 % band of the mean of n chi-square(3) values."""
    low, high = chi2.ppf([0.025, 0.975], 3 * n) / n
    return float(low), float(high)


@pytest.mark.slow
@pytest.mark.parametrize("cell", ["corner", "corridor", "cluttered"])
def test_mean_nees_inside_chi2_band(cell: str) -> None:
    nees, failures = nees_study(cell, ICPConfig(), TRIALS, seed=2024)
    assert not failures, failures
    low, high = band(len(nees))
    assert low <= float(np.mean(nees)) <= high, (cell, float(np.mean(nees)), (low, high))


@pytest.mark.slow
def test_plain_hessian_estimate_is_over_confident() -> None:
    """Why the target's noise is modelled: the plain sigma² (JᵀJ)⁻¹ with sigma² from the
    residuals misses it (and the correlation it puts between neighbouring residuals) and
    its NEES lies far above the band — about 1.3-1.6x too small in sigma."""
    nees, failures = nees_study("cluttered", ICPConfig(target_noise="none"), 100, seed=7)
    assert not failures
    assert float(np.mean(nees)) > 1.5 * band(len(nees))[1]


def test_median_equals_numpy_median_for_odd_and_even_counts() -> None:
    from scanmatch.covariance import median

    rng = np.random.default_rng(4)
    for n in range(1, 200):
        values = np.abs(rng.normal(size=n))
        assert median(values) == float(np.median(values))
    assert median(np.array([3.0, 1.0, 2.0, 2.0])) == 2.0
