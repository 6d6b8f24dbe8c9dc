"""Loop closer: keyframes and smoothing, the correlative search, place recognition on
simulated worlds (the loop world's second lap, the arched corridor's look-alike
pilasters), state round trip, anchors and configuration.

The simulated runs feed the closer laser-odometry-grade increments (the true motion with
noise drawn from the covariance they are given) rather than the simulator's wheel odometry:
the paper's odometry noise (4 degrees per step) is what laser odometry replaces before the
closer sees it, and honest covariances are what sizes the search (the laser odometry
itself is tested and measured on its own).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vorslam.config import ConfigError, preset, with_overrides
from vorslam.evaluate.trajectory import absolute_trajectory_error
from vorslam.geometry import (
    compose,
    compose_jacobians,
    inverse_transform_points,
    relative,
    wrap_angle,
)
from vorslam.loops import LoopCloser, LoopConfig
from vorslam.loops.search import LikelihoodField, SearchWindow, correlative_search
from vorslam.sim import load_world, simulate

PILASTER_PITCH = 2.4  # m, arched_corridor.geojson


def increment_covariance(increment: np.ndarray) -> np.ndarray:
    """A laser-odometry-like covariance ``(3, 3)`` of one increment ``(3,)``."""
    distance = math.hypot(increment[0], increment[1])
    sigma_xy = 0.002 + 0.02 * distance
    sigma_theta = math.radians(0.1) + math.radians(1.0) * distance
    return np.diag([sigma_xy**2, sigma_xy**2, sigma_theta**2])


@dataclasses.dataclass
class Run:
    closer: LoopCloser
    events: list
    odometry_poses: np.ndarray
    keyframe_scans: np.ndarray


def drive(sim, config: LoopConfig, seed: int, covariance_scale: float = 1.0,
          closer: LoopCloser | None = None, start: int = 0, stop: int | None = None,
          state: dict | None = None) -> Run:
    """Feed the simulated scans ``start:stop`` to a closer (the harness of the real logs:
    the pose follows the graph after each loop)."""
    rng = np.random.default_rng(seed)
    truth = sim.poses_true
    closer = closer if closer is not None else LoopCloser(config)
    state = state if state is not None else {"pose": truth[0].copy(), "cov": np.zeros((3, 3)),
                                            "odometry": [truth[0].copy()]}
    events = []
    stop = len(sim.scans) if stop is None else stop
    for k in range(start, stop):
        scan = sim.scans[k]
        if k == 0:
            increment, cov = np.zeros(3), increment_covariance(np.zeros(3))
        else:
            true_increment = relative(truth[k - 1], truth[k])
            cov = increment_covariance(true_increment)
            increment = true_increment + rng.multivariate_normal(np.zeros(3), cov)
            increment[2] = wrap_angle(increment[2])
            state["odometry"].append(compose(state["odometry"][-1], increment))
        cov = covariance_scale * cov
        jac_pose, jac_increment = compose_jacobians(state["pose"], increment)
        state["cov"] = (jac_pose @ state["cov"] @ jac_pose.T
                        + jac_increment @ cov @ jac_increment.T)
        state["pose"] = compose(state["pose"], increment)
        event = closer.add_scan(scan.index, state["pose"], state["cov"], scan.points_robot(),
                                increment, cov, sensor_origin=scan.laser_pose[:2])
        if event is not None:
            events.append(event)
            state["pose"] = event.optimized_pose.copy()
            state["cov"] = event.absolute_covariance
    return Run(closer, events, np.array(state["odometry"]), closer.keyframe_scan_indices())


def loop_errors(run: Run, truth: np.ndarray) -> np.ndarray:
    """Per accepted loop: ``(scan, keyframe scan, translation error m, heading error rad)`` of
    its relative pose against the truth."""
    rows = []
    for event in run.events:
        keyframe_scan = run.keyframe_scans[event.keyframe]
        true_relative = relative(truth[keyframe_scan], truth[event.index])
        error = relative(true_relative, event.relative)
        rows.append((event.index, keyframe_scan, math.hypot(error[0], error[1]), abs(error[2])))
    return np.array(rows).reshape(-1, 4)


@pytest.fixture(scope="module")
def loop_world(worlds_dir):
    return simulate(load_world(worlds_dir / "loop.geojson"), np.random.default_rng(7),
                    noise="paper")


@pytest.fixture(scope="module")
def loop_run(loop_world):
    return drive(loop_world, LoopConfig(), seed=7)


@pytest.fixture(scope="module")
def corridor(worlds_dir):
    return simulate(load_world(worlds_dir / "arched_corridor.geojson"),
                    np.random.default_rng(7), noise="paper")


# ---------------------------------------------------------------- place recognition


@pytest.mark.slow
def test_loops_are_closed_on_the_second_lap(loop_world, loop_run):
    truth = loop_world.poses_true
    lap = len(truth) // 2
    errors = loop_errors(loop_run, truth)
    assert len(errors) >= 8, loop_run.closer.stats
    # Only on the second lap, and only against the first.
    assert errors[:, 0].min() >= lap - 30, errors[:, 0].min()
    assert errors[:, 1].max() < lap, errors[:, 1].max()
    # Every accepted loop within a few cm and tenths of a degree of the truth.
    assert errors[:, 2].max() < 0.05, errors[errors[:, 2].argmax()]
    assert np.degrees(errors[:, 3].max()) < 1.0, errors[errors[:, 3].argmax()]
    for event in loop_run.events:
        assert np.all(np.linalg.eigvalsh(event.covariance) > 0.0)
        np.testing.assert_allclose(event.covariance, event.covariance.T)
        # After the back end the graph agrees with the loop it was given.
        gap = relative(event.optimized_pose, event.measured_pose)
        assert math.hypot(gap[0], gap[1]) < 0.05 and abs(gap[2]) < math.radians(1.0), gap


@pytest.mark.slow
def test_back_end_beats_the_odometry(loop_world, loop_run):
    truth = loop_world.poses_true
    smoothed = loop_run.closer.smoothed_poses(np.arange(len(truth)))
    before = absolute_trajectory_error(loop_run.odometry_poses, truth).rmse
    after = absolute_trajectory_error(smoothed, truth).rmse
    assert after < 0.5 * before, (before, after)
    assert after < 0.15, after


def test_no_loop_against_the_wrong_pilaster(corridor):
    run = drive(corridor, LoopConfig(), seed=7)
    errors = loop_errors(run, corridor.poses_true)
    assert len(errors) >= 5, run.closer.stats
    # A look-alike pilaster is a pitch away; every accepted loop is at the right one.
    assert errors[:, 2].max() < 0.1 * PILASTER_PITCH, errors[errors[:, 2].argmax()]
    assert np.median(errors[:, 2]) < 0.03, np.median(errors[:, 2])


def test_search_window_follows_the_covariance(corridor):
    closer = LoopCloser(LoopConfig())
    predicted = np.array([1.0, 0.5, 0.2])
    tight = np.diag([0.05**2, 0.02**2, 0.01**2])
    window, window_cov = closer._window(predicted, tight)
    cfg = closer.config
    expected = np.sqrt(cfg.search_sigmas**2 * cfg.search_covariance_scale * np.diag(tight)
                       + np.array([cfg.search_margin_xy, cfg.search_margin_xy,
                                   cfg.search_margin_theta]) ** 2)
    np.testing.assert_allclose(window.half_width, expected)
    assert window.half_width[0] < PILASTER_PITCH / 2
    wide, _ = closer._window(predicted, np.diag([10.0, 10.0, 1.0]))
    np.testing.assert_allclose(wide.half_width, [cfg.max_search_xy, cfg.max_search_xy,
                                                 cfg.max_search_theta])


# ---------------------------------------------------------------- keyframes and smoothing


def test_smoothed_poses_of_a_chain_without_loops_are_the_odometry():
    rng = np.random.default_rng(5)
    closer = LoopCloser(LoopConfig(enabled=False))
    pose = np.array([2.0, -1.0, 0.3])
    poses, indices = [], []
    pending = np.zeros(3)  # the motion since the last scan given to the closer
    for k in range(120):
        increment = np.zeros(3) if k % 17 == 5 else rng.normal([0.15, 0.0, 0.02],
                                                                [0.05, 0.02, 0.1])
        if k:
            pose = compose(pose, increment)
            pending = compose(pending, increment)
        if k % 11 == 3:
            continue  # a scan the caller skipped
        closer.add_scan(k, pose, np.eye(3) * 0.01, rng.normal(size=(30, 2)), pending,
                        np.eye(3) * 1e-4)
        pending = np.zeros(3)
        poses.append(pose.copy())
        indices.append(k)
    assert closer.num_keyframes > 5
    smoothed = closer.smoothed_poses(indices)
    np.testing.assert_allclose(smoothed[:, :2], np.array(poses)[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(smoothed[:, 2] - np.array(poses)[:, 2]), 0.0,
                               atol=1e-9)
    # A skipped scan takes the pose of the last processed one before it.
    np.testing.assert_allclose(closer.smoothed_poses([14]), closer.smoothed_poses([13]))
    with pytest.raises(ValueError, match="no scan processed"):
        LoopCloser().smoothed_poses([0])
    late = LoopCloser(LoopConfig(enabled=False))
    late.add_scan(5, np.zeros(3), np.eye(3), np.zeros((0, 2)), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="precedes"):
        late.smoothed_poses([4])


@pytest.mark.slow
def test_smoothing_spreads_a_correction_without_jumps(loop_world, loop_run):
    smoothed = loop_run.closer.smoothed_poses(np.arange(len(loop_world.poses_true)))
    true_steps = relative(loop_world.poses_true[:-1], loop_world.poses_true[1:])
    steps = relative(smoothed[:-1], smoothed[1:])
    error = np.hypot(*(steps - true_steps)[:, :2].T)
    # Consecutive scans stay consecutive: no jump where a keyframe took a correction.
    assert error.max() < 0.05, error.max()


def test_keyframes_every_metre_or_fifteen_degrees():
    closer = LoopCloser(LoopConfig(enabled=False))
    pose = np.zeros(3)
    for k in range(40):
        increment = np.array([0.25, 0.0, 0.0]) if k < 20 else np.array([0.0, 0.0, 0.1])
        pose = compose(pose, increment) if k else pose
        closer.add_scan(k, pose, np.eye(3), np.zeros((0, 2)), increment, np.eye(3) * 1e-4)
    scans = closer.keyframe_scan_indices()
    # 0.25 m per scan: every 4th scan; then 0.1 rad per scan: every 3rd (15 deg = 0.26 rad).
    assert list(scans[:5]) == [0, 4, 8, 12, 16]
    assert np.all(np.diff(scans[scans > 20]) == 3), scans


def test_anchored_keyframes_follow_their_feature():
    closer = LoopCloser(LoopConfig(enabled=False))
    anchor_pose = np.array([0.5, -0.2, 0.1])
    feature = {7: np.array([3.0, 1.0, 0.4])}
    closer.add_scan(0, compose(feature[7], anchor_pose), np.eye(3), np.zeros((0, 2)),
                    np.zeros(3), np.eye(3), anchor=(7, anchor_pose))
    closer.add_scan(1, np.array([1.5, 0.0, 0.0]), np.eye(3), np.zeros((0, 2)),
                    np.array([1.5, 0.0, 0.0]), np.eye(3))
    before = closer.keyframe_poses()
    feature[7] = np.array([3.2, 0.9, 0.5])
    closer.feature_poses_changed(feature.get)
    after = closer.keyframe_poses()
    np.testing.assert_allclose(after[0], compose(feature[7], anchor_pose))
    np.testing.assert_allclose(after[1], before[1])             # not anchored
    closer.feature_poses_changed(lambda fid: None)              # feature gone: keep
    np.testing.assert_allclose(closer.keyframe_poses(), after)
    # fused into feature 3 (the same corner): the keyframe follows feature 3 from now on
    assert closer.remap_anchor(7, 3) == 1 and closer.remap_anchor(7, 3) == 0
    assert closer.keyframe_anchor(0)[0] == 3 and closer.keyframe_anchor(1)[0] == -1
    np.testing.assert_allclose(closer.keyframe_anchor(0)[1], anchor_pose)
    closer.feature_poses_changed({3: feature[7] + [0.1, 0.0, 0.0]}.get)
    np.testing.assert_allclose(closer.keyframe_poses()[0],
                               compose(feature[7] + [0.1, 0.0, 0.0], anchor_pose))


# ---------------------------------------------------------------- state


@pytest.mark.slow
def test_state_round_trip_continues_exactly(loop_world, tmp_path):
    config = LoopConfig()
    middle = 560  # inside the second lap, after the first loops
    first = drive(loop_world, config, seed=11, stop=middle,
                  state=(state := {"pose": loop_world.poses_true[0].copy(),
                                   "cov": np.zeros((3, 3)),
                                   "odometry": [loop_world.poses_true[0].copy()]}))
    assert first.events, "no loop before the save point"
    path = tmp_path / "loops.npz"
    np.savez(path, **first.closer.state_dict())
    with np.load(path) as data:
        restored = LoopCloser.from_state_dict({k: data[k] for k in data.files}, config)
    twin_state = {"pose": state["pose"].copy(), "cov": state["cov"].copy(),
                  "odometry": list(state["odometry"])}
    # Same increments for both: the same seed for the rest of the run.
    rest = drive(loop_world, config, seed=12, closer=first.closer, start=middle, state=state)
    twin = drive(loop_world, config, seed=12, closer=restored, start=middle,
                 state=twin_state)
    assert [e.index for e in rest.events] == [e.index for e in twin.events]
    for a, b in zip(rest.events, twin.events, strict=True):
        np.testing.assert_array_equal(a.relative, b.relative)
    indices = np.arange(len(loop_world.scans))
    np.testing.assert_array_equal(first.closer.smoothed_poses(indices),
                                  restored.smoothed_poses(indices))
    assert first.closer.stats == restored.stats


# ---------------------------------------------------------------- correlative search


def room_points() -> np.ndarray:
    t = np.linspace(0.0, 6.0, 300)
    return np.vstack([np.column_stack([t, 0 * t]), np.column_stack([0 * t, t]),
                      np.column_stack([t, 0 * t + 4.0]),
                      np.column_stack([3.0 + 0 * t[:50], np.linspace(0.0, 1.0, 50)])])


def test_correlative_search_is_the_exhaustive_maximum():
    rng = np.random.default_rng(3)
    target = room_points()
    true_pose = np.array([2.0, 1.5, 0.3])
    source = inverse_transform_points(true_pose, target)[::4]
    source = source + rng.normal(0.0, 0.01, source.shape)
    field = LikelihoodField(target, 0.05, 0.07, 4, 3)
    window = SearchWindow(np.array([2.4, 1.2, 0.2]), np.array([0.6, 0.6, math.radians(8)]))
    step = math.radians(1.0)
    found = correlative_search(source, field, window, step, max_peaks=3,
                               ratio_of_interest=0.3)
    best = -1.0
    for theta in window.center[2] + step * np.arange(-8, 9):
        for ox in range(-12, 13):
            for oy in range(-12, 13):
                pose = np.array([2.4 + 0.05 * ox, 1.2 + 0.05 * oy, theta])
                best = max(best, field.score(compose(pose, np.column_stack(
                    [source, np.zeros(len(source))]))[:, :2]))
    assert found.score == pytest.approx(best, abs=1e-12)
    assert np.hypot(*(found.pose[:2] - true_pose[:2])) < 0.06
    assert abs(found.pose[2] - true_pose[2]) < step
    assert np.all(np.diff(found.scores) <= 0.0)
    # Peaks after the best lie outside its exclusion zone.
    for pose in found.poses[1:]:
        assert (np.hypot(*(pose[:2] - found.pose[:2])) > 0.5
                or abs(wrap_angle(pose[2] - found.pose[2])) > math.radians(10))



@pytest.mark.parametrize("batch", [1, 5, 32, 500])
def test_correlative_search_result_does_not_depend_on_the_batch(batch: int) -> None:
    """The batch only groups the nodes split together: poses, scores and peaks are the
    same as node by node (batch 1), in a window with look-alike competitors."""
    rng = np.random.default_rng(4)
    target = room_points()
    source = inverse_transform_points(np.array([2.0, 1.5, 0.3]), target)[::3]
    source = source + rng.normal(0.0, 0.02, source.shape)
    field = LikelihoodField(target, 0.05, 0.07, 4, 3)
    window = SearchWindow(np.array([2.3, 1.3, 0.25]), np.array([1.0, 1.0, math.radians(12)]))
    kwargs = dict(ratio_of_interest=0.3, max_peaks=4)
    single = correlative_search(source, field, window, math.radians(1.0), batch=1, **kwargs)
    found = correlative_search(source, field, window, math.radians(1.0), batch=batch,
                               **kwargs)
    assert len(single.scores) >= 2
    np.testing.assert_array_equal(found.scores, single.scores)
    np.testing.assert_array_equal(found.poses, single.poses)

def test_correlative_search_sees_a_periodic_place_as_ambiguous():
    # Pilasters every 2.4 m along a straight wall: shifting by a pitch fits as well.
    wall = np.column_stack([np.linspace(-10.0, 10.0, 800), np.zeros(800)])
    pilasters = [np.column_stack([np.full(20, x), np.linspace(0.0, 0.4, 20)])
                 for x in np.arange(-9.6, 10.0, PILASTER_PITCH)]
    target = np.vstack([wall] + pilasters)
    visible = target[np.abs(target[:, 0]) < 4.0]
    field = LikelihoodField(target, 0.05, 0.07, 4, 3)
    narrow = correlative_search(visible, field, SearchWindow(np.zeros(3),
                                                             np.array([1.0, 0.3, 0.05])),
                                math.radians(1.0), ratio_of_interest=0.5)
    wide = correlative_search(visible, field, SearchWindow(np.zeros(3),
                                                           np.array([3.0, 0.3, 0.05])),
                              math.radians(1.0), ratio_of_interest=0.5)
    assert narrow.ambiguity < 0.9
    assert wide.ambiguity > 0.9
    assert abs(abs(wide.poses[1][0] - wide.poses[0][0]) - PILASTER_PITCH) < 0.1


def test_correlative_search_below_min_score_finds_nothing():
    target = room_points()
    field = LikelihoodField(target, 0.05, 0.07, 4, 2)
    far = target + np.array([40.0, 40.0])
    found = correlative_search(far, field, SearchWindow(np.zeros(3),
                                                        np.array([0.5, 0.5, 0.1])),
                               math.radians(1.0), min_score=0.3)
    assert len(found.scores) == 0 and found.pose is None and found.score == 0.0


def test_coarse_levels_bound_the_fine_scores():
    rng = np.random.default_rng(8)
    field = LikelihoodField(rng.uniform(0.0, 5.0, (200, 2)), 0.05, 0.07, 4, 2)
    fine = field.grids[0].reshape(field.shape)
    for level in (1, 2):
        size = 4**level
        coarse = field.grids[level].reshape(field.shape)
        for _ in range(200):
            i, j = rng.integers(0, field.shape[0]), rng.integers(0, field.shape[1])
            assert coarse[i, j] == pytest.approx(fine[i:i + size, j:j + size].max())



def test_likelihood_field_is_the_gaussian_of_the_distance_to_the_nearest_cell():
    """Over a grid much larger than the points (a search region around them): exp(-d²/2σ²)
    of the distance between cell centres, zero beyond 8σ; the coarse levels are the maxima
    of their windows everywhere, also outside the points' box."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(9)
    points = rng.uniform(0.0, 2.0, (150, 2))
    resolution, sigma = 0.05, 0.07
    field = LikelihoodField(points, resolution, sigma, 4, 2,
                            region=(np.array([-6.0, -5.0]), np.array([7.0, 8.0])))
    fine = field.grids[0].reshape(field.shape)
    occupied = np.unique(field.cells(points), axis=0)
    cells = np.indices(field.shape).reshape(2, -1).T
    distance, _ = cKDTree(occupied).query(cells)
    expected = np.exp(-0.5 * (distance * resolution / sigma) ** 2)
    expected[distance * resolution >= 8.0 * sigma] = 0.0
    expected = expected.reshape(field.shape)
    expected[0, :] = expected[-1, :] = expected[:, 0] = expected[:, -1] = 0.0
    assert fine.shape[0] * fine.shape[1] > 20 * len(occupied)
    np.testing.assert_allclose(fine, expected, atol=1e-12)
    for level in (1, 2):
        size = 4**level
        coarse = field.grids[level].reshape(field.shape)
        for _ in range(300):
            i, j = rng.integers(0, field.shape[0]), rng.integers(0, field.shape[1])
            assert coarse[i, j] == fine[i:i + size, j:j + size].max()


