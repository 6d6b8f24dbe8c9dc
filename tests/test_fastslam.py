"""The particle filters' building blocks: weights and resampling, the unscented transform,
the Gaussian proposals and feature updates, the persistent map and paths, the ES moves.

Every expectation is analytic, a Monte Carlo estimate or a brute-force reference."""

from __future__ import annotations

import gc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from vorslam.fastslam import (
    Landmark,
    PathNode,
    PersistentMap,
    UnscentedWeights,
    effective_sample_size,
    needs_resampling,
    normalise_log_weights,
    systematic_resample,
    unscented_transform,
)
from vorslam.fastslam.evolution import adaptive_probability, evolve
from vorslam.fastslam.gaussian import (
    LOG_2PI,
    Matched,
    block_diagonal,
    feature_init_ekf,
    feature_init_unscented,
    feature_update_ekf,
    feature_update_unscented,
    gaussian_log_likelihood,
    linearised_prediction,
    linearised_proposal,
    mahalanobis_small,
    observation_log_likelihood,
    unscented_prediction,
    unscented_proposal,
)
from vorslam.fastslam.unscented import psd_sqrt, sigma_points, weighted_mean
from vorslam.geometry import compose, relative, wrap_angle


def random_spd(rng: np.random.Generator, d: int, scale: float = 1.0) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T + 0.1 * np.eye(d))


# ---------------------------------------------------------------------- weights
def test_effective_sample_size_analytic() -> None:
    assert effective_sample_size(np.zeros(8)) == pytest.approx(8.0)
    assert effective_sample_size(np.log([1.0, 1e-300, 1e-300])) == pytest.approx(1.0)
    assert effective_sample_size(np.log([0.5, 0.5, 1e-300, 1e-300])) == pytest.approx(2.0)
    w = np.array([0.1, 0.2, 0.3, 0.4])
    assert effective_sample_size(np.log(w) + 123.0) == pytest.approx(1.0 / np.sum(w**2))


def test_resampling_triggers_only_below_the_threshold() -> None:
    """Weights built to put N_eff just above and just below 0.6 N."""
    n = 10
    for target, expected in ((6.05, False), (5.95, True)):
        # Two groups: k particles of weight a, n - k of weight b; solve for the ratio.
        k = 5
        ratios = np.linspace(1.0, 50.0, 200001)
        a = ratios / (k * ratios + (n - k))
        b = 1.0 / (k * ratios + (n - k))
        n_eff = 1.0 / (k * a**2 + (n - k) * b**2)
        r = ratios[np.argmin(np.abs(n_eff - target))]
        w = np.r_[np.full(k, r), np.ones(n - k)]
        log_w = np.log(w / w.sum())
        assert effective_sample_size(log_w) == pytest.approx(target, abs=1e-3)
        assert needs_resampling(log_w, 0.6) is expected
    assert not needs_resampling(np.zeros(n), 1.0 - 1e-9)  # uniform: N_eff = N
    assert not needs_resampling(np.log([1.0, 1e-300]), 0.0)  # threshold 0: never


def test_log_weights_stay_normalised_and_finite_with_extreme_likelihoods() -> None:
    log_w = np.array([-1e6, -1e6 - 800.0, -3e5, -np.inf, -1e6 + 1e-3])
    out = normalise_log_weights(log_w)
    assert np.isfinite(out[[0, 1, 2, 4]]).all() and out[3] == -np.inf
    assert np.exp(out).sum() == pytest.approx(1.0, abs=1e-12)
    assert out[2] == pytest.approx(0.0)  # the only survivor holds all the weight
    # A particle 800 nats behind is not NaN but a finite, hugely negative log weight.
    assert out[1] == pytest.approx(-1e6 - 800.0 + 3e5)
    survivors = systematic_resample(out, np.random.default_rng(0))
    assert (survivors == 2).all()
    with pytest.raises(ValueError, match="zero weight"):
        normalise_log_weights(np.full(3, -np.inf))
    with pytest.raises(ValueError, match="NaN"):
        normalise_log_weights(np.array([0.0, np.nan]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-30.0, 30.0), min_size=1, max_size=40), st.integers(0, 2**31))
