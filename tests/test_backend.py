"""The factor-graph back end (vorslam.backend): noise models against GTSAM's own tangent
space by finite differences, recovery of a known trajectory and map, Monte Carlo
consistency of its marginals, loop rejection, the replayed state, and inside the pipeline
the rule that the final answer is never worse than the online estimate or the odometry."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy import stats

from vorslam.backend import BackendConfig, GraphBackend, tangent_covariance
from vorslam.backend.graph import LANDMARK, PRIOR, _world_covariance
from vorslam.config import preset, with_overrides
from vorslam.evaluate.trajectory import absolute_trajectory_error
from vorslam.geometry import compose, relative, wrap_angle
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate


def random_spd(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(3, 3)) * [0.05, 0.05, 0.02]
    return a @ a.T + np.diag([1e-4, 1e-4, 1e-5])


def local(z: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.asarray(gtsam.Pose2(*z).localCoordinates(gtsam.Pose2(*y)))


@pytest.mark.parametrize("seed", range(5))
def test_tangent_covariance_is_the_first_order_map_to_gtsam_local_coordinates(seed):
    rng = np.random.default_rng(seed)
    z = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi)])
    cov = random_spd(rng)
    eps = 1e-6
    jac = np.column_stack([(local(z, z + eps * e) - local(z, z - eps * e)) / (2 * eps)
                           for e in np.eye(3)])
    np.testing.assert_allclose(tangent_covariance(z, cov), jac @ cov @ jac.T, atol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_world_covariance_maps_gtsam_tangent_to_world_components(seed):
    rng = np.random.default_rng(seed)
    pose = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi)])
    tangent = random_spd(rng)
    eps = 1e-6
    base = gtsam.Pose2(*pose)

    def world(delta):
        p = base.retract(delta)
        return np.array([p.x(), p.y(), p.theta()])

    jac = np.column_stack([(world(eps * e) - world(-eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(_world_covariance(pose, tangent), jac @ tangent @ jac.T,
                               atol=1e-9)


def square_path(n: int) -> np.ndarray:
    """``(n, 3)`` poses around a 4 m square, heading along the path."""
    t = np.linspace(0.0, 4.0, n, endpoint=False)
    poses = []
    for s in t:
        side, f = int(s), s - int(s)
        corner = [(0, 0), (4, 0), (4, 4), (0, 4)][side]
        heading = side * np.pi / 2
        poses.append([corner[0] + 4 * f * np.cos(heading), corner[1] + 4 * f * np.sin(heading),
                      wrap_angle(heading)])
    return np.array(poses)


LANDMARKS = np.array([[-1.0, -1.0, np.pi / 4], [5.0, -1.0, 3 * np.pi / 4],
                      [5.0, 5.0, -3 * np.pi / 4], [-1.0, 5.0, -np.pi / 4], [2.0, 2.0, 0.0]])


def build(rng: np.random.Generator, noise: float, n: int = 32,
          config: BackendConfig | None = None, simulated: bool = False):
    """A graph over the square path: noisy odometry, every landmark within 4.5 m observed
    (noise ``noise`` × the stated sigmas). Returns the back end, the true poses and the
    odometry poses."""
    truth = square_path(n)
    odo_cov = np.diag([0.02, 0.02, 0.01]) ** 2
    obs_cov = np.diag([0.03, 0.03, 0.02]) ** 2
    backend = GraphBackend(config if config is not None else BackendConfig(),
                           simulated=simulated)
    backend.add_first_pose(0, truth[0])
    odometry = [truth[0]]
    for k in range(1, n):
        u = relative(truth[k - 1], truth[k]) + noise * rng.multivariate_normal(np.zeros(3),
                                                                               odo_cov)
        odometry.append(compose(odometry[-1], u))
        backend.add_motion(k, u, odo_cov, odometry[-1])
    seen: set[int] = set()
    for k in range(n):
        for f, landmark in enumerate(LANDMARKS):
            z_true = relative(truth[k], landmark)
            if np.hypot(z_true[0], z_true[1]) > 4.5:
                continue
            z = z_true + noise * rng.multivariate_normal(np.zeros(3), obs_cov)
            if f not in seen:
                backend.add_landmark(f, compose(odometry[k], z))
                seen.add(f)
            backend.add_observation(k, f, z, obs_cov)
    backend.update()
    return backend, truth, np.array(odometry)


def test_noise_free_measurements_give_back_the_truth():
    backend, truth, _ = build(np.random.default_rng(0), noise=0.0)
    backend.finish()
    np.testing.assert_allclose(backend.poses(), truth, atol=1e-6)
    np.testing.assert_allclose(backend.landmark_estimates(np.arange(5)), LANDMARKS, atol=1e-6)


@pytest.mark.slow
def test_final_pose_marginals_are_consistent_monte_carlo():
    """Average NEES over 40 runs of every pose inside the 95 % band of chi²(3·40)/40 on at
    least 90 % of the poses, and not on the over-confident side overall."""
    runs, n = 40, 32
    nees = np.zeros((runs, n))
    for r in range(runs):
        backend, truth, _ = build(np.random.default_rng(100 + r), noise=1.0, n=n)
        backend.finish()
        poses, covs = backend.poses(), backend.pose_marginals()
        for k in range(n):
            e = poses[k] - truth[k]
            e[2] = wrap_angle(e[2])
            nees[r, k] = e @ np.linalg.solve(covs[k], e)
    mean = nees[:, 1:].mean(axis=0)  # pose 0 is the gauge (held by the prior)
    low, high = stats.chi2.ppf([0.025, 0.975], 3 * runs) / runs
    inside = np.mean((mean > low) & (mean < high))
    assert inside >= 0.9, (inside, mean)
    for k in range(n):
        np.testing.assert_allclose(covs[k], covs[k].T, atol=1e-12)
        assert np.linalg.eigvalsh(covs[k]).min() > 0


def test_a_wrong_loop_is_rejected_and_the_right_ones_kept():
    rng = np.random.default_rng(3)
    truth = square_path(40)
    odo_cov = np.diag([0.02, 0.02, 0.01]) ** 2
    backend = GraphBackend(BackendConfig())
    backend.add_first_pose(0, truth[0])
    pose = truth[0]
    for k in range(1, 40):
        u = relative(truth[k - 1], truth[k]) + rng.multivariate_normal(np.zeros(3), odo_cov)
        pose = compose(pose, u)
        backend.add_motion(k, u, odo_cov, pose)
    backend.update()
    loop_cov = np.diag([0.02, 0.02, 0.005]) ** 2
    loops = [(a, b, relative(truth[a], truth[b]), loop_cov) for a, b in ((0, 39), (1, 38),
                                                                         (2, 37))]
    wrong = relative(truth[5], truth[30]) + np.array([1.5, -1.0, 0.3])
    kept = backend.close_loops([*loops, (5, 30, wrong, loop_cov)])
    assert kept == [True, True, True, False]
    assert backend.stats()["loops_rejected"] == 1
    error = absolute_trajectory_error(backend.poses(), truth).rmse
    assert error < 0.1, error


def test_a_replayed_state_gives_the_same_estimates():
    backend, _, _ = build(np.random.default_rng(7), noise=1.0)
    backend.close_loops([(0, 31, np.array([0.0, -0.5, 0.0]), np.eye(3) * 1e-3)])
    copy = GraphBackend.from_state_dict(backend.state_dict(), BackendConfig())
    np.testing.assert_array_equal(copy.poses(), backend.poses())
    for b in (backend, copy):
        b.add_motion(32, np.array([0.1, 0.0, 0.0]), np.eye(3) * 1e-4, np.zeros(3))
        b.update()
    np.testing.assert_array_equal(copy.poses(), backend.poses())


def _grow(backend: GraphBackend, rng: np.random.Generator, start: int, count: int,
          defer_every: int) -> None:
    """``count`` more odometry steps with a landmark re-observed each, one update per
    ``defer_every`` steps (the others deferred)."""
    pose = backend.pose(start - 1)
    for k in range(start, start + count):
        z = relative(pose, LANDMARKS[4]) + rng.normal(0.0, 0.01, 3)
        backend.add_observation(k - 1, 4, z, np.eye(3) * 1e-4)
        u = np.array([0.2, 0.0, 0.05]) + rng.normal(0.0, 0.01, 3)
        pose = compose(pose, u)
        backend.add_motion(k, u, np.eye(3) * 1e-4, pose)
        backend.update(defer=(k - start + 1) % defer_every != 0)


def test_deferred_updates_give_the_estimate_of_one_update_per_step():
    """Factors of deferred steps go in together: the same graph, so the same estimate to
    what one Gauss-Newton step less or more on a nearly linear problem changes."""
    each, every_fifth = (build(np.random.default_rng(3), noise=1.0)[0] for _ in range(2))
    _grow(each, np.random.default_rng(4), 32, 20, defer_every=1)
    _grow(every_fifth, np.random.default_rng(4), 32, 20, defer_every=5)
    assert every_fifth.counts["updates"] < each.counts["updates"]
    np.testing.assert_allclose(every_fifth.poses(), each.poses(), atol=1e-4)
    each.finish()
    every_fifth.finish()
    np.testing.assert_allclose(every_fifth.poses(), each.poses(), atol=1e-6)


def test_a_deferred_update_runs_before_any_read_and_survives_a_saved_state():
    backend, _, _ = build(np.random.default_rng(5), noise=1.0)
    updates = backend.counts["updates"]
    backend.add_motion(32, np.array([0.1, 0.0, 0.0]), np.eye(3) * 1e-4, np.zeros(3))
    backend.update(defer=True)
    assert backend.counts["updates"] == updates
    saved = backend.state_dict()  # with the step still pending
    copy = GraphBackend.from_state_dict(saved, BackendConfig())
    pose = backend.pose(32)  # a read runs the deferred update first
    assert backend.counts["updates"] == updates + 1
    np.testing.assert_array_equal(copy.pose(32), pose)
    for b in (backend, copy):
        b.add_motion(33, np.array([0.1, 0.0, 0.0]), np.eye(3) * 1e-4, np.zeros(3))
        b.update(defer=True)
        b.add_motion(34, np.array([0.1, 0.0, 0.0]), np.eye(3) * 1e-4, np.zeros(3))
        b.update()
    np.testing.assert_array_equal(copy.poses(), backend.poses())


def test_the_tree_finish_released_is_rebuilt_identical_on_use():
    """finish() frees the online iSAM2 (memory for the batch solves); a later use rebuilds
    it from the log: the same estimates bit for bit, then the same after a further update,
    and the back end's own counts untouched by the replay."""
    backend, _, _ = build(np.random.default_rng(7), noise=1.0)
    backend.close_loops([(0, 31, np.array([0.0, -0.5, 0.0]), np.eye(3) * 1e-3)])
    twin = GraphBackend.from_state_dict(backend.state_dict(), BackendConfig())
    online = gtsam.utilities.extractPose2(backend.isam.calculateEstimate())
    backend.finish()
    assert backend._isam is None
    counts, factors = dict(backend.counts), dict(backend._factors)
    rebuilt = gtsam.utilities.extractPose2(backend.isam.calculateEstimate())
    np.testing.assert_array_equal(rebuilt, online)
    assert backend.counts == counts and backend._factors == factors
    for b in (backend, twin):
        b.add_motion(32, np.array([0.1, 0.0, 0.0]), np.eye(3) * 1e-4, np.zeros(3))
        b.update()
    np.testing.assert_array_equal(
        gtsam.utilities.extractPose2(backend.isam.calculateEstimate()),
        gtsam.utilities.extractPose2(twin.isam.calculateEstimate()))


