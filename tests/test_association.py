"""Gated nearest neighbour, the distinctness test and JCBB, against brute force and by design."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.stats import chi2

from vorslam import geometry as g
from vorslam.association import (
    AssociationConfig,
    JointCompatibility,
    Observations,
    individual_compatibility,
    is_distinct,
    jcbb,
    nearest_neighbour,
)
from vorslam.ekf import EKF

R = np.diag([0.01**2, 0.01**2, np.deg2rad(1.0) ** 2])


def make_map(features: np.ndarray, robot: np.ndarray, robot_cov: np.ndarray,
             feature_cov: float = 1e-6) -> EKF:
    """A filter with known features (tiny covariance) and an uncertain robot."""
    ekf = EKF(np.zeros(3), np.diag([1e-12] * 3))
    for f in features:
        ekf.augment(g.relative(np.zeros(3), f), np.eye(3) * feature_cov)
    ekf.set_robot(robot)
    ekf.P[0:3, 0:3] = robot_cov
    ekf.P[0:3, 3:] = 0.0
    ekf.P[3:, 0:3] = 0.0
    return ekf


def observe(truth: np.ndarray, features: np.ndarray, rng: np.random.Generator) -> Observations:
    z = np.array([g.relative(truth, f) for f in features])
    z = z + rng.normal(size=z.shape) * np.sqrt(np.diag(R))
    m = len(z)
    return Observations(z, np.stack([R] * m), np.array(["concave"] * m), np.full(m, np.pi / 2))


def descriptors(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.array(["concave"] * n), np.full(n, np.pi / 2)


class TestNearestNeighbour:
    def test_picks_the_true_feature_when_the_pose_is_good(self) -> None:
        rng = np.random.default_rng(0)
        features = np.array([[2.0, 0.0, np.pi], [2.0, 1.5, np.pi], [3.0, -1.0, 2.0]])
        truth = np.array([0.0, 0.0, 0.0])
        ekf = make_map(features, truth + [0.01, -0.01, 0.005], np.diag([4e-4, 4e-4, 1e-4]))
        obs = observe(truth, features, rng)
        gating = individual_compatibility(ekf, obs, *descriptors(3), AssociationConfig())
        assigned, conflict = nearest_neighbour(gating)
        assert assigned.tolist() == [0, 1, 2] and not conflict.any()
        for d2 in gating.d2:
            assert np.all(d2 < chi2.ppf(0.99, 3)) and np.all(np.diff(d2) >= 0)

    def test_descriptors_must_be_compatible(self) -> None:
        rng = np.random.default_rng(1)
        features = np.array([[2.0, 0.0, np.pi]])
        ekf = make_map(features, np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]))
        obs = observe(np.zeros(3), features, rng)
        kinds, angles = descriptors(1)
        cfg = AssociationConfig()
        assert len(individual_compatibility(ekf, obs, kinds, angles, cfg).candidates[0]) == 1
        wrong_kind = individual_compatibility(ekf, obs, np.array(["convex"]), angles, cfg)
        assert len(wrong_kind.candidates[0]) == 0
        wrong_angle = individual_compatibility(
            ekf, obs, kinds, angles + cfg.angle_tolerance * 1.5, cfg)
        assert len(wrong_angle.candidates[0]) == 0

    def test_one_observation_per_feature_the_closer_wins(self) -> None:
        features = np.array([[2.0, 0.0, np.pi]])
        ekf = make_map(features, np.zeros(3), np.diag([1e-2, 1e-2, 1e-3]))
        z = np.array([[2.0, 0.02, np.pi], [2.0, 0.15, np.pi]])
        obs = Observations(z, np.stack([R, R]), np.array(["concave"] * 2), np.full(2, np.pi / 2))
        gating = individual_compatibility(ekf, obs, *descriptors(1), AssociationConfig())
        assert gating.nearest().tolist() == [0, 0]
        assigned, conflict = nearest_neighbour(gating)
        assert assigned.tolist() == [0, -1] and conflict.tolist() == [False, True]

    def test_features_out_of_reach_are_not_candidates(self) -> None:
        features = np.array([[30.0, 0.0, np.pi]])
        # A huge robot covariance would gate it; the range prefilter must not look there.
        ekf = make_map(features, np.zeros(3), np.diag([1e3, 1e3, 1.0]))
        obs = Observations(np.array([[2.0, 0.0, np.pi]]), R[None], np.array(["concave"]),
                           np.array([np.pi / 2]))
        gating = individual_compatibility(ekf, obs, *descriptors(1), AssociationConfig())
        assert len(gating.candidates[0]) == 0


class TestDistinctness:
    def test_a_corner_on_top_of_a_feature_is_not_distinct(self) -> None:
        features = np.array([[2.0, 0.0, np.pi]])
        ekf = make_map(features, np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]))
        # phi and kind are ignored: a corner at the same place but facing away still fails.
        distinct, slot = is_distinct(ekf, np.array([2.01, 0.0, 0.0]), R, AssociationConfig())
        assert not distinct and slot == 0
        distinct, slot = is_distinct(ekf, np.array([2.0, 1.0, np.pi]), R, AssociationConfig())
        assert distinct and slot == -1


def brute_force(ekf: EKF, obs: Observations, gating, config: AssociationConfig):
    """Every hypothesis over the individually compatible pairs; the JCBB criterion."""
    joint = JointCompatibility(ekf, obs)
    m = len(obs)
    options = [[-1] + [int(s) for s in gating.candidates[j]] for j in range(m)]
    best = (0, 0.0, [-1] * m)
    for hyp in itertools.product(*options):
        pairs = [(j, s) for j, s in enumerate(hyp) if s >= 0]
        slots = [s for _, s in pairs]
        if len(set(slots)) != len(slots):
            continue
        if not pairs:
            continue
        nis = joint.nis(pairs)
        if nis >= chi2.ppf(config.gate_probability, 3 * len(pairs)):
            continue
        if len(pairs) > best[0] or (len(pairs) == best[0] and nis < best[1]):
            best = (len(pairs), nis, list(hyp))
    return best


class TestJCBB:
    @pytest.mark.parametrize("seed", range(8))
    def test_equals_brute_force(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        # A regular row of look-alike corners 1 m apart and an uncertain robot: many
        # individually compatible pairs, few jointly compatible hypotheses.
        features = np.array([[x, 1.2, -np.pi / 2] for x in np.arange(0.0, 6.0, 1.0)]
                            + [[x, -1.2, np.pi / 2] for x in np.arange(0.5, 6.0, 1.0)])
        truth = np.array([2.0, 0.0, 0.0])
        robot_cov = np.diag([0.35**2, 0.05**2, np.deg2rad(3.0) ** 2])
        estimate = truth + rng.multivariate_normal(np.zeros(3), robot_cov)
        ekf = make_map(features, estimate, robot_cov)
        visible = features[np.abs(features[:, 0] - truth[0]) < 2.2][:5]
        obs = observe(truth, visible, rng)
        cfg = AssociationConfig()
        gating = individual_compatibility(ekf, obs, *descriptors(len(features)), cfg)
        result = jcbb(ekf, obs, gating, cfg)
        pairs, nis, hyp = brute_force(ekf, obs, gating, cfg)
        assert int((result.assigned >= 0).sum()) == pairs
        assert result.nis == pytest.approx(nis, rel=1e-9, abs=1e-12)
        assert result.assigned.tolist() == hyp
        assert not result.truncated

    def test_beats_nn_where_the_pose_is_off_by_most_of_a_pitch(self) -> None:
        """The robot believes it is 0.6 m ahead of where it is. On the wall with a 1 m pitch
        every corner then lies nearer the next feature (NN goes wrong there), on the wall
        with a 2 m pitch nearer the right one: only the true hypothesis is jointly
        compatible with both walls, and JCBB finds it."""
        rng = np.random.default_rng(3)
        top = [[x, 1.2, -np.pi / 2] for x in np.arange(0.0, 8.0, 1.0)]
        bottom = [[x, -1.2, np.pi / 2] for x in np.arange(0.0, 8.0, 2.0)]
        features = np.array(top + bottom)
        truth = np.array([3.0, 0.0, 0.0])
        robot_cov = np.diag([0.4**2, 0.03**2, np.deg2rad(1.0) ** 2])
        ekf = make_map(features, truth + [0.6, 0.0, 0.0], robot_cov)
        visible_idx = np.flatnonzero(np.abs(features[:, 0] - truth[0]) < 2.1)
        obs = observe(truth, features[visible_idx], rng)
        cfg = AssociationConfig()
        gating = individual_compatibility(ekf, obs, *descriptors(len(features)), cfg)
        nn, _ = nearest_neighbour(gating)
        result = jcbb(ekf, obs, gating, cfg)
        assert np.array_equal(result.assigned, visible_idx)
        assert np.mean(nn == visible_idx) < 0.7, "the scenario must defeat NN"

    def test_node_limit_is_reported(self) -> None:
        rng = np.random.default_rng(4)
        features = np.array([[x, 1.2, -np.pi / 2] for x in np.arange(0.0, 6.0, 0.5)])
        truth = np.array([2.0, 0.0, 0.0])
        robot_cov = np.diag([1.0, 0.05**2, 0.01])
        ekf = make_map(features, truth, robot_cov)
        obs = observe(truth, features[2:8], rng)
        cfg = AssociationConfig(jcbb_max_nodes=5)
        gating = individual_compatibility(ekf, obs, *descriptors(len(features)), cfg)
        assert jcbb(ekf, obs, gating, cfg).truncated
