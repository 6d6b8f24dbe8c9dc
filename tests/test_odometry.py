"""Laser odometry (vorslam.odometry): real MIT CSAIL scans against the corrected poses,
simulated corridors against ground truth and wheel odometry, standstill, no odometry,
configuration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vorslam.config import Config, dump_config, load_config
from vorslam.geometry import compose, relative, wrap_angle
from vorslam.io.logs import open_log
from vorslam.odometry import LaserOdometry, LaserOdometryConfig, _headings
from vorslam.sim.simulate import simulate
from vorslam.sim.worlds import standard_world


def run(scans: list, config: LaserOdometryConfig | None = None, use_odometry: bool = True
        ) -> tuple[np.ndarray, list]:
    """Laser odometry over ``scans``: poses ``(N, 3)`` in its own frame and the results."""
    odometry = LaserOdometry(config)
    poses, results, previous = [], [], None
    for scan in scans:
        increment = None
        if use_odometry and previous is not None:
            increment = relative(previous.odometry, scan.odometry)
        result = odometry.step(scan.points_robot(), increment, scan.laser_pose[:2])
        poses.append(result.pose)
        results.append(result)
        previous = scan
    return np.array(poses), results


def translational_ate(poses: np.ndarray, truth: np.ndarray) -> float:
    """RMS position error of ``poses`` (frame of the first pose) against ``truth``."""
    reference = np.array([relative(truth[0], p) for p in truth])
    return float(np.sqrt(np.mean(np.sum((poses[:, :2] - reference[:, :2]) ** 2, axis=1))))


def assert_spd(cov: np.ndarray) -> None:
    assert np.allclose(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov) > 0.0)


@pytest.mark.data
@pytest.mark.slow
def test_csail_increments_agree_with_corrected_poses(shared_data) -> None:
    """Consecutive increments of the first 200 corrected scans (ROBOTLASER1, paired with the
    raw FLASER scans by timestamp; laser odometry runs on every raw scan in between).

    Measured: translation median 0.021 m, p95 0.059 m; heading median 0.25 deg (its p95,
    ~13 deg, comes from single scans in fast turns that keep the wheels' heading, 13-19
    degrees off, under the fixed 12 degree heading gate: the two increments around one are
    off by the same amount in opposite directions; see
    test_csail_heading_gate_growing_with_the_turn); raw odometry: median 0.035 m, 2.2 deg."""
    folder = shared_data / "mit-csail"
    reference = list(open_log(folder / "csail-course-robotlaser1.log"))[:200]
    corrected = {scan.stamp: scan.odometry for scan in reference}
    raw = [scan for scan in open_log(folder / "mit-csail.clf.gz")
           if scan.timestamp <= reference[-1].timestamp + 1e-6]
    assert sum(scan.stamp in corrected for scan in raw) == len(reference)
    poses, results = run(raw)
    at_reference = [k for k, scan in enumerate(raw) if scan.stamp in corrected]
    trans, rot, odometry_trans = [], [], []
    for a, b in zip(at_reference, at_reference[1:], strict=False):
        truth = relative(corrected[raw[a].stamp], corrected[raw[b].stamp])
        error = relative(truth, relative(poses[a], poses[b]))
        trans.append(math.hypot(error[0], error[1]))
        rot.append(math.degrees(abs(wrap_angle(error[2]))))
        wheel = relative(truth, relative(raw[a].odometry, raw[b].odometry))
        odometry_trans.append(math.hypot(wheel[0], wheel[1]))
    trans, rot = np.array(trans), np.array(rot)
    assert np.median(trans) <= 0.025
    assert np.percentile(trans, 95) <= 0.08
    assert np.median(rot) <= 0.3
    assert np.median(trans) < 0.7 * np.median(odometry_trans)
    for result in results:
        assert_spd(result.covariance)


@pytest.mark.slow
@pytest.mark.parametrize("noise", ["default", "paper"])
def test_simulated_corridor_beats_wheel_odometry(noise: str) -> None:
    """The arched corridor: along its axis the scans say little (degenerate registrations
    leave that direction to the odometry), across it and in heading they say much.
    Measured ATE: 0.18 m vs 0.55 m (default noise), 0.34 m vs 1.67 m (paper noise)."""
    simulation = simulate(standard_world("arched_corridor"), 3, steps=200, noise=noise)
    poses, results = run(simulation.scans)
    laser_ate = translational_ate(poses, simulation.poses_true)
    wheel = np.array([relative(simulation.poses_odometry[0], p)
                      for p in simulation.poses_odometry])
    wheel_ate = translational_ate(wheel, simulation.poses_true)
    assert laser_ate < 0.5 * wheel_ate
    heading_errors = [abs(wrap_angle(relative(relative(simulation.poses_true[k - 1],
                                                       simulation.poses_true[k]),
                                              results[k].increment)[2]))
                      for k in range(1, len(results))]
    assert np.median(heading_errors) < math.radians(0.3)
    assert sum(r.multistart for r in results) <= 0.05 * len(results)  # common case single


@pytest.mark.parametrize("range_noise", [False, True])
def test_standing_still_changes_nothing(range_noise: bool) -> None:
    simulation = simulate(standard_world("loop"), 1, steps=1, noise="none",
                          range_noise=range_noise, quantise=range_noise)
    scan = simulation.scans[0]
    odometry = LaserOdometry()
    first = None
    for step in range(10):
        result = odometry.step(scan.points_robot(), np.zeros(3))
        assert not result.failed and not result.multistart
        assert_spd(result.covariance)
        if step == 1:
            first = result
        elif step > 1:  # the same scan against the same map: the same answer, to within
            # the Gauss-Newton tolerance
            np.testing.assert_allclose(result.increment, np.zeros(3),
                                       atol=odometry.config.gn_tolerance)
    assert len(odometry._keyframes) == 1  # no motion: the map did not grow
    if range_noise:
        # The scan's subsample against the map's subsample of the same noisy points: an
        # estimation error, inside what the covariance says (chi-square(3) at 99.9 %).
        error = first.increment
        assert error @ np.linalg.solve(first.covariance, error) < 16.3
    else:
        np.testing.assert_allclose(odometry.pose, np.zeros(3), atol=1e-4)


@pytest.mark.slow
def test_without_odometry_constant_velocity_tracks() -> None:
    simulation = simulate(standard_world("loop"), 5, steps=200, noise="default")
    poses, results = run(simulation.scans, use_odometry=False)
    assert {r.guess for r in results[1:]} == {"constant_velocity"}
    assert results[0].guess == "none" and results[0].registration is None
    assert translational_ate(poses, simulation.poses_true) < 0.25  # measured 0.12 m


@pytest.mark.data
def test_intel_multistart_only_when_needed_and_heading_holds(shared_data) -> None:
    """First 100 Intel scans (0.67 m and 23 degrees per step; the wheel odometry's heading is
    off by up to 178 degrees by then): the heading stays within a few degrees of
    GMapping's, and the heading search runs in a minority of scans."""
    folder = shared_data / "intel"
    scans = list(open_log(folder / "intel-910scans-odom.clf"))[:100]
    gmapping = np.loadtxt(folder / "intel-910scans-gmapping-poses.txt")[:100, 1:4]
    poses, results = run(scans)
    heading = [abs(wrap_angle(relative(gmapping[0], gmapping[k])[2] - poses[k, 2]))
               for k in range(len(scans))]
    assert max(heading) < math.radians(10.0)  # measured 6.1 degrees
    assert sum(r.multistart for r in results) <= 20  # measured 7


