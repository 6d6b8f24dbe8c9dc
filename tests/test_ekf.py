"""EKF-SLAM core against dense reference formulas, and its consistency by Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from vorslam import geometry as g
from vorslam.ekf import (
    EKF,
    EKFConfig,
    constant_motion_noise,
    motion_noise,
    proportional_motion_noise,
)


def random_filter(rng: np.random.Generator, n: int, capacity: int = 4) -> EKF:
    """A filter with n features and a random SPD covariance."""
    ekf = EKF(rng.normal(size=3), np.diag([0.01, 0.02, 0.003]), capacity=capacity)
    for _ in range(n):
        z = np.array([rng.uniform(0.5, 3), rng.uniform(-2, 2), rng.uniform(-3, 3)])
        ekf.augment(z, np.diag([1e-3, 2e-3, 1e-2]))
    a = rng.normal(size=(ekf.dim, ekf.dim)) * 0.01
    ekf.P[:] = ekf.P + a @ a.T + 1e-4 * np.eye(ekf.dim)
    return ekf


def dense_h(ekf: EKF, slots: list[int]) -> np.ndarray:
    """The full observation Jacobian (3m, dim)."""
    h = np.zeros((3 * len(slots), ekf.dim))
    for k, slot in enumerate(slots):
        s = 3 + 3 * slot
        ja, jb = g.relative_jacobians(ekf.x[:3], ekf.x[s : s + 3])
        h[3 * k : 3 * k + 3, 0:3] = ja
        h[3 * k : 3 * k + 3, s : s + 3] = jb
    return h


class TestAgainstDenseFormulas:
    def test_predict(self) -> None:
        rng = np.random.default_rng(1)
        ekf = random_filter(rng, 5)
        x0, p0 = ekf.x.copy(), ekf.P.copy()
        u = np.array([0.2, -0.05, 0.1])
        q = np.diag([1e-4, 2e-4, 3e-4])
        ekf.predict(u, q)
        j1, j2 = g.compose_jacobians(x0[:3], u)
        f = np.eye(ekf.dim)
        f[:3, :3] = j1
        gm = np.zeros((ekf.dim, 3))
        gm[:3] = j2
        expected = f @ p0 @ f.T + gm @ q @ gm.T
        assert np.allclose(ekf.P, expected, atol=1e-14)
        assert np.allclose(ekf.x[:3], g.compose(x0[:3], u))
        assert np.array_equal(ekf.P, ekf.P.T)

    def test_batched_update_equals_joseph_form(self) -> None:
        rng = np.random.default_rng(2)
        ekf = random_filter(rng, 6)
        ids = ekf.ids[[1, 4, 2]]
        slots = [1, 4, 2]
        z_hat, _ = ekf.predict_observations(np.array(slots))
        z = z_hat + rng.normal(size=z_hat.shape) * 0.05
        r = np.stack([np.diag([4e-4, 9e-4, 2e-3])] * 3)
        x0, p0 = ekf.x.copy(), ekf.P.copy()
        h = dense_h(ekf, slots)
        result = ekf.update(ids, z, r)
        r_full = np.zeros((9, 9))
        for k in range(3):
            r_full[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = r[k]
        s = h @ p0 @ h.T + r_full
        w = p0 @ h.T @ np.linalg.inv(s)
        nu = (z - z_hat).ravel()
        nu[2::3] = g.wrap_angle(nu[2::3])
        x_expected = x0 + w @ nu
        ikh = np.eye(ekf.dim) - w @ h
        p_joseph = ikh @ p0 @ ikh.T + w @ r_full @ w.T
        assert np.allclose(ekf.x, x_expected, atol=1e-10)
        assert np.allclose(ekf.P, p_joseph, atol=1e-12)
        assert np.array_equal(ekf.P, ekf.P.T), "P must stay exactly symmetric"
        assert np.linalg.eigvalsh(ekf.P).min() > 0
        assert result.nis == pytest.approx(nu @ np.linalg.solve(s, nu))

    def test_predicted_observation_covariance(self) -> None:
        rng = np.random.default_rng(3)
        ekf = random_filter(rng, 4)
        z_hat, s = ekf.predict_observations()
        for slot in range(4):
            h = dense_h(ekf, [slot])
            assert np.allclose(s[slot], h @ ekf.P @ h.T, atol=1e-14)
            feat = ekf.features()[slot]
            assert np.allclose(z_hat[slot], g.relative(ekf.x[:3], feat))

    def test_augment_cross_covariance(self) -> None:
        rng = np.random.default_rng(4)
        ekf = random_filter(rng, 3)
        x0, p0 = ekf.x.copy(), ekf.P.copy()
        z = np.array([1.5, 0.3, 0.7])
        r = np.diag([1e-3, 2e-3, 5e-3])
        fid = ekf.augment(z, r)
        j1, j2 = g.compose_jacobians(x0[:3], z)
        jx = np.zeros((3, len(x0)))
        jx[:, :3] = j1
        assert np.allclose(ekf.feature(fid), g.compose(x0[:3], z))
        assert np.allclose(ekf.P[-3:, :-3], jx @ p0)
        assert np.allclose(ekf.P[-3:, -3:], jx @ p0 @ jx.T + j2 @ r @ j2.T)
        assert np.array_equal(ekf.P, ekf.P.T)

    def test_update_robot_pose_measurement(self) -> None:
        rng = np.random.default_rng(5)
        ekf = random_filter(rng, 3)
        x0, p0 = ekf.x.copy(), ekf.P.copy()
        meas = x0[:3] + np.array([0.05, -0.02, 0.01])
        r = np.diag([1e-3, 1e-3, 1e-4])
        ekf.update_robot(meas, r)
        h = np.zeros((3, ekf.dim))
        h[:, :3] = np.eye(3)
        w = p0 @ h.T @ np.linalg.inv(h @ p0 @ h.T + r)
        assert np.allclose(ekf.x, x0 + w @ (meas - x0[:3]))
        assert np.allclose(ekf.P, p0 - w @ h @ p0, atol=1e-12)

    def test_distinctness_matches_dense(self) -> None:
        rng = np.random.default_rng(6)
        ekf = random_filter(rng, 4)
        z = np.array([2.0, 0.5, 0.2])
        r = np.diag([1e-3, 1e-3, 1e-2])
        d2 = ekf.distinctness(z, r, np.arange(4))
        j1, j2 = g.compose_jacobians(ekf.x[:3], z)
        new = g.compose(ekf.x[:3], z)
        for slot in range(4):
            b = np.zeros((2, ekf.dim))
            b[:, :3] = j1[:2]
            s = 3 + 3 * slot
            b[:, s : s + 2] -= np.eye(2)
            c = b @ ekf.P @ b.T + j2[:2] @ r @ j2[:2].T
            diff = new[:2] - ekf.x[s : s + 2]
            assert d2[slot] == pytest.approx(diff @ np.linalg.solve(c, diff))


class TestStorage:
    def test_capacity_grows_geometrically_and_keeps_values(self) -> None:
        ekf = EKF(np.zeros(3), np.eye(3) * 1e-4, capacity=2)
        capacities = []
        for k in range(9):
            ekf.augment(np.array([1.0 + k, 0.0, 0.0]), np.eye(3) * 1e-3)
            capacities.append(ekf.capacity)
        assert capacities == [2, 2, 4, 4, 8, 8, 8, 8, 16]
        assert np.allclose(ekf.features()[:, 0], 1.0 + np.arange(9))

    def test_same_result_whatever_the_capacity(self) -> None:
        a = random_filter(np.random.default_rng(7), 5, capacity=1)
        b = random_filter(np.random.default_rng(7), 5, capacity=64)
        assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)

    def test_remove_keeps_ids_and_other_blocks(self) -> None:
        ekf = random_filter(np.random.default_rng(8), 5)
        ids = ekf.ids.tolist()
        p_before = ekf.P.copy()
        victim = ids[1]
        ekf.remove(victim)
        assert ekf.ids.tolist() == [i for i in ids if i != victim]
        assert not ekf.has(victim)
        kept = [k for k in range(18) if k not in (6, 7, 8)]  # feature slot 1 = rows 6..8
        assert np.array_equal(ekf.P, p_before[np.ix_(kept, kept)])
        new_id = ekf.augment(np.array([1.0, 0.0, 0.0]), np.eye(3) * 1e-3)
        assert new_id == max(ids) + 1, "ids are never reused"

    def test_state_dict_round_trip(self) -> None:
        ekf = random_filter(np.random.default_rng(9), 4)
        back = EKF.from_state_dict(ekf.state_dict())
        assert np.array_equal(back.x, ekf.x) and np.array_equal(back.P, ekf.P)
        assert back.ids.tolist() == ekf.ids.tolist() and back.next_id == ekf.next_id

    def test_observing_a_feature_twice_in_one_update_is_refused(self) -> None:
        ekf = random_filter(np.random.default_rng(10), 2)
        fid = ekf.ids[0]
        with pytest.raises(ValueError, match="at most once"):
            ekf.update([fid, fid], np.zeros((2, 3)), np.stack([np.eye(3)] * 2))


class TestMotionNoise:
    def test_constant_is_the_papers(self) -> None:
        q = constant_motion_noise(EKFConfig())
        assert np.allclose(np.sqrt(np.diag(q)), [0.01, 0.01, np.deg2rad(4.0)])

    def test_proportional_grows_with_motion(self) -> None:
        cfg = EKFConfig()
        small = proportional_motion_noise(cfg, np.array([0.01, 0.0, 0.0]))
        large = proportional_motion_noise(cfg, np.array([1.0, 0.0, 0.5]))
        assert np.all(np.diag(large) > np.diag(small))
        assert np.all(np.diag(small) >= np.array([cfg.floor_xy, cfg.floor_xy,
                                                  cfg.floor_theta]) ** 2)

    def test_auto_picks_by_log_kind(self) -> None:
        cfg = EKFConfig()
        u = np.array([0.5, 0.0, 0.2])
        assert np.allclose(motion_noise(cfg, u, simulated=True), constant_motion_noise(cfg))
        assert np.allclose(motion_noise(cfg, u, simulated=False),
                           proportional_motion_noise(cfg, u))


def run_monte_carlo(q_filter_scale: float, runs: int, steps: int, seed: int) -> np.ndarray:
    """Average robot NEES per step over Monte Carlo runs of a point-feature world.

    A robot drives a circle among 12 corner features; odometry noise and observation
    noise are drawn from the models the filter assumes (except ``q_filter_scale``, which
    scales the filter's process-noise std to test that over-confidence is detected).
    Association is known (the oracle).
    """
    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    features = np.column_stack((6 * np.cos(angles), 6 * np.sin(angles), angles + np.pi))
    sigma_u = np.array([0.01, 0.01, np.deg2rad(1.0)])
    q_true = np.diag(sigma_u**2)
    q_filter = q_true * q_filter_scale**2
    r = np.diag([0.01**2, 0.01**2, np.deg2rad(1.5) ** 2])
    r_chol = np.sqrt(np.diag(r))
    u_true = np.array([0.2, 0.0, 0.2 / 4.0])  # circle of radius 4 m
    nees = np.zeros((runs, steps))
    for run in range(runs):
        truth = np.array([4.0, 0.0, np.pi / 2])
        ekf = EKF(truth.copy(), np.diag([1e-12, 1e-12, 1e-12]), capacity=16)
        known: dict[int, int] = {}
        for k in range(steps):
            u_noisy = u_true + rng.normal(size=3) * sigma_u
            truth = g.compose(truth, u_true)
            ekf.predict(u_noisy, q_filter)
            ids, zs, rs = [], [], []
            new = []
            for i, f in enumerate(features):
                z_true = g.relative(truth, f)
                if np.hypot(z_true[0], z_true[1]) > 5.0 or z_true[0] < 0:
                    continue
                z = z_true + rng.normal(size=3) * r_chol
                if i in known:
                    ids.append(known[i])
                    zs.append(z)
                    rs.append(r)
                else:
                    new.append((i, z))
            if ids:
                ekf.update(np.array(ids), np.array(zs), np.array(rs))
            for i, z in new:
                known[i] = ekf.augment(z, r)
            nees[run, k] = ekf.robot_nees(truth)
    return nees.mean(axis=0)


class TestConsistency:
    RUNS = 50
    STEPS = 150

    def band(self) -> tuple[float, float]:
        low, high = chi2.ppf([0.025, 0.975], 3 * self.RUNS)
        return low / self.RUNS, high / self.RUNS

    @pytest.mark.slow
    def test_consistent_with_the_true_noise(self) -> None:
        mean_nees = run_monte_carlo(1.0, self.RUNS, self.STEPS, seed=20)
        low, high = self.band()
        inside = np.mean((mean_nees > low) & (mean_nees < high))
        assert inside >= 0.9, f"average NEES inside the 95% band for only {inside:.0%} of steps"

    @pytest.mark.slow
    def test_too_small_q_is_detected(self) -> None:
        mean_nees = run_monte_carlo(0.3, self.RUNS, self.STEPS, seed=21)
        low, high = self.band()
        inside = np.mean((mean_nees > low) & (mean_nees < high))
        assert inside < 0.9
        assert np.median(mean_nees) > high