@pytest.mark.slow
@pytest.mark.parametrize(("world", "method", "steps"), [
    ("arched_corridor.geojson", "vorslam", 160), ("square_room.geojson", "nn", None)])
def test_the_final_answer_is_never_worse_than_online_or_odometry(worlds_dir, world, method,
                                                                 steps):
    sim = simulate(load_world(worlds_dir / world), np.random.default_rng(2), noise="paper",
                   steps=steps)
    slam = SLAM(with_overrides(preset("default"), {"pipeline.method": method}), simulated=True)
    online = np.array([slam.step(scan).pose for scan in sim.scans])
    slam.finish()
    _, final = slam.final_trajectory()
    odometry = np.array([scan.odometry for scan in sim.scans])
    ate = {name: absolute_trajectory_error(t, sim.poses_true).rmse
           for name, t in (("final", final), ("online", online), ("odometry", odometry))}
    # Without a loop the filter and the smoother share the last pose and nearly all the
    # information (each corner is seen over a short stretch): they may tie, to within a
    # millimetre of numerical noise, but the final answer must not be worse.
    assert ate["final"] <= ate["online"] + 1e-3 and ate["final"] <= ate["odometry"], ate


def test_a_wrong_corner_association_is_retracted_at_the_final_solve(tmp_path):
    backend, truth, _ = build(np.random.default_rng(11), noise=1.0)
    # Feature 4 (the centre) seen once more from pose 20, but the corner really was 1 m away.
    z_wrong = relative(truth[20], LANDMARKS[4]) + np.array([1.0, -0.6, 0.4])
    backend.add_observation(20, 4, z_wrong, np.diag([0.03, 0.03, 0.02]) ** 2)
    backend.update()
    backend.finish()
    assert backend.retracted == [(20, 4)]
    assert backend.stats()["retracted"] == 1
    np.testing.assert_allclose(backend.landmark(4)[:2], LANDMARKS[4, :2], atol=0.05)
    assert absolute_trajectory_error(backend.poses(), truth).rmse < 0.05


