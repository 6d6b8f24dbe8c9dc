"""Map joining (vorslam.mapjoin): the joined map of two local maps against the full EKF of
the same run, the frame change's Jacobians against finite differences, SPD covariance,
one feature per corner, and the divide-and-conquer order against the sequential one.

The runs are feature-level simulations of the square room (vorslam.sim poses, odometry
and true corners; corners observed with Gaussian noise within range, oracle association),
so the only approximation between the two estimates is the EKF's linearisation.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from vorslam.ekf import EKF
from vorslam.geometry import relative, wrap_angle
from vorslam.mapjoin import (
    JoinConfig,
    MapJoiner,
    join,
    pairable_submap,
    robot_in_world,
    start_local_map,
    transform_jacobians,
    transform_state,
)
from vorslam.sim import load_world
from vorslam.sim.motion import noisy_odometry, odometry_noise, true_poses

OBS_STD = np.array([0.02, 0.02, np.deg2rad(2.0)])
MAX_RANGE = 4.0


def simulate_corners(worlds_dir, steps: int, seed: int, world: str = "square_room.geojson",
                     noise: str = "default"):
    """True poses ``(K, 3)``, odometry increments ``(K-1, 3)`` with their noise ``(3, 3)``,
    the true corners ``(C, 3)`` and per step the observed ``(labels, z (k, 3))``."""
    w = load_world(worlds_dir / world)
    rng = np.random.default_rng(seed)
    odo_rng, obs_rng = rng.spawn(2)
    profile = odometry_noise(noise)
    poses = true_poses(w.path, w.speed, w.closed, w.laps, steps)
    odometry = noisy_odometry(poses, profile, odo_rng)
    increments = relative(odometry[:-1], odometry[1:])
    corners = w.corners.features
    observations = []
    for pose in poses:
        z = relative(pose, corners)
        seen = np.flatnonzero(np.hypot(z[:, 0], z[:, 1]) < MAX_RANGE)
        zn = z[seen] + obs_rng.standard_normal((len(seen), 3)) * OBS_STD
        zn[:, 2] = wrap_angle(zn[:, 2])
        observations.append((seen, zn))
    return poses, increments, np.diag(profile.sigmas**2), corners, observations


def run_ekf(ekf: EKF, increments, q, observations, first: int, last: int,
            label_to_id: dict[int, int]) -> None:
    """Steps ``first..last-1`` (step k observes at pose k after the motion to it)."""
    r = np.diag(OBS_STD**2)
    for k in range(first, last):
        if k > first:
            ekf.predict(increments[k - 1], q)
        labels, z = observations[k]
        known = [j for j, lab in enumerate(labels) if lab in label_to_id]
        if known:
            ids = np.array([label_to_id[labels[j]] for j in known])
            ekf.update(ids, z[known], np.repeat(r[None], len(known), axis=0))
        for j, lab in enumerate(labels):
            if lab not in label_to_id:
                label_to_id[int(lab)] = ekf.augment(z[j], r)


def two_local_maps(worlds_dir, world="square_room.geojson", steps=240, split=120, seed=3):
    poses, inc, q, corners, obs = simulate_corners(worlds_dir, steps, seed, world)
    full = EKF(poses[0], np.zeros((3, 3)))
    full_labels: dict[int, int] = {}
    run_ekf(full, inc, q, obs, 0, steps, full_labels)
    first = EKF(poses[0], np.zeros((3, 3)))
    labels1: dict[int, int] = {}
    run_ekf(first, inc, q, obs, 0, split, labels1)
    # The second local map starts where the first ends: its base is the first's robot.
    second = start_local_map(first_id=first.next_id)
    second.predict(inc[split - 1], q)
    labels2: dict[int, int] = {}
    run_ekf(second, inc, q, obs, split, steps, labels2)
    # run_ekf predicted before step `split` already; it skips the prediction of its first step.
    return full, full_labels, first, labels1, second, labels2, poses


def test_transform_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    base = np.array([1.5, -0.7, 2.4])
    local = rng.normal(size=12) * 3
    jac_base, jac_local = transform_jacobians(base, local)
    eps = 1e-6
    for k in range(3):
        step = np.zeros(3)
        step[k] = eps
        diff = transform_state(base + step, local) - transform_state(base - step, local)
        diff[2::3] = wrap_angle(diff[2::3])
        np.testing.assert_allclose(jac_base[:, k], diff / (2 * eps), atol=1e-7)
    for k in range(len(local)):
        step = np.zeros(len(local))
        step[k] = eps
        diff = transform_state(base, local + step) - transform_state(base, local - step)
        diff[2::3] = wrap_angle(diff[2::3])
        block, col = divmod(k, 3)
        expected = np.zeros(len(local))
        expected[3 * block : 3 * block + 3] = jac_local[block][:, col]
        np.testing.assert_allclose(diff / (2 * eps), expected, atol=1e-7)


# The square room: every corner is in both maps; the corridor: 230 corners, 28 shared.
RUNS = {"square_room": ("square_room.geojson", 240, 120),
        "arched_corridor": ("arched_corridor.geojson", 300, 150)}


@pytest.fixture(scope="module", params=sorted(RUNS))
def joined_run(request, worlds_dir):
    world, steps, split = RUNS[request.param]
    full, full_labels, first, labels1, second, labels2, poses = two_local_maps(
        worlds_dir, world, steps, split)
    result = join(first, second)
    return full, full_labels, first, labels1, second, labels2, world, result


def test_join_equals_the_full_ekf_within_its_covariance(joined_run) -> None:
    full, full_labels, first, labels1, second, labels2, world, result = joined_run
    joined = result.map
    assert set(labels1) & set(labels2), "the two local maps must share corners"
    nees = []
    for label, fid in full_labels.items():
        jid = labels1[label] if label in labels1 else result.ids[labels2[label]]
        err = joined.feature(jid) - full.feature(fid)
        err[2] = wrap_angle(err[2])
        nees.append(err @ np.linalg.solve(full.feature_covariance(fid), err))
    nees = np.array(nees)
    # Two estimates of one map from the same data: their difference is a small fraction
    # of the map's own uncertainty (an independent estimate would give NEES ~ 3).
    assert nees.max() < 0.1, nees
    # The robot at the end, too, and the covariances agree.
    err = joined.robot - full.robot
    err[2] = wrap_angle(err[2])
    assert err @ np.linalg.solve(full.robot_covariance, err) < 0.5
    # The joint covariance of robot and map, whitened by the full EKF's: the two filters
    # linearise at different points, so it is not the identity, but within a third of it
    # (without the base pose's correlations the corridor's smallest eigenvalue is 0.49).
    labels = sorted(full_labels)
    full_idx = np.r_[0:3, np.concatenate([3 + 3 * full.slot(full_labels[lab]) + np.arange(3)
                                          for lab in labels])]
    joined_idx = np.r_[0:3, np.concatenate([
        3 + 3 * joined.slot(labels1[lab] if lab in labels1 else result.ids[labels2[lab]])
        + np.arange(3) for lab in labels])]
    lower = np.linalg.cholesky(full.P[np.ix_(full_idx, full_idx)])
    whitened = np.linalg.solve(lower, np.linalg.solve(
        lower, joined.P[np.ix_(joined_idx, joined_idx)]).T)
    eigenvalues = np.linalg.eigvalsh(0.5 * (whitened + whitened.T))
    assert 0.75 < eigenvalues.min() and eigenvalues.max() < 1.33, eigenvalues[[0, -1]]


def _map_nees(ekf: EKF, ids_of: dict[int, int], corners: np.ndarray) -> tuple[float, int]:
    """Joint NEES of the whole map against the true corners (the errors of a map are
    correlated through the robot, so only the joint one is chi-square(3n))."""
    labels = sorted(ids_of)
    idx = np.concatenate([3 + 3 * ekf.slot(ids_of[lab]) + np.arange(3) for lab in labels])
    err = ekf.x[idx] - corners[labels].ravel()
    err[2::3] = wrap_angle(err[2::3])
    return float(err @ np.linalg.solve(ekf.P[np.ix_(idx, idx)], err)), len(idx)


def test_joined_map_is_as_consistent_as_the_full_ekf(worlds_dir, joined_run) -> None:
    full, full_labels, first, labels1, second, labels2, world, result = joined_run
    corners = load_world(worlds_dir / world).corners.features
    joined_ids = {lab: labels1[lab] if lab in labels1 else result.ids[labels2[lab]]
                  for lab in full_labels}
    nees, dof = _map_nees(result.map, joined_ids, corners)
    full_nees, _ = _map_nees(full, full_labels, corners)
    assert nees < chi2.ppf(0.99, dof)
    assert abs(nees - full_nees) < 0.05 * full_nees


def test_join_covariance_is_spd_and_symmetric(joined_run) -> None:
    result = joined_run[-1]
    P = result.map.P
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0.0
    np.linalg.cholesky(P)


def test_a_feature_seen_in_both_maps_appears_once(joined_run) -> None:
    full, full_labels, first, labels1, second, labels2, world, result = joined_run
    shared = set(labels1) & set(labels2)
    expected_pairs = {(labels2[lab], labels1[lab]) for lab in shared}
    assert set(result.pairs) == expected_pairs
    assert result.map.num_features == len(set(labels1) | set(labels2)) == full.num_features
    assert len(set(result.map.ids.tolist())) == result.map.num_features
    for lab in shared:
        assert result.ids[labels2[lab]] == labels1[lab]
    for lab in set(labels2) - set(labels1):
        assert result.ids[labels2[lab]] == labels2[lab]


def test_join_into_an_empty_map_is_the_frame_change(joined_run) -> None:
    second = joined_run[4]
    base = np.array([2.0, -1.0, 0.8])
    base_cov = np.diag([0.01, 0.02, 0.003])
    empty = EKF(base, base_cov)
    result = join(empty, second)
    np.testing.assert_allclose(result.map.x, wrap_angle_state(transform_state(base, second.x)),
                               atol=1e-12)
    _, cov = robot_in_world([empty, second])
    np.testing.assert_allclose(result.map.robot_covariance, cov, atol=1e-12)
    assert result.pairs == []


def wrap_angle_state(x: np.ndarray) -> np.ndarray:
    out = x.copy()
    out[2::3] = wrap_angle(out[2::3])
    return out


def test_clashing_ids_get_fresh_ones(joined_run) -> None:
    first = joined_run[2]
    other = start_local_map()  # ids from 0: they clash with the first map's
    other.augment(np.array([50.0, 50.0, 0.0]), np.eye(3) * 1e-3)
    result = join(first, other)
    new_id = result.ids[0]
    assert new_id not in first.ids and result.map.has(new_id)


def test_tree_order_equals_sequential(worlds_dir) -> None:
    poses, inc, q, corners, obs = simulate_corners(worlds_dir, 320, seed=5)
    maps, starts = [], [0, 80, 160, 240, 320]
    next_id = 0
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        if a == 0:
            ekf = EKF(poses[0], np.zeros((3, 3)))
        else:
            ekf = start_local_map(first_id=next_id)
            ekf.predict(inc[a - 1], q)
        run_ekf(ekf, inc, q, obs, a, b, {})
        next_id = ekf.next_id
        maps.append(ekf)
    sequential, tree = MapJoiner("sequential"), MapJoiner("tree")
    for ekf in maps:
        sequential.add(ekf)
        tree.add(ekf)
    assert len(sequential.maps) == 1 and len(tree.maps) == 1
    assert tree.joins == sequential.joins == 3
    a, b = sequential.maps[0], tree.maps[0]
    assert a.num_features == b.num_features
    common = [i for i in a.ids if b.has(i)]
    assert len(common) == a.num_features
    for fid in common:
        err = a.feature(fid) - b.feature(fid)
        err[2] = wrap_angle(err[2])
        assert err @ np.linalg.solve(a.feature_covariance(fid), err) < 0.1
    # Chaining the maps' robots without joining them is dead reckoning between the maps: a
    # weaker estimate of the same pose, which the joined one must agree with and improve on.
    pose, cov = robot_in_world(maps)
    err = a.robot - pose
    err[2] = wrap_angle(err[2])
    assert err @ np.linalg.solve(cov, err) < chi2.ppf(0.99, 3)
    assert np.linalg.eigvalsh(cov - a.robot_covariance).min() > -1e-9


def test_join_config_gate_rejects_far_pairs(joined_run) -> None:
    first, second = joined_run[2], joined_run[4]
    result = join(first, second, config=JoinConfig(max_distance=0.0))
    assert result.pairs == []
    assert result.map.num_features == first.num_features + second.num_features


def test_robot_joined_on_the_pairable_submap_equals_the_whole_join(joined_run) -> None:
    # The on-line answer joins only the global features that can pair: it must be the
    # whole join's robot, and on the corridor it must leave most features out.
    first, second, world, result = joined_run[2], joined_run[4], joined_run[6], joined_run[7]
    sub = pairable_submap(first, second)
    assert set(p[1] for p in result.pairs) <= set(int(i) for i in sub.ids)
    if world == "arched_corridor.geojson":
        assert sub.num_features < first.num_features / 2
    joiner = MapJoiner()
    joiner.add(first)
    pose, cov = joiner.robot_joined(second)
    np.testing.assert_allclose(pose, result.map.robot, atol=1e-9)
    np.testing.assert_allclose(cov, result.map.robot_covariance, atol=1e-12)
    # Asked again (the pairs kept: only the base, the paired features and the robot are
    # joined), the answer is the same.
    again, again_cov = joiner.robot_joined(second)
    np.testing.assert_allclose(again, result.map.robot, atol=1e-9)
    np.testing.assert_allclose(again_cov, result.map.robot_covariance, atol=1e-12)
    # And it improves on chaining the two robots (the base pose before the identities).
    _, chained = robot_in_world([first, second])
    assert np.linalg.eigvalsh(chained - cov).min() > -1e-12
    assert np.trace(cov) < np.trace(chained)


def test_bounded_joined_maps_chain_consistently(worlds_dir) -> None:
    # Six local maps of the corridor, joined maps bounded to 60 features: the stack keeps
    # several joined maps chained by their robots; read without joining them, every
    # feature must agree with the whole join within the two estimates' covariances, and
    # be less certain than the whole join makes it (the boundary identities are missing).
    poses, inc, q, corners, obs = simulate_corners(worlds_dir, 300, seed=4,
                                                   world="arched_corridor.geojson")
    maps, next_id = [], 0
    for a in range(0, 300, 50):
        ekf = EKF(poses[0], np.zeros((3, 3))) if a == 0 else start_local_map(first_id=next_id)
        if a:
            ekf.predict(inc[a - 1], q)
        run_ekf(ekf, inc, q, obs, a, a + 50, {})
        next_id = ekf.next_id
        maps.append(ekf)
    bounded, whole = MapJoiner(max_features=60), MapJoiner()
    moved: dict[int, int] = {}
    for ekf in maps:
        bounded.add(ekf)
        moved.update(whole.add(ekf))
    assert len(bounded.maps) >= 2 and len(whole.maps) == 1
    assert all(m.num_features < 60 + maps[1].num_features + 10 for m in bounded.maps)
    ids, feats, covs = bounded.world_features()
    np.testing.assert_allclose(feats[: bounded.maps[0].num_features],
                               bounded.maps[0].features(), atol=1e-12)
    reference = whole.maps[0]
    checked = 0
    for fid, f, c in zip(ids, feats, covs, strict=True):
        target = moved.get(int(fid), int(fid))
        if not reference.has(target):
            continue
        err = f - reference.feature(target)
        err[2] = wrap_angle(err[2])
        assert err @ np.linalg.solve(c + reference.feature_covariance(target), err) < chi2.ppf(
            0.999, 3)
        assert np.trace(c) >= np.trace(reference.feature_covariance(target)) - 1e-12
        checked += 1
    assert checked == len(ids)
    # The bound survives saving.
    again = MapJoiner.from_state_dict(bounded.state_dict())
    assert again.max_features == 60 and len(again.maps) == len(bounded.maps)