def test_systematic_resampling_copies_floor_or_ceil_of_n_w(values, seed) -> None:
    log_w = np.asarray(values)
    n = len(log_w)
    w = np.exp(normalise_log_weights(log_w))
    survivors = systematic_resample(log_w, np.random.default_rng(seed))
    assert len(survivors) == n and np.all(np.diff(survivors) >= 0)
    counts = np.bincount(survivors, minlength=n)
    assert np.all(counts >= np.floor(n * w - 1e-9)) and np.all(counts <= np.ceil(n * w + 1e-9))
    assert counts[np.argmax(w)] >= 1


# ---------------------------------------------------------------------- small algebra
def test_mahalanobis_small_matches_numpy_and_flags_indefinite() -> None:
    rng = np.random.default_rng(1)
    for d in (2, 3):
        cov = np.array([random_spd(rng, d) for _ in range(50)])
        nu = rng.normal(size=(50, d))
        d2, logdet = mahalanobis_small(nu, cov)
        solved = np.linalg.solve(cov, nu[..., None])[..., 0]
        assert np.allclose(d2, np.einsum("ni,ni->n", nu, solved))
        assert np.allclose(logdet, np.linalg.slogdet(cov)[1])
        ll, _ = gaussian_log_likelihood(nu, cov)
        assert np.allclose(ll, -0.5 * (d2 + logdet + d * LOG_2PI))
    bad = np.diag([1.0, -1.0, 1.0])
    d2, _ = mahalanobis_small(np.ones((1, 3)), bad[None])
    assert d2[0] == np.inf
    assert gaussian_log_likelihood(np.ones((1, 3)), bad[None])[0][0] == -np.inf


def test_block_diagonal() -> None:
    rng = np.random.default_rng(2)
    blocks = rng.normal(size=(4, 3, 3, 3))
    out = block_diagonal(blocks)
    for n in range(4):
        expected = np.zeros((9, 9))
        for j in range(3):
            expected[3 * j:3 * j + 3, 3 * j:3 * j + 3] = blocks[n, j]
        assert np.array_equal(out[n], expected)


# ---------------------------------------------------------------------- unscented
@pytest.mark.parametrize("alpha,beta,kappa", [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0),
                                              (1e-2, 0.0, 0.0), (2.0, 3.0, 5.0)])
def test_unscented_transform_is_exact_for_a_linear_map(alpha, beta, kappa) -> None:
    rng = np.random.default_rng(3)
    for dim, out_dim in ((3, 3), (3, 5), (4, 2)):
        weights = UnscentedWeights(dim, alpha, beta, kappa)
        a = rng.normal(size=(out_dim, dim))
        b = rng.normal(size=out_dim)
        mean = rng.normal(size=dim)
        cov = random_spd(rng, dim, 0.3)
        y_mean, y_cov, cross = unscented_transform(lambda x, a=a, b=b: x @ a.T + b, mean, cov,
                                                   weights)
        assert np.allclose(y_mean, a @ mean + b, atol=1e-9 * max(1.0, 1.0 / alpha**2))
        assert np.allclose(y_cov, a @ cov @ a.T, rtol=1e-7, atol=1e-9)
        assert np.allclose(cross, cov @ a.T, rtol=1e-7, atol=1e-9)


def test_unscented_weights_sum_and_angles_wrap() -> None:
    w = UnscentedWeights(3, 0.5, 2.0, 1.0)
    assert w.mean_weights.sum() == pytest.approx(1.0)
    assert w.cov_weights.sum() == pytest.approx(1.0 + 1.0 - 0.25 + 2.0)
    # A heading near ±π: the mean of the identity map is the heading itself, not 0.
    mean = np.array([0.0, 0.0, np.pi - 0.01])
    cov = np.diag([0.01, 0.01, 0.05])
    y_mean, y_cov, _ = unscented_transform(lambda x: x, mean, cov, UnscentedWeights(3),
                                           angles_in=(2,), angles_out=(2,))
    assert wrap_angle(y_mean[2] - mean[2]) == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(y_cov, cov)
    points = sigma_points(mean, cov, UnscentedWeights(3), (2,))
    assert np.all(np.abs(points[:, 2]) <= np.pi)
    assert weighted_mean(points, UnscentedWeights(3).mean_weights, (2,))[2] == pytest.approx(
        mean[2])