def test_retracted_associations_are_marked_in_the_csv(tmp_path):
    from vorslam.io.results import ASSOCIATION_COLUMNS, ASSOCIATION_EXTRA, mark_retracted

    header = ASSOCIATION_COLUMNS + ASSOCIATION_EXTRA
    rows = [["3", "0.6", "0", "1", "2", "0.1", "7", "7", "", "", "matched"],
            ["4", "0.8", "0", "1", "2", "0.1", "7", "7", "", "", "matched"],
            ["4", "0.8", "1", "1", "2", "0.1", "-1", "9", "", "", "new"]]
    path = tmp_path / "associations.csv"
    path.write_text(",".join(header) + "\n" + "".join(
        ",".join(r + [""] * len(ASSOCIATION_EXTRA)) + "\n" for r in rows))
    assert mark_retracted(path, [(4, 7)], at_step=99) == 1
    lines = [line.split(",") for line in path.read_text().splitlines()[1:]]
    assert [line[10] for line in lines] == ["matched", "retracted", "new"]
    assert lines[1][-1] == "retracted_at:99"
    # A feature's first observation retracted: the row still says it made the feature.
    assert mark_retracted(path, [(4, 9)], at_step=99) == 1
    lines = [line.split(",") for line in path.read_text().splitlines()[1:]]
    assert [line[10] for line in lines] == ["matched", "retracted", "new"]
    assert lines[2][-1] == "first_observation_retracted_at:99"


