"""SE(2) geometry: algebraic identities on random poses and Jacobians against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from vorslam import geometry as g

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
angle = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
poses = st.tuples(finite, finite, angle).map(np.array)


def pose_close(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    diff = np.asarray(a) - np.asarray(b)
    diff[..., 2] = g.wrap_angle(diff[..., 2])
    return bool(np.all(np.abs(diff) <= tol * (1 + np.abs(np.asarray(a)))))


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central differences of ``f`` at ``x``; angle outputs wrapped so jumps do not leak in."""
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(f(x), dtype=float)
    jac = np.zeros((f0.size, x.size))
    for i in range(x.size):
        step = np.zeros_like(x)
        step[i] = eps
        diff = np.asarray(f(x + step)) - np.asarray(f(x - step))
        if f0.size == 3:
            diff[2] = g.wrap_angle(diff[2])
        jac[:, i] = diff.ravel() / (2 * eps)
    return jac


class TestWrap:
    def test_range_is_half_open_at_minus_pi(self) -> None:
        assert g.wrap_angle(np.pi) == pytest.approx(np.pi)
        assert g.wrap_angle(-np.pi) == pytest.approx(np.pi)
        assert g.wrap_angle(3 * np.pi) == pytest.approx(np.pi)
        assert g.wrap_angle(0.0) == 0.0

    @given(angle)
    def test_wrapped_angle_is_equivalent_and_in_range(self, a: float) -> None:
        w = g.wrap_angle(a)
        assert -np.pi < w <= np.pi
        assert np.cos(w) == pytest.approx(np.cos(a), abs=1e-9)
        assert np.sin(w) == pytest.approx(np.sin(a), abs=1e-9)

    def test_arrays_elementwise(self) -> None:
        a = np.array([0.0, 4.0, -4.0, 7 * np.pi])
        w = g.wrap_angle(a)
        assert w.shape == a.shape
        assert np.allclose(np.exp(1j * w), np.exp(1j * a))