@pytest.mark.data
@pytest.mark.slow
def test_csail_heading_gate_growing_with_the_turn(shared_data) -> None:
    """The first 200 corrected MIT CSAIL scans (as above): with the heading gate the larger
    of 12 degrees and 0.7 of the wheels' turn the increments' heading p95 drops from 13
    to 1.2 degrees (measured), the median unchanged."""
    folder = shared_data / "mit-csail"
    reference = list(open_log(folder / "csail-course-robotlaser1.log"))[:200]
    corrected = {scan.stamp: scan.odometry for scan in reference}
    raw = [scan for scan in open_log(folder / "mit-csail.clf.gz")
           if scan.timestamp <= reference[-1].timestamp + 1e-6]
    at_reference = [k for k, scan in enumerate(raw) if scan.stamp in corrected]
    p95 = {}
    for per_turn in (0.0, 0.7):
        poses, _ = run(raw, LaserOdometryConfig(max_guess_error_theta_per_turn=per_turn))
        rot = []
        for a, b in zip(at_reference, at_reference[1:], strict=False):
            truth = relative(corrected[raw[a].stamp], corrected[raw[b].stamp])
            rot.append(abs(wrap_angle(relative(truth, relative(poses[a], poses[b]))[2])))
        p95[per_turn] = math.degrees(float(np.percentile(rot, 95)))
        assert math.degrees(float(np.median(rot))) <= 0.3
    assert p95[0.0] > 10.0
    assert p95[0.7] < 3.0