def test_psd_sqrt_of_singular_covariances() -> None:
    cov = np.array([np.diag([1.0, 0.0, 4.0]), np.zeros((3, 3)),
                    random_spd(np.random.default_rng(4), 3)])
    root = psd_sqrt(cov)
    assert np.allclose(root @ np.swapaxes(root, -1, -2), cov)


# ---------------------------------------------------------------------- proposals
def _one_feature_case(rng, pose_cov, feature_cov=None, noise=None):
    """A robot prior, one feature, and an observation drawn from the exact model."""
    pose_mean = np.array([[1.0, 2.0, 0.3]])
    feature = np.array([3.0, 3.5, 1.0])
    true_pose = pose_mean[0] + psd_sqrt(pose_cov) @ rng.normal(size=3)
    noise = np.diag([0.02, 0.02, 0.03]) ** 2 if noise is None else noise
    feature_cov = np.diag([1e-4, 1e-4, 1e-4]) if feature_cov is None else feature_cov
    z = relative(true_pose, feature) + psd_sqrt(noise) @ rng.normal(size=3)
    matched = Matched(z[None], noise[None], np.ones((1, 1), dtype=bool),
                      feature[None, None], feature_cov[None, None])
    return pose_mean, pose_cov[None], matched


def _posterior_by_importance_sampling(pose_mean, pose_cov, matched, samples=400000, seed=5):
    """Mean, covariance and evidence of p(x | z) by sampling the prior (brute force)."""
    rng = np.random.default_rng(seed)
    x = pose_mean[0] + rng.normal(size=(samples, 3)) @ psd_sqrt(pose_cov[0]).T
    feature, fcov = matched.feature_mean[0, 0], matched.feature_cov[0, 0]
    # The feature's own uncertainty enters as extra noise seen from each sample.
    _, h_f = __import__("vorslam.geometry", fromlist=["relative_jacobians"]).relative_jacobians(
        x, feature)
    s = h_f @ fcov @ np.swapaxes(h_f, -1, -2) + matched.noise[0]
    nu = matched.z[0] - relative(x, feature)
    nu[:, 2] = wrap_angle(nu[:, 2])
    ll, _ = gaussian_log_likelihood(nu, s)
    w = np.exp(ll - ll.max())
    w_sum = w.sum()
    mean = (w[:, None] * x).sum(axis=0) / w_sum
    dev = x - mean
    cov = (w[:, None, None] * dev[:, :, None] * dev[:, None, :]).sum(axis=0) / w_sum
    evidence = np.log(w_sum / samples) + ll.max()
    return mean, cov, evidence


def test_linearised_proposal_is_the_exact_posterior_when_nearly_linear() -> None:
    """A small prior (the model is nearly linear over it): the FastSLAM 2.0 proposal and
    its weight factor match the brute-force posterior and evidence."""
    rng = np.random.default_rng(6)
    pose_mean, pose_cov, matched = _one_feature_case(rng, np.diag([0.03, 0.03, 0.01]) ** 2)
    proposal = linearised_proposal(pose_mean, pose_cov, matched)
    mean, cov, evidence = _posterior_by_importance_sampling(pose_mean, pose_cov, matched)
    std = np.sqrt(np.diag(cov))
    assert np.all(np.abs(proposal.mean[0] - mean) < 0.05 * std + 1e-4)
    assert np.allclose(proposal.cov[0], cov, rtol=0.05, atol=0.02 * std.max() ** 2)
    assert proposal.log_likelihood[0] == pytest.approx(evidence, abs=0.02)
    assert np.all(np.linalg.eigvalsh(proposal.cov[0]) > 0)


