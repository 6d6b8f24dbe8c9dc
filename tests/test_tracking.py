"""Tracking-loss detection: each test on hand-made scan streams (the step reported, the
thresholds, the lost state), the kidnap statistic against its formula, and the monitor on
simulated blackout and kidnap logs against the undisturbed ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scanmatch import MatchResult
from vorslam.geometry import compose, relative
from vorslam.odometry import LaserOdometry, LaserOdometryConfig, OdometryResult
from vorslam.params import check_section
from vorslam.sim.simulate import Kidnap, TimeWindow, simulate
from vorslam.sim.world import load_world
from vorslam.tracking import (
    KIDNAP,
    ODOMETRY_FAILED,
    SCAN_GAP,
    TrackingConfig,
    TrackingMonitor,
    registration_innovation,
)

STEP = np.array([0.18, 0.0, 0.0])


def result(failed: bool = False, registration_pose=None, covariance=None, failure=None,
           inlier_ratio: float = 0.8, pose=None, increment=STEP,
           degenerate: bool = False) -> OdometryResult:
    """A laser-odometry step: robot at ``pose`` after ``increment``; the registration found
    ``registration_pose`` (default: the pose itself)."""
    pose = np.zeros(3) if pose is None else pose
    registration = MatchResult(
        pose=np.asarray(pose if registration_pose is None else registration_pose, float),
        covariance=np.diag([1e-4, 1e-4, 1e-5]) if covariance is None else covariance,
        inlier_ratio=inlier_ratio, failure=failure, degenerate=degenerate, converged=True)
    return OdometryResult(increment=np.asarray(increment, float), covariance=np.eye(3) * 1e-4,
                          pose=np.asarray(pose, float), registration=registration,
                          multistart=False, starts=1, failed=failed, guess="odometry")


# --------------------------------------------------------------------------- gaps


def feed_times(monitor: TrackingMonitor, times, wheel=STEP) -> list:
    return [monitor.update(k, t, 500, None, wheel) for k, t in enumerate(times)]


def test_a_gap_is_reported_at_the_first_scan_after_it():
    times = list(np.arange(0, 5, 0.2)) + list(np.arange(6.4, 8, 0.2))
    monitor = TrackingMonitor()
    reports = feed_times(monitor, times, wheel=np.array([2.0, 0.0, 0.0]))
    losses = [r for r in reports if r is not None]
    assert len(losses) == 1 and losses == monitor.losses
    loss = losses[0]
    assert loss.reason == SCAN_GAP and loss.step == loss.detected_step == 25
    assert loss.timestamp == pytest.approx(6.4) and loss.statistic == pytest.approx(1.6)
    assert "1.6 s without scans, median period 0.2 s, the odometry moved 2.00 m" in loss.detail


def test_gaps_under_the_thresholds_are_not_losses():
    base = list(np.arange(0, 5, 0.2))
    # at most max_scan_gap
    assert not any(feed_times(TrackingMonitor(), base + [5.8, 6.0], np.array([2, 0, 0.0])))
    # thinned log: scans 3 s apart, a 12 s gap is < 5 x median; 16 s is a loss
    thinned = list(np.arange(0, 60, 3.0))
    assert not any(feed_times(TrackingMonitor(), thinned + [69.0, 72.0], np.ones(3)))
    assert any(feed_times(TrackingMonitor(), thinned + [73.0, 76.0], np.ones(3)))
    # the robot stood still during the gap
    assert not any(feed_times(TrackingMonitor(), base + [9.0], np.zeros(3)))
    # no odometry: any long gap counts; a constant clock shows no gap
    assert any(feed_times(TrackingMonitor(), base + [9.0], None))
    assert not any(feed_times(TrackingMonitor(), [5.0] * 40, None))
    # switched off
    assert not any(feed_times(TrackingMonitor(TrackingConfig(max_scan_gap=0.0)), base + [90.0],
                              None))
    assert any(feed_times(TrackingMonitor(TrackingConfig(scan_gap_ratio=0.0)),
                          thinned + [69.0], None))


# --------------------------------------------------------------------------- failures


def test_failed_scans_in_a_row_are_reported_at_the_first_and_once():
    monitor = TrackingMonitor(TrackingConfig(max_failed_scans=4))
    pattern = [0, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0, 1, 1, 1, 1]
    reports = [monitor.update(k, 0.2 * k, 500,
                              result(failed=bool(f), failure="low_inlier_ratio" if f else None))
               for k, f in enumerate(pattern)]
    losses = [r for r in reports if r is not None]
    assert [(r.step, r.detected_step, r.reason) for r in losses] == [
        (5, 8, ODOMETRY_FAILED), (13, 16, ODOMETRY_FAILED)]
    assert "4 scans in a row (low_inlier_ratio x4)" in losses[0].detail
    assert monitor.lost  # the last scans still fail


def test_too_few_points_count_as_failures_without_laser_odometry():
    monitor = TrackingMonitor(TrackingConfig(max_failed_scans=3, min_points=20))
    points = [100, 5, 0, 19, 100, 100]
    reports = [monitor.update(k, 0.2 * k, n) for k, n in enumerate(points)]
    assert [r.step for r in reports if r is not None] == [1]
    assert "too_few_points x3" in monitor.losses[0].detail
    assert not monitor.lost  # scan 4 had points again


# --------------------------------------------------------------------------- kidnap


def test_registration_innovation_matches_its_formula():
    config = LaserOdometryConfig()
    previous = np.array([2.0, 1.0, 0.7])
    wheel = np.array([0.3, 0.05, 0.1])
    pose = compose(previous, np.array([0.31, 0.04, 0.12]))  # the odometry's fused pose
    offset = np.array([0.2, -0.1, 0.15])  # the registration, seen from the guess
    guess = compose(previous, wheel)
    covariance = np.diag([4e-4, 9e-4, 1e-4])
    # registration covariance given in the odometry frame: rotate the guess-frame one out
    c, s = math.cos(guess[2]), math.sin(guess[2])
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    step = result(pose=pose, increment=relative(previous, pose),
                  registration_pose=compose(guess, offset), covariance=rot @ covariance @ rot.T)
    chi2, d = registration_innovation(step, wheel, config)
    np.testing.assert_allclose(d, offset, atol=1e-12)
    distance = math.hypot(0.3, 0.05)
    sxy = config.odometry_sigma_xy + config.odometry_sigma_xy_per_metre * distance
    sth = config.odometry_sigma_theta + config.odometry_sigma_theta_per_metre * distance
    total = config.covariance_scale * np.diag(covariance) + np.array([sxy**2, sxy**2, sth**2])
    assert chi2 == pytest.approx(float(np.sum(offset**2 / total)), rel=1e-9)
    # a degenerate registration leaves its weakest direction (here y) to the guess
    degenerate = result(pose=pose, increment=relative(previous, pose),
                        registration_pose=compose(guess, offset),
                        covariance=rot @ covariance @ rot.T, degenerate=True)
    chi2_degenerate, _ = registration_innovation(degenerate, wheel, config)
    without_y = offset[[0, 2]] ** 2 / total[[0, 2]]
    assert chi2_degenerate == pytest.approx(float(without_y.sum()), rel=1e-5)


def kidnap_step(k: int, offset) -> OdometryResult:
    """A step whose registration lands ``offset`` away from the (zero) guess."""
    return result(pose=STEP, increment=STEP, registration_pose=compose(STEP, offset),
                  failed=True)


def test_a_kidnap_needs_confirmation_and_a_trusted_registration():
    far = np.array([0.4, 0.0, 0.7])
    good = result(pose=STEP, increment=STEP)
    monitor = TrackingMonitor()
    steps = [good, good, kidnap_step(2, far), kidnap_step(3, far), kidnap_step(4, far), good]
    reports = [monitor.update(k, 0.2 * k, 500, s, STEP) for k, s in enumerate(steps)]
    losses = [r for r in reports if r is not None]
    assert [(r.reason, r.step, r.detected_step) for r in losses] == [(KIDNAP, 2, 3)]
    assert losses[0].statistic > 100 and "40.1 deg" in losses[0].detail
    assert not monitor.lost  # scan 5 registered
    # a contradicting scan whose registration paired too few points to confirm, then two
    # good ones: tracking was lost at the first
    poor_first = result(pose=STEP, increment=STEP, registration_pose=compose(STEP, far),
                        inlier_ratio=0.3, failed=True)
    late = TrackingMonitor()
    steps = [good, good, poor_first, kidnap_step(3, far), kidnap_step(4, far)]
    reports = [late.update(k, 0.2 * k, 500, s, STEP) for k, s in enumerate(steps)]
    assert [(r.reason, r.step, r.detected_step) for r in reports if r] == [(KIDNAP, 2, 4)]
    assert "3 scans in a row" in late.losses[0].detail
    # a failed scan that does not contradict the odometry does not move the start
    quiet_fail = result(pose=STEP, increment=STEP, failed=True, failure="low_inlier_ratio",
                        inlier_ratio=0.1)
    monitor = TrackingMonitor()
    steps = [good, quiet_fail, kidnap_step(2, far), kidnap_step(3, far)]
    reports = [monitor.update(k, 0.2 * k, 500, s, STEP) for k, s in enumerate(steps)]
    assert [(r.reason, r.step, r.detected_step) for r in reports if r] == [(KIDNAP, 2, 3)]
    # far beyond the covariance but not by a kidnap's size (0.4 m, 17 deg): an odometry jump
    small = np.array([0.4, 0.0, math.radians(17.0)])
    jump = TrackingMonitor()
    steps = [good, kidnap_step(1, small), kidnap_step(2, small), good]
    assert registration_innovation(steps[1], STEP, LaserOdometryConfig())[0] > 30.66
    assert not any(jump.update(k, 0.2 * k, 500, s, STEP) for k, s in enumerate(steps))
    # one contradicting scan alone is not a kidnap
    single = TrackingMonitor()
    assert not any(single.update(k, 0.2 * k, 500, s, STEP) for k, s in
                   enumerate([good, kidnap_step(1, far), good, good]))
    # nor two that pair too few points
    poor = [result(pose=STEP, increment=STEP, registration_pose=compose(STEP, far),
                   inlier_ratio=0.3, failed=True) for _ in range(3)]
    assert not any(TrackingMonitor().update(k, 0.2 * k, 500, s, STEP)
                   for k, s in enumerate([good, *poor]))


def test_configuration_ranges():
    check_section(TrackingConfig(), "tracking")
    with pytest.raises(ValueError, match="tracking.kidnap_min_inlier_ratio"):
        check_section(TrackingConfig(kidnap_min_inlier_ratio=1.5), "tracking")
    assert TrackingMonitor(TrackingConfig(enabled=False)).update(0, 0.0, 0) is None


# --------------------------------------------------------------------------- simulated logs


def monitor_run(run) -> list:
    """The monitor on a simulated run with laser odometry and wheel odometry, as the
    pipeline feeds it."""
    odometry = LaserOdometry()
    monitor = TrackingMonitor()
    previous = None
    for scan in run.scans:
        wheel = None if previous is None else relative(previous, scan.odometry)
        previous = scan.odometry
        points = scan.points_robot()
        step = odometry.step(points, wheel, scan.laser_pose[:2])
        monitor.update(scan.index, scan.timestamp, len(points), step, wheel)
    return monitor.losses


@pytest.fixture(scope="module", params=["arched_corridor", "loop"])
def world(request, worlds_dir):
    return load_world(worlds_dir / f"{request.param}.geojson")


@pytest.mark.slow
def test_undisturbed_runs_lose_nothing(world):
    for seed in (0, 1):
        assert monitor_run(simulate(world, seed, steps=150)) == []


@pytest.mark.slow
def test_a_blackout_is_detected_at_the_first_scan_after_it(world):
    run = simulate(world, 1, steps=150, blackouts=[TimeWindow(15.0, 10.0)])
    losses = monitor_run(run)
    after = int(np.flatnonzero(run.timestamps >= 25.0 - 1e-9)[0])
    assert [(loss.reason, loss.step) for loss in losses] == [(SCAN_GAP, after)]
    assert losses[0].timestamp == pytest.approx(25.0)


@pytest.mark.slow
def test_a_kidnap_is_detected_at_its_scan(world):
    run = simulate(world, 1, steps=150, kidnaps=[Kidnap(75, (2.0, 0.0, math.radians(45)))])
    losses = monitor_run(run)
    assert [(loss.reason, loss.step, loss.detected_step) for loss in losses] == [
        (KIDNAP, 75, 76)]


# --------------------------------------------------------------------------- the pipeline


@pytest.mark.slow
def test_run_reports_the_losses_in_summary_json(worlds_dir, tmp_path, capsys):
    import json

    from vorslam.cli.main import main

    world = str(worlds_dir / "arched_corridor.geojson")
    for name, options in (("plain", []), ("blackout", ["--blackout", "4:4"]),
                          ("kidnap", ["--kidnap", "30:2,0,0.7854"])):
        assert main(["simulate", world, "-o", str(tmp_path / name), "--steps", "60",
                     "--seed", "3", *options]) == 0
    expected = {"plain": [], "blackout": [(20, 8.0, SCAN_GAP)],
                "kidnap": [(30, 6.0, KIDNAP)]}
    for name, losses in expected.items():
        out = tmp_path / name / "run"
        # laser odometry (the default for real logs) for the kidnap test; the blackout is
        # seen with the wheel odometry the simulated logs use by default
        extra = ["--set", "pipeline.predict_source=scanmatch"] if name != "blackout" else []
        assert main(["run", str(tmp_path / name / "log.clf"), "-o", str(out), "--quiet",
                     *extra]) == 0
        summary = json.loads((out / "summary.json").read_text())
        got = [(loss["step"], loss["timestamp"], loss["reason"])
               for loss in summary["tracking_losses"]]
        assert got == losses, name
        printed = capsys.readouterr().out
        if losses:
            step, _, reason = losses[0]
            assert f"tracking lost 1 time(s): scan {step} ({reason})" in printed
        else:
            assert "tracking lost" not in printed
    # the particle filters watch their scans the same way
    out = tmp_path / "blackout" / "fastslam"
    assert main(["run", str(tmp_path / "blackout" / "log.clf"), "-o", str(out), "--quiet",
                 "--method", "fastslam2", "--set", "fastslam.particles=8"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [(loss["step"], loss["reason"]) for loss in summary["tracking_losses"]] == [
        (20, SCAN_GAP)]


def test_a_saved_monitor_continues_as_if_never_stopped():
    far = np.array([0.4, 0.0, 0.7])
    good = result(pose=STEP, increment=STEP)
    failed = result(failed=True, failure="low_inlier_ratio", inlier_ratio=0.1)
    steps = ([good] * 5 + [failed] * 12 + [good] * 3 + [kidnap_step(0, far)] * 3 + [good] * 4)
    times = [0.2 * k for k in range(len(steps))]
    times[12:] = [t + 3.0 for t in times[12:]]  # a gap at scan 12, inside the failures
    config = TrackingConfig(max_failed_scans=4, gap_min_motion=0.1)
    whole = TrackingMonitor(config)
    for k, s in enumerate(steps):
        whole.update(k, times[k], 500, s, STEP)
    assert [x.reason for x in whole.losses] == [ODOMETRY_FAILED, SCAN_GAP, KIDNAP]
    for cut in (3, 7, 10, 13, 21, 22):
        first = TrackingMonitor(config)
        for k in range(cut):
            first.update(k, times[k], 500, steps[k], STEP)
        saved = {k: np.array(v) for k, v in first.state_dict().items()}
        resumed = TrackingMonitor(config)
        resumed.load_state_dict(saved)
        for k in range(cut, len(steps)):
            resumed.update(k, times[k], 500, steps[k], STEP)
        assert resumed.losses == whole.losses, cut


@pytest.mark.slow
def test_a_resumed_run_keeps_the_losses_before_the_save(worlds_dir, tmp_path):
    import json

    from vorslam.cli.main import main

    world = str(worlds_dir / "arched_corridor.geojson")
    assert main(["simulate", world, "-o", str(tmp_path / "sim"), "--steps", "50", "--seed", "3",
                 "--blackout", "4:4"]) == 0
    log = str(tmp_path / "sim" / "log.clf")
    state = tmp_path / "state.npz"
    assert main(["run", log, "-o", str(tmp_path / "whole"), "--quiet"]) == 0
    assert main(["run", log, "-o", str(tmp_path / "first"), "--quiet", "--stop-after", "25",
                 "--save", str(state)]) == 0
    assert main(["run", log, "-o", str(tmp_path / "resumed"), "--quiet", "--resume",
                 str(state)]) == 0
    losses = [json.loads((tmp_path / name / "summary.json").read_text())["tracking_losses"]
              for name in ("whole", "resumed")]
    assert losses[0] == losses[1] and [x["step"] for x in losses[0]] == [20]
