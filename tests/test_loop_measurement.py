"""A loop as a corner observation for the filter: the mean is ⊖(a ⊕ r) and the covariance
matches a Monte Carlo of the anchor and registration errors."""

from __future__ import annotations

import numpy as np

from vorslam.geometry import compose, inverse, wrap_angle
from vorslam.loops.measurement import loop_as_feature_observation


def test_the_observation_and_its_covariance_match_monte_carlo():
    rng = np.random.default_rng(4)
    anchor = np.array([1.5, -0.4, 2.2])
    relative = np.array([0.8, 0.3, -0.6])
    anchor_cov = np.diag([0.02, 0.01, 0.01]) ** 2
    relative_cov = np.diag([0.03, 0.02, 0.015]) ** 2
    z, z_cov = loop_as_feature_observation(anchor, anchor_cov, relative, relative_cov)
    np.testing.assert_allclose(z, inverse(compose(anchor, relative)), atol=1e-12)
    samples = []
    for _ in range(20000):
        a = anchor + rng.multivariate_normal(np.zeros(3), anchor_cov)
        r = relative + rng.multivariate_normal(np.zeros(3), relative_cov)
        d = inverse(compose(a, r)) - z
        d[2] = wrap_angle(d[2])
        samples.append(d)
    empirical = np.cov(np.array(samples).T)
    np.testing.assert_allclose(z_cov, empirical, rtol=0.08, atol=2e-6)
    np.testing.assert_allclose(z_cov, z_cov.T)


def test_without_the_anchor_covariance_only_the_registration_counts():
    anchor = np.array([0.0, 0.0, 0.0])
    relative = np.array([1.0, 0.0, 0.0])
    cov = np.diag([1e-4, 4e-4, 1e-5])
    _, z_cov = loop_as_feature_observation(anchor, None, relative, cov)
    _, z_cov_more = loop_as_feature_observation(anchor, np.eye(3) * 1e-4, relative, cov)
    assert np.all(np.linalg.eigvalsh(z_cov_more - z_cov) > 0)