@pytest.mark.slow
def test_iterated_unscented_proposal_relinearises_where_the_observation_puts_the_pose() -> None:
    """A wide heading prior (strongly nonlinear) and a precise corner: iterating the
    sigma-point update brings the proposal mean to the brute-force posterior mean, the
    single pass leaves a large bias."""
    rng = np.random.default_rng(7)
    prior = np.diag([0.3, 0.3, np.deg2rad(25.0)]) ** 2
    errors = {1: [], 8: []}
    for trial in range(6):
        pose_mean, pose_cov, matched = _one_feature_case(rng, prior, noise=np.diag(
            [0.01, 0.01, np.deg2rad(1.0)]) ** 2)
        mean, cov, _ = _posterior_by_importance_sampling(pose_mean, pose_cov, matched,
                                                         seed=trial)
        std = np.sqrt(np.diag(cov))
        for iterations in errors:
            proposal = unscented_proposal(pose_mean, pose_cov, matched, UnscentedWeights(3),
                                          iterations)
            diff = proposal.mean[0] - mean
            diff[2] = wrap_angle(diff[2])
            errors[iterations].append(np.max(np.abs(diff) / std))
            assert np.all(np.linalg.eigvalsh(proposal.cov[0]) >= 0)
    assert np.median(errors[8]) < 0.5, errors
    assert np.median(errors[8]) < 0.5 * np.median(errors[1]), errors


def test_proposals_ignore_masked_observations_and_agree_when_linear() -> None:
    rng = np.random.default_rng(8)
    pose_mean, pose_cov, matched = _one_feature_case(rng, np.diag([0.02, 0.02, 0.005]) ** 2)
    # Add a second, masked-out observation with garbage values: nothing may change.
    garbage = Matched(np.vstack((matched.z, [50.0, -20.0, 3.0])),
                      np.concatenate((matched.noise, np.eye(3)[None]), axis=0),
                      np.array([[True, False]]),
                      np.concatenate((matched.feature_mean, np.full((1, 1, 3), 9.0)), axis=1),
                      np.concatenate((matched.feature_cov, np.eye(3)[None, None]), axis=1))
    for propose in (lambda m: linearised_proposal(pose_mean, pose_cov, m),
                    lambda m: unscented_proposal(pose_mean, pose_cov, m, UnscentedWeights(3), 3)):
        one, two = propose(matched), propose(garbage)
        assert np.allclose(one.mean, two.mean) and np.allclose(one.cov, two.cov)
        assert one.log_likelihood == pytest.approx(two.log_likelihood)
    lin = linearised_proposal(pose_mean, pose_cov, matched)
    uns = unscented_proposal(pose_mean, pose_cov, matched, UnscentedWeights(3), 1)
    assert np.allclose(lin.mean, uns.mean, atol=1e-4)
    assert lin.log_likelihood == pytest.approx(uns.log_likelihood, abs=0.01)
    # Nothing associated: the prediction is the proposal and the factor is 1.
    none = Matched(matched.z, matched.noise, np.zeros((1, 1), dtype=bool),
                   matched.feature_mean, matched.feature_cov)
    for proposal in (linearised_proposal(pose_mean, pose_cov, none),
                     unscented_proposal(pose_mean, pose_cov, none, UnscentedWeights(3), 3)):
        assert np.array_equal(proposal.mean, pose_mean) and proposal.log_likelihood[0] == 0.0


def test_predictions_agree_with_monte_carlo() -> None:
    rng = np.random.default_rng(9)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 2.9]])
    increment = np.array([0.2, 0.05, 0.1])
    noise = np.diag([0.01, 0.01, np.deg2rad(4.0)]) ** 2
    samples = increment + rng.normal(size=(200000, 3)) @ np.sqrt(noise)
    for method in ("linear", "unscented"):
        if method == "linear":
            mean, cov = linearised_prediction(poses, increment, noise)
        else:
            mean, cov = unscented_prediction(poses, increment, noise, UnscentedWeights(3))
        for n in range(2):
            moved = compose(poses[n], samples)
            diff = moved - mean[n]
            diff[:, 2] = wrap_angle(diff[:, 2])
            assert np.all(np.abs(diff.mean(axis=0)) < 0.012 * np.sqrt(np.diag(cov[n])))
            # x ⊕ u is affine in u: both predictions are exact; compare in units of the
            # standard deviations (Monte Carlo error of a correlation: ~0.002 here).
            scale = 1.0 / np.sqrt(np.diag(cov[n]))
            assert np.allclose(np.cov(diff.T) * np.outer(scale, scale),
                               cov[n] * np.outer(scale, scale), atol=0.012)