@pytest.mark.slow
def test_heading_gate_grows_with_the_wheels_turn() -> None:
    """Wheels that over-report every turn by 60 % (MIT CSAIL's wheels call 10-20 degree
    turns 27-33 degrees): with a fixed 12 degree gate the right registrations of the
    sharpest turns (up to 30 degrees, 18 degrees off the wheels) are refused and the step
    keeps the wheels' heading; with a gate of 0.7 of the wheels' turn (when above 12
    degrees) they are kept. Measured: largest heading error 18.0 and 0.41 degrees."""
    simulation = simulate(standard_world("loop"), 1, steps=200, noise="none",
                          max_turn=math.radians(30.0))
    truth = simulation.poses_true
    steps = [relative(truth[k - 1], truth[k]) for k in range(1, len(truth))]
    worst = {}
    for per_turn in (0.0, 0.7):
        odometry = LaserOdometry(LaserOdometryConfig(max_guess_error_theta_per_turn=per_turn))
        odometry.step(simulation.scans[0].points_robot())
        errors = []
        for scan, step in zip(simulation.scans[1:], steps, strict=True):
            wheel = step * np.array([1.0, 1.0, 1.6])
            result = odometry.step(scan.points_robot(), wheel, scan.laser_pose[:2])
            errors.append(abs(wrap_angle(result.increment[2] - step[2])))
        worst[per_turn] = max(errors)
    assert max(abs(step[2]) for step in steps) > math.radians(25.0)  # sharp turns exist
    assert worst[0.0] > math.radians(12.0)  # the wheels' heading kept
    assert worst[0.7] < math.radians(1.0)


def test_headings_are_symmetric_and_nearest_first() -> None:
    offsets = _headings(math.radians(12.0), math.radians(4.0))
    np.testing.assert_allclose(np.degrees(offsets), [4, -4, 8, -8, 12, -12])
    assert _headings(0.0, math.radians(4.0)) == []


def test_config_forbids_the_voxel_pitfall_and_composes() -> None:
    with pytest.raises(ValueError, match="27 voxels"):
        LaserOdometryConfig(kiss_distance=2.0, map_voxel_size=1.0)
    icp = LaserOdometryConfig().icp_config()
    assert icp.voxel_size >= icp.kiss_distance
    assert icp.voxel_size / math.sqrt(icp.max_points_per_voxel) <= 0.05 + 1e-9
    config = Config()
    assert isinstance(config.odometry, LaserOdometryConfig)
    assert "[odometry]" in dump_config(config) and "[scanmatch]" in dump_config(config)


def test_config_round_trip_through_toml(tmp_path) -> None:
    path = tmp_path / "config.toml"
    path.write_text("[odometry]\nmultistart_cost = 0.4\n[scanmatch]\nfine_distance = 0.05\n")
    config = load_config(path)
    assert config.odometry.multistart_cost == 0.4
    assert config.scanmatch.fine_distance == 0.05