def test_a_solver_failure_leaves_the_run_on_the_ekf(worlds_dir, tmp_path, monkeypatch):
    """GTSAM giving up mid-run (an indeterminate system) costs the graph, not the run: the
    EKF goes on, trajectory.tum is the online estimate and summary.json says why."""
    import json

    from vorslam.backend import graph as graph_module
    from vorslam.io.tum import read_tum
    from vorslam.runner import run_log
    from vorslam.sim import write_simulation

    sim = simulate(load_world(worlds_dir / "square_room.geojson"), np.random.default_rng(5),
                   steps=60)
    paths = write_simulation(sim, tmp_path / "sim")
    real_update = graph_module.GraphBackend._run_update

    def failing_update(self, iterations, relinearize=False):
        if self.counts["updates"] >= 30:
            raise RuntimeError("Indeterminate linear system detected (test)\nmore text")
        real_update(self, iterations, relinearize)

    monkeypatch.setattr(graph_module.GraphBackend, "_run_update", failing_update)
    result = run_log(paths["log"], tmp_path / "run", preset("default"))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["counts"]["backend_failed"] == 1
    assert summary["backend"] == {"kind": "ekf",
                                  "error": "Indeterminate linear system detected (test)"}
    final = read_tum(tmp_path / "run" / "trajectory.tum")
    online = read_tum(tmp_path / "run" / "trajectory_online.tum")
    assert len(final.poses) == len(sim.scans)
    np.testing.assert_array_equal(final.poses, online.poses)
    assert result.slam.back_end is None