def test_unscented_feature_update_and_init_equal_the_ekf_ones() -> None:
    """The observation is affine in the feature (and the new feature in z) for a known
    pose: the unscented and EKF versions coincide."""
    rng = np.random.default_rng(10)
    p = 20
    pose = np.column_stack((rng.normal(size=(p, 2)), rng.uniform(-np.pi, np.pi, p)))
    mean = pose + np.column_stack((rng.normal(0, 2, (p, 2)), rng.uniform(-np.pi, np.pi, p)))
    mean[:, 2] = wrap_angle(mean[:, 2])
    cov = np.array([random_spd(rng, 3, 1e-3) for _ in range(p)])
    noise = np.array([random_spd(rng, 3, 1e-4) for _ in range(p)])
    z = relative(pose, mean) + rng.normal(0, 0.01, (p, 3))
    ekf = feature_update_ekf(pose, mean, cov, z, noise)
    uns = feature_update_unscented(pose, mean, cov, z, noise, UnscentedWeights(3))
    assert np.allclose(ekf[0], uns[0], atol=1e-9) and np.allclose(ekf[1], uns[1], atol=1e-12)
    assert np.all(np.linalg.eigvalsh(ekf[1]) > 0)
    assert np.all(np.trace(ekf[1], axis1=1, axis2=2) < np.trace(cov, axis1=1, axis2=2))
    new_ekf = feature_init_ekf(pose, z, noise)
    new_uns = feature_init_unscented(pose, z, noise, UnscentedWeights(3))
    assert np.allclose(new_ekf[0], new_uns[0]) and np.allclose(new_ekf[1], new_uns[1])


def test_feature_update_is_consistent_by_monte_carlo() -> None:
    """NEES of the updated feature over many draws ≈ 3 (the update is honest)."""
    rng = np.random.default_rng(11)
    trials = 3000
    pose = np.tile([0.5, -0.2, 0.7], (trials, 1))
    prior_cov = np.tile(np.diag([0.05, 0.05, 0.05]) ** 2, (trials, 1, 1))
    truth = np.array([2.5, 1.5, -2.0])
    mean = truth + rng.normal(size=(trials, 3)) * 0.05
    noise = np.tile(np.diag([0.02, 0.01, 0.03]) ** 2, (trials, 1, 1))
    z = relative(pose, truth) + rng.normal(size=(trials, 3)) * [0.02, 0.01, 0.03]
    new_mean, new_cov = feature_update_ekf(pose, mean, prior_cov, z, noise)
    err = new_mean - truth
    err[:, 2] = wrap_angle(err[:, 2])
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(new_cov, err[..., None])[..., 0])
    low, high = chi2.ppf([0.005, 0.995], 3 * trials) / trials
    assert low < nees.mean() < high


# ---------------------------------------------------------------------- persistent map
def _landmark(x: float) -> Landmark:
    return Landmark.make(np.array([x, 0.0, 0.0]), np.eye(3), "concave", 1.5, 0.01, 0, 0)


def test_child_map_shares_unchanged_features_and_changes_do_not_leak() -> None:
    parent = PersistentMap().set_many({i: _landmark(i) for i in range(100)})
    child = parent.set(42, _landmark(-1.0))
    for i in range(100):
        if i != 42:
            assert child.get(i) is parent.get(i)
    assert parent.get(42).mean[0] == 42.0 and child.get(42).mean[0] == -1.0
    # A second child from the same parent sees neither the first child's change ...
    sibling = parent.set(7, _landmark(-7.0))
    assert sibling.get(42) is parent.get(42) and child.get(7) is parent.get(7)
    # ... and most of the tree is shared: only the path to one leaf was copied.
    assert child.shares_nodes_with(parent) >= 2
    assert len(child) == len(parent) == 100
    # Landmarks are immutable: an in-place change cannot leak either.
    with pytest.raises(ValueError):
        parent.get(3).mean[0] = 5.0
    with pytest.raises(AttributeError):
        parent.get(3).angle = 0.0


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 5000), st.integers()), max_size=60),
       st.lists(st.tuples(st.integers(0, 40000), st.integers()), max_size=30))
