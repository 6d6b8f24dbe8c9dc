"""The analytic Jacobians of the corner covariance against finite differences.

Three links of the chain ``ranges -> (rho, alpha) -> (x, y, phi)``: the line fit with
respect to each range, the vertex and bisector with respect to the two lines, and the
whole extraction (corner with respect to every range of the scan) against the
covariance :func:`segmentation.extract` reports.
"""

from __future__ import annotations

import numpy as np
import pytest

from segmentation import SegmentationConfig, extract
from segmentation.corners import corner_jacobian, intersect
from segmentation.lines import Beams, fit_lines, line_range_jacobian

STEP = 1e-7


def _wall_beams(rng: np.random.Generator, rho: float, alpha: float, n: int,
                half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Beams (angles, ranges) hitting the line (rho, alpha) within half_width rad of its foot."""
    angles = alpha + np.sort(rng.uniform(-half_width, half_width, n))
    ranges = rho / np.cos(angles - alpha)
    return angles, ranges


@pytest.mark.parametrize("seed", range(6))
def test_line_fit_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rho, alpha = rng.uniform(0.5, 5.0), rng.uniform(-np.pi, np.pi)
    angles, ranges = _wall_beams(rng, rho, alpha, int(rng.integers(3, 60)),
                                 rng.uniform(0.05, 1.0))
    ranges = ranges + rng.normal(0.0, 0.01, ranges.shape)
    sigma = rng.uniform(0.005, 0.03, ranges.shape)
    rho_hat, alpha_hat, jac = line_range_jacobian(angles, ranges, sigma)
    numeric = np.empty_like(jac)
    for k in range(len(ranges)):
        up, down = ranges.copy(), ranges.copy()
        up[k] += STEP
        down[k] -= STEP
        r_up, a_up, _ = line_range_jacobian(angles, up, sigma)
        r_dn, a_dn, _ = line_range_jacobian(angles, down, sigma)
        numeric[0, k] = (r_up - r_dn) / (2 * STEP)
        numeric[1, k] = np.angle(np.exp(1j * (a_up - a_dn))) / (2 * STEP)
    np.testing.assert_allclose(jac, numeric, rtol=1e-5, atol=1e-6)
    # and the fit recovers the line it was given (to within the noise)
    assert abs(rho_hat - rho) < 0.05
    assert abs(np.angle(np.exp(1j * (alpha_hat - alpha)))) < 0.1


def test_line_covariance_is_the_propagated_range_noise() -> None:
    rng = np.random.default_rng(7)
    a1, r1 = _wall_beams(rng, 2.0, 0.3, 40, 0.4)
    a2, r2 = _wall_beams(rng, 1.0, 2.0, 25, 0.6)
    angles, ranges = np.r_[a1, a2], np.r_[r1, r2]
    sigma = rng.uniform(0.005, 0.02, ranges.shape)
    first, stop = np.array([0, 40]), np.array([40, 65])
    rho, alpha, cov = fit_lines(Beams.from_polar(angles, ranges, sigma), first, stop)
    for k in range(2):
        part = slice(first[k], stop[k])
        r, a, jac = line_range_jacobian(angles[part], ranges[part], sigma[part])
        assert (r, a) == pytest.approx((rho[k], alpha[k]), abs=1e-12)
        np.testing.assert_allclose(cov[k], jac @ np.diag(sigma[part] ** 2) @ jac.T,
                                   rtol=1e-10, atol=1e-16)
        assert np.all(np.linalg.eigvalsh(cov[k]) > 0)


@pytest.mark.parametrize("seed", range(6))
def test_corner_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    alpha1 = rng.uniform(-np.pi, np.pi)
    alpha2 = alpha1 + rng.choice([-1, 1]) * rng.uniform(0.3, np.pi - 0.3)
    lines = np.array([rng.uniform(0.2, 6.0), alpha1, rng.uniform(0.2, 6.0), alpha2])
    jac = corner_jacobian(*(lines[[k]] for k in range(4)))[0]

    def vertex_and_direction(x: np.ndarray) -> np.ndarray:
        vertex, _ = intersect(*(x[[k]] for k in range(4)))
        # the bisector of u1 = t1, u2 = t2 (signs fixed): its angle
        u = np.array([-np.sin(x[1]) - np.sin(x[3]), np.cos(x[1]) + np.cos(x[3])])
        return np.r_[vertex[0], np.arctan2(u[1], u[0])]

    numeric = np.empty((3, 4))
    for k in range(4):
        up, down = lines.copy(), lines.copy()
        up[k] += STEP
        down[k] -= STEP
        diff = vertex_and_direction(up) - vertex_and_direction(down)
        diff[2] = np.angle(np.exp(1j * diff[2]))
        numeric[:, k] = diff / (2 * STEP)
    np.testing.assert_allclose(jac, numeric, rtol=1e-5, atol=1e-6)


def _room_scan(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A 240° scan from inside the rectangle [-1.5, 2.2] x [-1.2, 1.6] (noisy ranges)."""
    angles = np.linspace(-2 * np.pi / 3, 2 * np.pi / 3, 341)
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        tx = np.where(c >= 0, 2.2 / c, -1.5 / c)
        ty = np.where(s >= 0, 1.6 / s, -1.2 / s)
    ranges = np.minimum(tx, ty)
    return angles, ranges + rng.normal(0.0, 0.01, ranges.shape)


def test_extracted_corner_covariance_matches_end_to_end_finite_differences() -> None:
    """Differentiate the whole extraction numerically, range by range, and propagate."""
    rng = np.random.default_rng(11)
    angles, ranges = _room_scan(rng)
    config = SegmentationConfig(noise_model="sick")
    base = extract((angles, ranges), config)
    assert len(base.corners) == 2
    assert base.skipped == 0
    sigma = base.sigma
    grads = np.zeros((len(base.corners), 3, len(ranges)))
    for k in range(len(ranges)):
        up, down = ranges.copy(), ranges.copy()
        up[k] += STEP
        down[k] -= STEP
        c_up, c_dn = extract((angles, up), config).corners, extract((angles, down), config).corners
        assert len(c_up) == len(c_dn) == len(base.corners)
        diff = c_up.features - c_dn.features
        diff[:, 2] = np.angle(np.exp(1j * diff[:, 2]))
        grads[:, :, k] = diff / (2 * STEP)
    for m in range(len(base.corners)):
        numeric_cov = grads[m] @ np.diag(sigma**2) @ grads[m].T
        np.testing.assert_allclose(base.corners.cov[m], numeric_cov, rtol=1e-4, atol=1e-12)