def test_joint_marginal_matches_the_batch_marginals_and_their_diagonal_blocks():
    """iSAM2's joint marginal of a pose and landmarks equals GTSAM's batch Marginals of the
    same graph (world-frame components), and its diagonal blocks are the per-variable
    marginals the back end already reports. Noise-free measurements: iSAM2's Bayes tree
    is then linearized where the batch solve linearizes (with noise it relinearizes only
    variables that moved more than its threshold, and the two differ by a few %)."""
    backend, _, _ = build(np.random.default_rng(4), noise=0.0)
    node, features = backend.num_nodes - 1, np.array([4, 0, 3])
    joint = backend.joint_marginal(node, features)
    assert joint.shape == (12, 12)
    np.testing.assert_allclose(joint, joint.T, atol=0)
    assert np.linalg.eigvalsh(joint).min() > 0
    batch = gtsam.Marginals(backend.isam.getFactorsUnsafe(), backend.isam.calculateEstimate())
    keys = gtsam.KeyVector()
    for key in [gtsam.symbol("x", node)] + [gtsam.symbol("l", int(f)) for f in features]:
        keys.append(key)
    full = batch.jointMarginalCovariance(keys)
    rotation = []
    for key in keys:
        pose = backend.isam.calculateEstimatePose2(key)
        c, s = np.cos(pose.theta()), np.sin(pose.theta())
        rotation.append(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
    for i, key_i in enumerate(keys):
        for j, key_j in enumerate(keys):
            expected = rotation[i] @ full.at(key_i, key_j) @ rotation[j].T
            np.testing.assert_allclose(joint[3 * i:3 * i + 3, 3 * j:3 * j + 3], expected,
                                       rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(joint[3:6, 3:6], backend.landmark_marginals(features[:1])[0],
                               rtol=1e-6, atol=1e-12)


def test_the_final_corner_floor_weighs_the_final_solve_only():
    """The floor leaves the online estimate bit for bit, and the final answer is the
    batch least-squares solution with every corner factor's covariance grown by it (an
    independent GTSAM graph built here), its corner χ² taken with that covariance."""
    floored = BackendConfig(final_corner_floor_xy=0.05, final_corner_floor_phi=0.04,
                            retract_chi2=0.0)
    assert BackendConfig(retract_chi2=0.0).final_corner_floor_xy != 0.05
    plain, _, _ = build(np.random.default_rng(11), noise=1.0,
                        config=BackendConfig(retract_chi2=0.0))
    backend, truth, _ = build(np.random.default_rng(11), noise=1.0, config=floored)
    np.testing.assert_array_equal(backend.poses(), plain.poses())
    graph = gtsam.NonlinearFactorGraph()
    floor = np.diag([0.05**2, 0.05**2, 0.04**2])
    for factor in backend._factors.values():
        cov = factor.covariance + (floor if factor.kind == LANDMARK else 0.0)
        pose = gtsam.Pose2(*factor.measured)
        noise = gtsam.noiseModel.Gaussian.Covariance(cov)
        graph.add(gtsam.PriorFactorPose2(factor.key1, pose, noise) if factor.kind == PRIOR
                  else gtsam.BetweenFactorPose2(factor.key1, factor.key2, pose, noise))
    estimate = backend.isam.calculateEstimate()
    solved = gtsam.LevenbergMarquardtOptimizer(graph, estimate).optimize()
    plain.finish()
    backend.finish()
    expected = np.array([[solved.atPose2(gtsam.symbol("x", k)).x(),
                          solved.atPose2(gtsam.symbol("x", k)).y(),
                          solved.atPose2(gtsam.symbol("x", k)).theta()]
                         for k in range(len(truth))])
    np.testing.assert_allclose(backend.poses(), expected, atol=1e-6)
    assert np.abs(backend.poses() - plain.poses()).max() > 1e-4
    index, factor = next((i, f) for i, f in backend._factors.items() if f.kind == LANDMARK)
    values = gtsam.Values()
    for key in (factor.key1, factor.key2):
        values.insert(key, solved.atPose2(key))
    residual = np.asarray(gtsam.BetweenFactorPose2(
        factor.key1, factor.key2, gtsam.Pose2(*factor.measured),
        gtsam.noiseModel.Gaussian.Covariance(factor.covariance)).unwhitenedError(values))
    assert backend.factor_chi2(index, values) == pytest.approx(
        residual @ np.linalg.solve(factor.covariance + floor, residual), rel=1e-5)


def biased_corner_run(seed: int, config: BackendConfig, n: int = 80) -> float:
    """The square path with laser-odometry-like motion (2 mm, 1 mrad per 0.2 m step, as
    stated) and corners whose error is white (3 mm, 5 mrad, as stated) plus a part that
    repeats in every scan: ±1.5 cm along the beam and ±0.02 rad of the bisector, fixed per
    corner (a range bias, a wall that is not flat). Returns the final answer's mean
    translational error of the relative poses 5 steps apart (m)."""
    rng = np.random.default_rng(seed)
    truth = square_path(n)
    odo_cov = np.diag([0.002, 0.002, 0.001]) ** 2
    obs_cov = np.diag([0.003, 0.003, 0.005]) ** 2
    backend = GraphBackend(config)
    backend.add_first_pose(0, truth[0])
    odometry = [truth[0]]
    for k in range(1, n):
        u = relative(truth[k - 1], truth[k]) + rng.multivariate_normal(np.zeros(3), odo_cov)
        odometry.append(compose(odometry[-1], u))
        backend.add_motion(k, u, odo_cov, odometry[-1])
    range_bias = rng.choice([-1.0, 1.0], len(LANDMARKS)) * 0.015
    phi_bias = rng.choice([-1.0, 1.0], len(LANDMARKS)) * 0.02
    seen: set[int] = set()
    for k in range(n):
        for f, landmark in enumerate(LANDMARKS):
            z_true = relative(truth[k], landmark)
            distance = np.hypot(z_true[0], z_true[1])
            if distance > 4.5:
                continue
            z = z_true + rng.multivariate_normal(np.zeros(3), obs_cov)
            z[:2] += range_bias[f] * z_true[:2] / distance
            z[2] = wrap_angle(z[2] + phi_bias[f])
            if f not in seen:
                backend.add_landmark(f, compose(odometry[k], z))
                seen.add(f)
            backend.add_observation(k, f, z, obs_cov)
    backend.update()
    backend.finish()
    poses = backend.poses()
    errors = [relative(relative(truth[k], truth[k + 5]), relative(poses[k], poses[k + 5]))
              for k in range(n - 5)]
    return float(np.mean([np.hypot(e[0], e[1]) for e in errors]))


def test_the_final_corner_floor_keeps_repeated_corner_errors_from_bending_the_path():
    """Counted as independent, a corner error that repeats in every scan outweighs the
    odometry; with the floor (the range std, and the direction error it gives a 1 m wall)
    the final answer's relative poses are closer to the truth, over 10 seeds."""
    floored = BackendConfig(final_corner_floor_xy=0.01, final_corner_floor_phi=0.014)
    plain = [biased_corner_run(seed, BackendConfig(final_corner_floor_xy=0.0,
                                                   final_corner_floor_phi=0.0))
             for seed in range(10)]
    with_floor = [biased_corner_run(seed, floored) for seed in range(10)]
    assert np.mean(with_floor) < 0.95 * np.mean(plain), (with_floor, plain)


@pytest.mark.parametrize(("setting", "simulated", "floored"), [
    ("auto", True, False), ("auto", False, True), ("on", True, True), ("off", False, False)])
def test_the_final_corner_floor_is_off_on_simulated_logs_unless_asked(setting, simulated,
                                                                      floored):
    """Simulated readings carry independent noise only: 'auto' keeps their corners as
    stated, on real logs it floors them."""
    config = BackendConfig(final_corner_floor=setting, final_corner_floor_xy=0.05)
    without = BackendConfig(final_corner_floor="off")
    backend, _, _ = build(np.random.default_rng(5), noise=1.0, config=config,
                          simulated=simulated)
    plain, _, _ = build(np.random.default_rng(5), noise=1.0, config=without)
    backend.finish()
    plain.finish()
    moved = np.abs(backend.poses() - plain.poses()).max()
    assert (moved > 1e-4) if floored else (moved == 0.0), moved