def test_persistent_map_behaves_like_a_dict(first, second) -> None:
    model = dict(first)
    m = PersistentMap()
    for key, value in first:
        m = m.set(key, value)
    batch = dict(second)
    m2 = m.set_many(batch)
    model2 = {**model, **batch}
    assert len(m) == len(model) and len(m2) == len(model2)
    assert list(m.items()) == sorted(model.items())
    assert list(m2.items()) == sorted(model2.items())
    for key in list(model2) + [1, 9999, 123456]:
        assert m2.get(key) == model2.get(key)
        assert m.get(key) == model.get(key)
    # Balanced: every key's leaf at the same depth, log32 of the largest id.
    top = max(model2, default=0)
    assert m2.depth == max(1, int(np.ceil(np.log(top + 1) / np.log(32) - 1e-12)))


def test_persistent_map_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        PersistentMap().set(-1, 1)
    with pytest.raises(ValueError):
        PersistentMap().set(1, None)
    with pytest.raises(ValueError):
        PersistentMap().set_many({3: None})
    assert PersistentMap().get(-5) is None and 3 not in PersistentMap()


def test_paths_share_their_past_and_long_paths_are_freed() -> None:
    root = PathNode((0.0, 0.0, 0.0), 0)
    a = PathNode((1.0, 0.0, 0.0), 1, parent=root)
    b = PathNode((1.1, 0.0, 0.0), 1, parent=root)
    assert a.lineage()[0] is b.lineage()[0] is root
    assert [n.index for n in a.lineage()] == [0, 1]
    node = root
    for k in range(300000):  # deallocating a long chain must not overflow the C stack
        node = PathNode((float(k), 0.0, 0.0), k, parent=node)
    assert len(node.lineage()) == 300001
    del node
    gc.collect()


# ---------------------------------------------------------------------- evolution
def test_adaptive_probabilities_follow_eq_19() -> None:
    fitness = np.array([0.1, 0.2, 0.3, 1.0])  # mean 0.4, max 1.0
    pc = adaptive_probability(fitness, 0.85, 0.65, decreasing=True)
    assert pc[:3] == pytest.approx([0.85] * 3)  # below the mean
    assert pc[3] == pytest.approx(0.65)  # the fittest
    pm = adaptive_probability(np.array([0.4, 0.7, 1.0, 0.1]), 0.1, 0.001, decreasing=False,
                              population=fitness)
    assert pm == pytest.approx([0.001, 0.001 + 0.099 * 0.5, 0.1, 0.1])
    flat = adaptive_probability(np.ones(3), 0.85, 0.65, decreasing=True)
    assert flat == pytest.approx([0.85] * 3)


def test_evolution_moves_toward_the_likelihood_and_keeps_the_rest() -> None:
    """Particles scattered around the pose that explains a precise observation: rounds of
    ES raise the mean fitness; with both probabilities zero nothing moves."""
    rng = np.random.default_rng(12)
    true_pose = np.array([0.0, 0.0, 0.0])
    features = np.array([[2.0, 1.0, 0.5], [1.5, -1.0, -2.0]])
    n = 60
    z = relative(true_pose, features)
    noise = np.tile(np.diag([0.01, 0.01, 0.02]) ** 2, (2, 1, 1))
    matched = Matched(z, noise, np.ones((n, 2), dtype=bool), np.tile(features, (n, 1, 1)),
                      np.tile(np.eye(3) * 1e-6, (n, 2, 1, 1)))
    poses = true_pose + rng.normal(size=(n, 3)) * [0.05, 0.05, 0.02]
    start = observation_log_likelihood(poses, matched).mean()
    frozen = evolve(poses, matched, rng, (0.0, 0.0), (0.0, 0.0), np.array([0.01, 0.01, 0.01]))
    assert np.array_equal(frozen.poses, poses) and not frozen.moved.any()
    for _ in range(30):
        result = evolve(poses, matched, rng, (0.85, 0.65), (0.5, 0.3),
                        np.array([0.005, 0.005, 0.003]))
        poses = result.poses
    assert result.crossovers_tried > 0 and result.mutations_tried > 0
    assert observation_log_likelihood(poses, matched).mean() > start + 50.0