@pytest.mark.parametrize("slide", [0.5, 1.5])
def test_a_corridor_slide_keeps_the_heading_and_leaves_the_axis_to_the_guess(monkeypatch,
                                                                              slide) -> None:
    """A registration in a plain corridor that slid 0.5 m along its axis (beyond
    ``max_guess_error_xy``: what noise and pairing do where nothing fixes the axis) is
    degenerate: the step keeps its heading and cross-corridor position, takes the axis from
    the guess, and does not fail (a failed step would leave the heading to the guess's
    loose covariance); the scan does not join the map, whose keyframes stay registered.
    A slide beyond ``max_guess_slide_xy`` (1 m here: a structure's period, aliasing) fails,
    and by default (0) every slide fails, as before the option."""
    from dataclasses import replace

    from scanmatch.synthetic import scan as synthetic_scan

    walls = np.array([[[-30.0, 0.0], [30.0, 0.0]], [[-30.0, 2.0], [30.0, 2.0]]])
    rng = np.random.default_rng(3)
    start = np.array([0.0, 1.0, 0.05])
    truth = np.array([0.25, 0.03, 0.02])  # the motion, in the start's frame
    moved = compose(start, truth)
    guess = truth + np.array([0.0, 0.04, math.radians(3.0)])  # wheel odometry's error
    odometry = LaserOdometry(LaserOdometryConfig(max_guess_slide_xy=1.0))
    odometry.step(synthetic_scan(walls, start, rng, max_range=8.0))
    keyframes = len(odometry._keyframes)
    register = odometry._register

    def sliding(points, guess_pose, origin):
        result = register(points, guess_pose, origin)
        slid = result.pose.copy()
        # along the corridor's axis: world x, seen from the odometry frame (the start's)
        slid[:2] += slide * np.array([math.cos(start[2]), -math.sin(start[2])])
        return replace(result, pose=slid)

    monkeypatch.setattr(odometry, "_register", sliding)
    result = odometry.step(synthetic_scan(walls, moved, rng, max_range=8.0), guess)
    assert result.registration.degenerate
    if slide > odometry.config.max_guess_slide_xy:
        assert result.failed
        np.testing.assert_allclose(result.increment, guess, atol=1e-12)
        return
    # the default fails the same slide: the guess, as before
    default = LaserOdometry(LaserOdometryConfig())
    default.step(synthetic_scan(walls, start, np.random.default_rng(3), max_range=8.0))
    register = default._register  # ``sliding`` now wraps the default odometry's
    monkeypatch.setattr(default, "_register", sliding)
    rng_state = np.random.default_rng(3)
    synthetic_scan(walls, start, rng_state, max_range=8.0)
    assert default.step(synthetic_scan(walls, moved, rng_state, max_range=8.0), guess).failed
    assert not result.failed
    assert len(odometry._keyframes) == keyframes
    error = relative(truth, result.increment)
    # heading and cross-corridor position from the walls, not the guess's 3 degrees, 4 cm
    assert abs(error[2]) < math.radians(0.5)
    world_error = compose(start, result.increment)[:2] - moved[:2]
    assert abs(world_error[1]) < 0.01
    # along the axis the guess decides (its own error there is 0)
    assert abs(world_error[0]) < 0.05
    assert_spd(result.covariance)


@pytest.mark.parametrize(("cost", "max_slide_cost", "fails"),
                         [(0.4, 0.25, True), (0.4, 0.5, False), (0.1, 0.25, False)])
def test_a_corridor_slide_from_a_poor_fit_fails(monkeypatch, cost, max_slide_cost,
                                                fails) -> None:
    """The 0.5 m corridor slide above, its fit made to leave ``cost`` of its points unmatched:
    above ``max_slide_cost`` the step fails and takes the guess (Freiburg 079's wrong slide
    left half its points unmatched)."""
    from dataclasses import replace

    from scanmatch.synthetic import scan as synthetic_scan

    walls = np.array([[[-30.0, 0.0], [30.0, 0.0]], [[-30.0, 2.0], [30.0, 2.0]]])
    rng = np.random.default_rng(3)
    start = np.array([0.0, 1.0, 0.05])
    truth = np.array([0.25, 0.03, 0.02])
    guess = truth + np.array([0.0, 0.04, math.radians(3.0)])
    odometry = LaserOdometry(LaserOdometryConfig(max_guess_slide_xy=1.0,
                                                 max_slide_cost=max_slide_cost))
    odometry.step(synthetic_scan(walls, start, rng, max_range=8.0))
    register = odometry._register

    def sliding(points, guess_pose, origin):
        result = register(points, guess_pose, origin)
        slid = result.pose.copy()
        slid[:2] += 0.5 * np.array([math.cos(start[2]), -math.sin(start[2])])
        return replace(result, pose=slid, cost=cost)

    monkeypatch.setattr(odometry, "_register", sliding)
    result = odometry.step(synthetic_scan(walls, compose(start, truth), rng, max_range=8.0),
                           guess)
    assert result.registration.degenerate and result.failed == fails
    if fails:
        np.testing.assert_allclose(result.increment, guess, atol=1e-12)