# ---------------------------------------------------------------- configuration


def test_paper_preset_turns_loops_off_and_ranges_are_checked():
    assert preset("default").loops.enabled
    assert not preset("paper").loops.enabled
    assert not preset("paper").loops.optimize_on_loop
    with pytest.raises(ConfigError, match="loops.robust_kernel"):
        with_overrides(preset("default"), {"loops.robust_kernel": "tukey"})
    with pytest.raises(ConfigError, match="loops.min_inlier_ratio"):
        with_overrides(preset("default"), {"loops.min_inlier_ratio": 1.5})


def outline(corners: np.ndarray, spacing: float = 0.02) -> np.ndarray:
    """Points ``(N, 2)`` every ``spacing`` m along the closed polygon ``corners``."""
    points = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        count = max(int(np.hypot(*(b - a)) / spacing), 1)
        points.append(a + np.linspace(0.0, 1.0, count, endpoint=False)[:, None] * (b - a))
    return np.concatenate(points)


def test_a_higher_scoring_competitor_overturned_by_the_prior_refuses_the_loop():
    # One irregular room outline twice in the keyframe: whole at the origin, and 2.6 m
    # along x with a third of its walls missing. The prediction is at the partial copy, so
    # the prior ranks it first though the whole copy explains the scan better.
    shape = np.array([[-0.8, -0.6], [0.9, -0.7], [1.0, 0.2], [0.3, 0.25], [0.2, 0.8],
                      [-0.7, 0.7]])
    scan = outline(shape)
    walls = [a + np.linspace(0.0, 1.0, int(np.hypot(*(b - a)) / 0.02))[:, None] * (b - a)
             for a, b in zip(shape, np.roll(shape, -1, axis=0), strict=True)]
    partial = np.concatenate([w for k, w in enumerate(walls) if k % 3 != 1])
    keyframe_points = np.vstack((scan, partial + [2.6, 0.0]))

    def attempt(config: LoopConfig, components=None, laser: bool = True):
        closer = LoopCloser(config)
        closer.component_of = components
        closer.laser_prediction = laser
        closer.add_scan(0, np.zeros(3), np.eye(3) * 1e-6, keyframe_points, np.zeros(3),
                        np.eye(3) * 1e-6)
        spread = np.diag([0.5**2, 0.5**2, 0.05**2])  # the window then reaches both copies
        closer.add_scan(1, np.array([2.6, 0.0, 0.0]), spread, scan,
                        np.array([2.6, 0.0, 0.0]), spread)
        assert closer.num_keyframes == 2
        if components is not None:  # through the closer's own choice of the prior
            return closer._close_loops(1, spread, None)
        return closer._register(0, 1, np.array([2.55, 0.05, 0.0]), spread, None)

    base = dataclasses.replace(LoopConfig(enabled=False), min_separation_steps=1,
                               min_separation_distance=0.0, keyframe_voxel=0.0,
                               max_score_overturn=0.0)
    accepted = attempt(base)
    assert not isinstance(accepted, str), accepted
    # The prior chose the partial copy; the whole one outscores it.
    assert abs(accepted.relative[0] - 2.6) < 0.1, accepted.relative
    assert accepted.score_ambiguity > 1.0
    assert attempt(dataclasses.replace(base, max_score_overturn=1.0)) == "overturned"
    # Only with laser odometry: wheel odometry's covariance makes the prior trustworthy.
    kept = attempt(dataclasses.replace(base, max_score_overturn=1.0), laser=False)
    assert not isinstance(kept, str), kept
    assert LoopConfig().max_score_overturn == 1.0  # the default refuses it
    # A loop that would join two map components ranks by score alone (join_prior_weight
    # = 0): the whole copy, where the prior from a segment's dead reckoning means nothing.
    searching = dataclasses.replace(base, enabled=True, max_candidates=1)
    event = attempt(searching, components=lambda scan: 0)
    assert event is not None and abs(event.relative[0] - 2.6) < 0.1, event
    event = attempt(searching, components=lambda scan: scan)
    assert event is not None and np.hypot(*event.relative[:2]) < 0.1, event