class TestIdentities:
    @given(poses)
    def test_compose_with_inverse_is_identity(self, a: np.ndarray) -> None:
        assert pose_close(g.compose(a, g.inverse(a)), np.zeros(3), 1e-9)
        assert pose_close(g.compose(g.inverse(a), a), np.zeros(3), 1e-9)

    @given(poses, poses, poses)
    def test_compose_is_associative(self, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
        left = g.compose(g.compose(a, b), c)
        right = g.compose(a, g.compose(b, c))
        assert pose_close(left, right, 1e-9)

    @given(poses, poses)
    def test_relative_is_inverse_then_compose(self, a: np.ndarray, b: np.ndarray) -> None:
        assert pose_close(g.relative(a, b), g.compose(g.inverse(a), b), 1e-9)
        assert pose_close(g.compose(a, g.relative(a, b)), b, 1e-9)

    @given(poses)
    def test_points_round_trip(self, a: np.ndarray) -> None:
        pts = np.array([[0.0, 0.0], [1.0, 2.0], [-3.0, 0.5]])
        back = g.inverse_transform_points(a, g.transform_points(a, pts))
        assert np.allclose(back, pts, atol=1e-9)

    def test_transform_points_matches_compose(self) -> None:
        rng = np.random.default_rng(3)
        pose = rng.normal(size=3)
        pts = rng.normal(size=(7, 2))
        composed = g.compose(pose, np.column_stack((pts, np.zeros(7))))
        assert np.allclose(g.transform_points(pose, pts), composed[:, :2])

    def test_matrix_round_trip_and_product(self) -> None:
        rng = np.random.default_rng(4)
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert pose_close(g.matrix_to_pose(g.pose_to_matrix(a)), a)
        product = g.matrix_to_pose(g.pose_to_matrix(a) @ g.pose_to_matrix(b))
        assert pose_close(product, g.compose(a, b))

    def test_quaternion_round_trip(self) -> None:
        theta = np.linspace(-3.1, 3.1, 13)
        assert np.allclose(g.quaternion_to_yaw(g.yaw_to_quaternion(theta)), theta)

    def test_stacks_broadcast(self) -> None:
        rng = np.random.default_rng(5)
        a = rng.normal(size=(4, 3))
        b = rng.normal(size=3)
        stacked = g.compose(a, b)
        for k in range(4):
            assert pose_close(stacked[k], g.compose(a[k], b))


class TestJacobians:
    @pytest.mark.parametrize("seed", range(5))
    def test_compose(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        a, b = rng.normal(size=3) * [3, 3, 2], rng.normal(size=3) * [3, 3, 2]
        j1, j2 = g.compose_jacobians(a, b)
        assert np.allclose(j1, numeric_jacobian(lambda x: g.compose(x, b), a), atol=1e-7)
        assert np.allclose(j2, numeric_jacobian(lambda x: g.compose(a, x), b), atol=1e-7)

    @pytest.mark.parametrize("seed", range(5))
    def test_inverse(self, seed: int) -> None:
        a = np.random.default_rng(seed).normal(size=3) * [3, 3, 2]
        assert np.allclose(g.inverse_jacobian(a), numeric_jacobian(g.inverse, a), atol=1e-7)

    @pytest.mark.parametrize("seed", range(5))
    def test_relative(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        a, b = rng.normal(size=3) * [3, 3, 2], rng.normal(size=3) * [3, 3, 2]
        ja, jb = g.relative_jacobians(a, b)
        assert np.allclose(ja, numeric_jacobian(lambda x: g.relative(x, b), a), atol=1e-7)
        assert np.allclose(jb, numeric_jacobian(lambda x: g.relative(a, x), b), atol=1e-7)

    def test_transform_points(self) -> None:
        rng = np.random.default_rng(9)
        pose = rng.normal(size=3)
        pts = rng.normal(size=(3, 2)) * 4
        j_pose, j_point = g.transform_points_jacobians(pose, pts)
        for k in range(3):
            num_pose = numeric_jacobian(lambda x, k=k: g.transform_points(x, pts[k])[0], pose)
            num_pt = numeric_jacobian(lambda p: g.transform_points(pose, p)[0], pts[k])
            assert np.allclose(j_pose[k], num_pose, atol=1e-7)
            assert np.allclose(j_point, num_pt, atol=1e-7)

    def test_stacked_jacobians_match_single(self) -> None:
        rng = np.random.default_rng(11)
        a = rng.normal(size=(5, 3))
        b = rng.normal(size=(5, 3))
        ja, jb = g.relative_jacobians(a, b)
        for k in range(5):
            sa, sb = g.relative_jacobians(a[k], b[k])
            assert np.allclose(ja[k], sa) and np.allclose(jb[k], sb)


def test_compose_with_covariance_matches_monte_carlo() -> None:
    """First-order covariance of a ⊕ b against the spread of sampled compositions (small
    noise, where first order holds)."""
    rng = np.random.default_rng(3)
    a, b = np.array([1.0, -2.0, 0.7]), np.array([0.8, 0.3, -0.4])
    cov_a = np.diag([0.01**2, 0.02**2, np.radians(0.5) ** 2])
    cov_b = np.diag([0.015**2, 0.005**2, np.radians(0.3) ** 2])
    pose, cov = g.compose_with_covariance(a, cov_a, b, cov_b)
    np.testing.assert_allclose(pose, g.compose(a, b))
    samples = g.compose(rng.multivariate_normal(a, cov_a, 20000),
                      rng.multivariate_normal(b, cov_b, 20000))
    np.testing.assert_allclose(np.cov(samples.T), cov, rtol=0.05, atol=1e-7)


def test_single_pose_paths_are_the_stacked_arithmetic_bit_for_bit() -> None:
    """The scalar fast paths for one pose (compose, relative, inverse and the Jacobians)
    give exactly what the array code gives for the same pose in a stack of one (bytes
    compared: signed zeros too)."""

    def same(x: np.ndarray, y: np.ndarray) -> None:
        assert x.shape == y.shape
        assert np.ascontiguousarray(x).tobytes() == np.ascontiguousarray(y).tobytes(), (x, y)

    rng = np.random.default_rng(12)
    poses = rng.uniform([-60.0, -60.0, -4.0], [60.0, 60.0, 4.0], (400, 3))
    poses[:8, 2] = [np.pi, -np.pi, 0.0, -0.0, np.pi / 2, 1e-300, 3.0e3, -np.pi + 1e-15]
    poses[8, :2] = 0.0
    others = rng.uniform([-60.0, -60.0, -4.0], [60.0, 60.0, 4.0], (400, 3))
    for a, b in zip(poses, others, strict=True):
        same(g.inverse(a), g.inverse(a[None])[0])
        same(g.inverse_jacobian(a), g.inverse_jacobian(a[None])[0])
        for fn in (g.compose_jacobians, g.relative_jacobians):
            single, stacked = fn(a, b), fn(a[None], b[None])
            for s_part, t_part in zip(single, stacked, strict=True):
                same(s_part, t_part[0])
                assert s_part.shape == (3, 3)
        same(g.compose(a, b), g.compose(a[None], b[None])[0])
        same(g.relative(a, b), g.relative(a[None], b[None])[0])
