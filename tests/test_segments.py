"""Map recovery: the fix factor against finite differences, fixes recovering a known frame,
a kidnapped run rejoined by fixes, segments.csv on a blackout, bad fix files, and the
segment bookkeeping on hand-made joins. Truth from the simulator."""

from __future__ import annotations

import json
import math

import gtsam
import numpy as np
import pytest
from carmen_split import second_half

from vorslam.alignment import AlignmentConfig
from vorslam.config import Config, with_overrides
from vorslam.factors import fix_factor, fix_residual
from vorslam.fixes import Fixes
from vorslam.geometry import compose
from vorslam.io.fixes import read_fixes, write_fixes
from vorslam.io.results import read_csv_columns
from vorslam.io.tum import read_tum
from vorslam.recovery import FIXES, MAP, NOT_JOINED, FixPairing, SegmentTracker
from vorslam.runner import run_log

SCANMATCH = {"pipeline.predict_source": "scanmatch"}


# --------------------------------------------------------------------------- the factor


def _retract(pose: np.ndarray, delta: np.ndarray) -> np.ndarray:
    moved = gtsam.Pose2(*pose).retract(delta)
    return np.array([moved.x(), moved.y(), moved.theta()])


def test_fix_jacobians_match_finite_differences():
    rng = np.random.default_rng(4)
    for _ in range(20):
        pose = rng.uniform([-20, -20, -math.pi], [20, 20, math.pi])
        frame = rng.uniform([-50, -50, -math.pi], [50, 50, math.pi])
        measured = rng.uniform(-30, 30, 2)
        residual, j_pose, j_frame = fix_residual(pose, frame, measured)
        h = 1e-6
        for which, jac in ((0, j_pose), (1, j_frame)):
            numeric = np.zeros((2, 3))
            for k in range(3):
                delta = np.zeros(3)
                delta[k] = h
                args = [pose, frame]
                plus = list(args)
                minus = list(args)
                plus[which] = _retract(args[which], delta)
                minus[which] = _retract(args[which], -delta)
                numeric[:, k] = (fix_residual(plus[0], plus[1], measured)[0]
                                 - fix_residual(minus[0], minus[1], measured)[0]) / (2 * h)
            np.testing.assert_allclose(jac, numeric, atol=1e-6)
        # the residual is the fix's position error in the fixes' frame
        expected = compose(frame, np.array([*pose[:2], 0.0]))[:2] - measured
        np.testing.assert_allclose(residual, expected, atol=1e-12)


def test_the_gtsam_factor_is_the_residual_and_solves_a_frame():
    """Three nodes held by priors; fixes of them in a frame turned 30 deg and moved: the
    frame variable comes out as that transform, and the factor's error is the residual."""
    truth = np.array([100.0, -50.0, math.radians(30.0)])  # the map frame in the fixes' frame
    poses = np.array([[0.0, 0.0, 0.0], [5.0, 1.0, 0.3], [9.0, -2.0, 1.0]])
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)
    for n, pose in enumerate(poses):
        graph.add(gtsam.PriorFactorPose2(n, gtsam.Pose2(*pose), prior))
        values.insert(n, gtsam.Pose2(*pose))
        fix = compose(truth, np.array([*pose[:2], 0.0]))[:2]
        graph.add(fix_factor(n, 99, fix, np.eye(2) * 0.01))
    values.insert(99, gtsam.Pose2(80.0, -40.0, 0.0))
    factor = graph.at(graph.size() - 1)
    residual, _, _ = fix_residual(poses[2], np.array([80.0, -40.0, 0.0]),
                                  compose(truth, np.array([*poses[2, :2], 0.0]))[:2])
    np.testing.assert_allclose(factor.unwhitenedError(values), residual, atol=1e-9)
    solved = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize().atPose2(99)
    np.testing.assert_allclose([solved.x(), solved.y(), solved.theta()], truth, atol=1e-6)


def test_a_pose_prior_with_a_free_heading_is_not_a_position_factor():
    """Why the custom factor: PriorFactorPose2's translation residual is Logmap's, which a
    heading difference bends (0.5 m east off, 90 deg turned: not 0.5 m)."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1.0, 1e6]))
    prior = gtsam.PriorFactorPose2(0, gtsam.Pose2(0.0, 0.0, 0.0), noise)
    values = gtsam.Values()
    values.insert(0, gtsam.Pose2(0.5, 0.0, math.pi / 2))
    translation = np.asarray(prior.unwhitenedError(values))[:2]
    assert abs(np.linalg.norm(translation) - 0.5) > 0.05


# --------------------------------------------------------------------------- bookkeeping


def test_segment_joins_are_recorded_once_against_the_earliest_segment():
    tracker = SegmentTracker()
    config = AlignmentConfig(min_pairs=3, min_baseline=5.0)
    tracker.start(0, 0)
    for k in range(3):
        tracker.add_fix(0, k, k, np.array([3.0 * k, 0.0]), 0.5)
    assert tracker.fixes_determine(0, config)
    tracker.take_fixes(0)
    assert tracker.join(0, -1, FIXES, 2)
    assert tracker.segments[0].joined_by == NOT_JOINED  # it defined the frame
    tracker.start(10, 10, "kidnap", 9)
    tracker.add_fix(1, 10, 10, np.array([0.0, 0.0]), 0.5)
    tracker.add_fix(1, 11, 11, np.array([1.0, 0.0]), 0.5)
    tracker.add_fix(1, 12, 12, np.array([2.0, 0.0]), 0.5)
    assert not tracker.fixes_determine(1, config)  # 2 m of baseline: the heading is free
    tracker.start(20, 20, "scan_gap", 19)
    assert tracker.join(2, 1, MAP, 21)
    assert not tracker.join(2, 1, MAP, 22)
    assert (tracker.segments[2].joined_by, tracker.segments[2].joined_to) == (MAP, 1)
    assert tracker.join(2, -1, FIXES, 25)  # ties segment 1 to the fixes' frame through it
    assert tracker.tied_to_fixes(1) and tracker.component(1) == 0
    rows = tracker.rows()
    assert [(r["first_scan"], r["last_scan"], r["ended"]) for r in rows[:2]] == [
        (0, 9, "kidnap"), (10, 19, "scan_gap")]
    assert [r["joined_by"] for r in rows] == [NOT_JOINED, NOT_JOINED, MAP]
    again = SegmentTracker.from_json(tracker.state_json())
    assert again.rows() == rows


def test_each_fix_is_paired_with_one_scan():
    fixes = Fixes(np.array([0.0, 1.0, 2.0, 5.0]), np.array([[0, 0], [1, 0], [2, 0], [5, 0.0]]),
                  np.full(4, 0.5))
    pairing = FixPairing(fixes, max_gap=2.0)
    got = [pairing.at(t) for t in (0.0, 0.4, 1.0, 1.5, 1.7, 3.0)]
    assert got[0][0].tolist() == [0.0, 0.0]
    assert got[1] is None  # fix 0 is taken: no second pair through it
    assert got[2][0].tolist() == [1.0, 0.0]
    assert got[3] is None  # fix 1 taken
    assert got[4] is None
    assert got[5] is None  # fixes 2 and 5 are 3 s apart: no interpolation


# --------------------------------------------------------------------------- runs


def _simulate(world_dir, out, steps, seed, **kwargs):
    from vorslam.sim.simulate import simulate, write_simulation
    from vorslam.sim.world import load_world

    world = load_world(world_dir / "arched_corridor.geojson")
    write_simulation(simulate(world, seed, steps=steps, **kwargs), out)
    return out


def _ate(run_dir, sim_dir) -> float:
    run = read_tum(run_dir / "trajectory.tum")
    truth = read_tum(sim_dir / "groundtruth.tum")
    true_by_stamp = dict(zip(truth.stamps, truth.poses, strict=True))
    errors = [np.hypot(*(p[:2] - true_by_stamp[s][:2])) for s, p in
              zip(run.stamps, run.poses, strict=True)]
    return float(np.sqrt(np.mean(np.square(errors))))


def _config(**overrides):
    return with_overrides(Config(), {**SCANMATCH, "loops.enabled": False, **overrides})


@pytest.mark.slow
def test_fixes_recover_a_known_frame_and_leave_the_map_alone(worlds_dir, tmp_path):
    from vorslam.sim.simulate import FixModel

    sim = _simulate(worlds_dir, tmp_path / "sim", 100, 2, fixes=FixModel(1.0, 0.05))
    fixes = read_fixes(sim / "fixes.txt")
    truth = np.array([100.0, -50.0, math.radians(30.0)])  # the map frame in the fixes'
    c, s = math.cos(truth[2]), math.sin(truth[2])
    moved = Fixes(fixes.timestamps, fixes.xy @ np.array([[c, s], [-s, c]]) + truth[:2],
                  fixes.sigma)
    write_fixes(tmp_path / "moved.txt", moved)
    config = _config()
    world = run_log(sim / "log.clf", tmp_path / "world", config, fixes=sim / "fixes.txt",
                    handle_sigterm=False)
    other = run_log(sim / "log.clf", tmp_path / "moved", config, fixes=tmp_path / "moved.txt",
                    handle_sigterm=False)
    # simulated fixes are in the world frame, which is the map's (first pose = truth)
    frame_world = np.array(world.summary["backend"]["fix_frame"])
    frame_moved = np.array(other.summary["backend"]["fix_frame"])
    # 20 fixes of sigma 5 cm over ~18 m: the heading to ~0.3 deg, the position to ~2 cm
    assert np.hypot(*frame_world[:2]) < 0.05 and abs(frame_world[2]) < math.radians(0.5)
    assert np.hypot(*(frame_moved[:2] - truth[:2])) < 0.05
    assert abs(frame_moved[2] - truth[2]) < math.radians(0.5)
    # the fixes' frame is a free variable: moving it moves no pose of the map
    a = read_tum(tmp_path / "world" / "trajectory.tum").poses
    b = read_tum(tmp_path / "moved" / "trajectory.tum").poses
    assert np.abs(a - b).max() < 1e-3
    assert world.summary["backend"]["factors"]["fix"] == 20


@pytest.mark.slow
def test_a_kidnapped_run_is_rejoined_by_fixes(worlds_dir, tmp_path):
    from vorslam.sim.simulate import FixModel, Kidnap

    kidnap = [Kidnap(45, (2.0, 0.0, math.radians(45.0)))]
    plain = _simulate(worlds_dir, tmp_path / "plain", 100, 1, fixes=FixModel(1.0, 0.5))
    moved = _simulate(worlds_dir, tmp_path / "kidnap", 100, 1, fixes=FixModel(1.0, 0.5),
                      kidnaps=kidnap)
    config = _config()
    ate = {}
    for name, sim, fixes in (("plain", plain, plain / "fixes.txt"),
                             ("kidnap", moved, moved / "fixes.txt"), ("alone", moved, None)):
        result = run_log(sim / "log.clf", tmp_path / f"run_{name}", config, fixes=fixes,
                         handle_sigterm=False)
        ate[name] = _ate(tmp_path / f"run_{name}", sim)
        if name != "plain":
            assert [x["reason"] for x in result.summary["tracking_losses"]] == ["kidnap"]
            assert result.summary["segments"]["count"] == 2
    rows = (tmp_path / "run_kidnap" / "segments.csv").read_text().splitlines()
    assert rows[2].split(",")[4] == FIXES
    assert (tmp_path / "run_alone" / "segments.csv").read_text().splitlines()[2].split(",")[
        4] == NOT_JOINED
    # without fixes the second segment stays where dead reckoning put it (2 m, 45 deg off);
    # with them it is within the fixes' sigma (0.5 m) of the undisturbed run's error
    assert ate["alone"] > 1.0
    assert ate["kidnap"] < ate["plain"] + 0.5


@pytest.mark.slow
def test_segments_csv_on_a_blackout(worlds_dir, tmp_path):
    from vorslam.sim.simulate import TimeWindow

    sim = _simulate(worlds_dir, tmp_path / "sim", 60, 3, blackouts=[TimeWindow(4.0, 4.0)])
    result = run_log(sim / "log.clf", tmp_path / "run", _config(), handle_sigterm=False)
    lines = (tmp_path / "run" / "segments.csv").read_text().splitlines()
    assert lines == ["segment,first_scan,last_scan,ended,joined_by,joined_at,joined_to,fixes,"
                     "component",
                     "0,0,19,scan_gap,not_joined,-1,-1,0,0",
                     "1,20,39,end_of_log,not_joined,-1,-1,0,1"]
    summary = result.summary
    assert summary["segments"] == {"enabled": True, "count": 2, "joined": 0,
                                   "by": {NOT_JOINED: 1}, "components": 2}
    assert summary["backend"]["factors"]["segment_prior"] == 1
    # bridged: the gap keeps its dead-reckoned motion, so the segment starts tied
    bridged = run_log(sim / "log.clf", tmp_path / "bridged",
                      _config(**{"backend.bridge_gaps": True}), handle_sigterm=False)
    assert (tmp_path / "bridged" / "segments.csv").read_text().splitlines()[2] == (
        "1,20,39,end_of_log,odometry,20,0,0,0")
    assert "segment_prior" not in bridged.summary["backend"]["factors"]
    # the EKF alone has no segments: it says so, and writes no segments.csv
    ekf = run_log(sim / "log.clf", tmp_path / "ekf", _config(**{"backend.kind": "ekf"}),
                  handle_sigterm=False)
    assert ekf.summary["segments"]["enabled"] is False
    assert "graph" in ekf.summary["segments"]["note"]
    assert not (tmp_path / "ekf" / "segments.csv").exists()


def test_a_bad_fix_file_is_one_line_naming_file_and_line(worlds_dir, tmp_path, capsys):
    from vorslam.cli.main import main

    sim = _simulate(worlds_dir, tmp_path / "sim", 5, 1)
    bad = tmp_path / "fixes.txt"
    bad.write_text("# t x y sigma\n0.0 1.0 2.0 0.5\n1.0 1.5 nope 0.5\n")
    code = main(["run", str(sim / "log.clf"), "-o", str(tmp_path / "run"), "--quiet",
                 "--fixes", str(bad)])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1 and f"{bad}:3:" in err and "Traceback" not in err
    # and with the EKF back end, fixes are refused in one line too
    code = main(["run", str(sim / "log.clf"), "-o", str(tmp_path / "run2"), "--quiet",
                 "--fixes", str(sim / "groundtruth.tum"), "--set", "backend.kind=ekf"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1 and "graph" in err


@pytest.mark.slow
def test_a_resumed_run_with_fixes_and_a_segment_continues_exactly(worlds_dir, tmp_path):
    from vorslam.sim.simulate import FixModel, TimeWindow

    sim = _simulate(worlds_dir, tmp_path / "sim", 90, 3, blackouts=[TimeWindow(4.0, 4.0)],
                    fixes=FixModel(1.0, 0.3))
    config = _config()
    fixes = sim / "fixes.txt"
    whole = run_log(sim / "log.clf", tmp_path / "whole", config, fixes=fixes,
                    handle_sigterm=False)
    state = tmp_path / "state.npz"
    run_log(sim / "log.clf", tmp_path / "first", config, fixes=fixes, stop_after=35,
            save=state, handle_sigterm=False)
    resumed = run_log(sim / "log.clf", tmp_path / "resumed", config, fixes=fixes,
                      resume=state, handle_sigterm=False)
    for name in ("trajectory.tum", "segments.csv"):
        assert (tmp_path / "whole" / name).read_text() == (tmp_path / "resumed" / name
                                                           ).read_text(), name
    assert json.dumps(whole.summary["segments"]) == json.dumps(resumed.summary["segments"])


@pytest.mark.slow
def test_a_second_session_continues_the_saved_map(worlds_dir, tmp_path):
    from vorslam.sim.simulate import simulate, write_simulation
    from vorslam.sim.world import load_world

    sim = tmp_path / "sim"
    write_simulation(simulate(load_world(worlds_dir / "loop.geojson"), 1, steps=200), sim)
    config = _config()
    state = tmp_path / "first.npz"
    first = run_log(sim / "log.clf", tmp_path / "first", config, stop_after=100, save=state,
                    handle_sigterm=False)
    second_log = second_half(sim / "log.clf", 100, tmp_path / "second.clf")
    second = run_log(second_log, tmp_path / "second", config, map_state=state,
                     save=tmp_path / "merged.npz", handle_sigterm=False)
    summary = second.summary
    assert summary["scans"] == 100 and summary["continued_map"] == str(state)
    rows = (tmp_path / "second" / "segments.csv").read_text().splitlines()[1:]
    assert rows[0].startswith("0,0,99,end_of_session,")
    fields = rows[1].split(",")
    # the new session starts a segment at its first scan, numbered on from the saved ones
    assert fields[1:4] == ["100", "199", "end_of_log"]
    joined = fields[4] != NOT_JOINED
    # the trajectory is the new log's, in the saved map's frame: against the truth it is
    # within the error of one uninterrupted run plus the error it started with (the new
    # log's odometry pose at its first scan)
    truth = read_tum(sim / "groundtruth.tum")
    true_at = dict(zip(truth.stamps, truth.poses, strict=True))
    run = read_tum(tmp_path / "second" / "trajectory.tum")
    assert run.stamps == truth.stamps[100:]
    start_error = np.hypot(*(run.poses[0, :2] - true_at[run.stamps[0]][:2]))
    run_log(sim / "log.clf", tmp_path / "whole", config, handle_sigterm=False)
    one = read_tum(tmp_path / "whole" / "trajectory.tum")
    one_at = dict(zip(one.stamps, one.poses, strict=True))
    err_two = [np.hypot(*(p[:2] - true_at[s][:2])) for s, p in zip(run.stamps, run.poses,
                                                                  strict=True)]
    err_one = [np.hypot(*(one_at[s][:2] - true_at[s][:2])) for s in run.stamps]
    assert max(err_two) < max(err_one) + start_error + 0.1
    # the saved map's features are all still there; not joined, nothing moved them
    before = read_csv_columns(tmp_path / "first" / "features.csv")
    after = read_csv_columns(tmp_path / "second" / "features.csv")
    where = {i: k for k, i in enumerate(after["id"])}
    assert set(before["id"]) <= set(where) and len(where) > len(before["id"])
    moved = [np.hypot(float(before["x"][k]) - float(after["x"][where[i]]),
                      float(before["y"][k]) - float(after["y"][where[i]]))
             for k, i in enumerate(before["id"])]
    assert max(moved) < (0.05 if joined else 1e-3)
    assert first.summary["segments"]["count"] == 1
    # trajectory_sessions.tum: both sessions' scans, the new log's exactly trajectory.tum,
    # the saved session's re-solved (the session's own output is the pose it wrote)
    both = read_tum(tmp_path / "second" / "trajectory_sessions.tum")
    assert both.stamps == truth.stamps
    assert np.array_equal(both.poses[100:], run.poses)
    err_both = [np.hypot(*(p[:2] - true_at[s][:2])) for s, p in zip(both.stamps[:100],
                                                                   both.poses[:100],
                                                                   strict=True)]
    assert max(err_both) < max(err_one) + start_error + 0.1
    assert not (tmp_path / "first" / "trajectory_sessions.tum").exists()
    # the merged state continues again, and the third session's file has all three
    third = run_log(second_log, tmp_path / "third", config, map_state=tmp_path / "merged.npz",
                    handle_sigterm=False, stop_after=5)
    assert third.summary["segments"]["count"] == 3
    assert read_tum(tmp_path / "third" / "trajectory_sessions.tum").stamps == (
        truth.stamps + truth.stamps[100:105])


def test_a_resumed_second_session_continues_exactly(worlds_dir, tmp_path):
    sim = _simulate(worlds_dir, tmp_path / "sim", 60, 4)
    config = _config()
    state = tmp_path / "first.npz"
    run_log(sim / "log.clf", tmp_path / "first", config, stop_after=30, save=state,
            handle_sigterm=False)
    second_log = second_half(sim / "log.clf", 30, tmp_path / "second.clf")
    run_log(second_log, tmp_path / "whole", config, map_state=state, handle_sigterm=False)
    partway = tmp_path / "partway.npz"
    run_log(second_log, tmp_path / "partway", config, map_state=state, stop_after=12,
            save=partway, handle_sigterm=False)
    resumed = run_log(second_log, tmp_path / "resumed", config, resume=partway,
                      handle_sigterm=False)
    # the resumed session's scans keep their numbering on from the saved map's
    assert resumed.summary["scans"] == 30
    for name in ("trajectory.tum", "trajectory_online.tum", "trajectory_sessions.tum",
                 "segments.csv"):
        assert (tmp_path / "whole" / name).read_text() == (tmp_path / "resumed" / name
                                                           ).read_text(), name


def test_relocalisation_finds_a_scan_in_a_map_and_refuses_an_empty_one(worlds_dir):
    """A scan of the column hall against a map made of the other scans of the run (not its
    neighbours), from a dead-reckoned pose 1.5 m and 0.5 rad off: found at the true pose;
    against a map with nothing near, refused."""
    from vorslam.geometry import transform_points
    from vorslam.loops.config import LoopConfig
    from vorslam.relocalise import Relocalisation, relocalise
    from vorslam.sim.simulate import simulate
    from vorslam.sim.world import load_world

    run = simulate(load_world(worlds_dir / "column_hall.geojson"), 5, steps=30)
    map_points = np.concatenate([transform_points(run.poses_true[k], run.scans[k].points_robot())
                                 for k in range(30) if abs(k - 10) > 2])
    truth = run.poses_true[10]
    guess = compose(truth, np.array([1.2, -0.9, 0.5]))
    found = relocalise(run.scans[10].points_robot(), map_points, guess,
                       np.array([3.0, 3.0, 1.0]), LoopConfig())
    assert isinstance(found, Relocalisation), found
    assert np.hypot(*(found.pose[:2] - truth[:2])) < 0.05
    assert abs(found.pose[2] - truth[2]) < math.radians(1.0)
    assert np.all(np.linalg.eigvalsh(found.covariance) > 0)
    far = relocalise(run.scans[10].points_robot(), map_points + 100.0, guess,
                     np.array([3.0, 3.0, 1.0]), LoopConfig())
    assert far == "too_few_points"


def test_laser_odometry_failing_while_the_wheels_go_on_keeps_one_segment(worlds_dir, tmp_path):
    """The laser sees (almost) nothing for 15 scans; the wheel odometry goes on. The loss is
    reported, but the chain goes on with the wheels' motion: one segment, unless asked."""
    import dataclasses

    from vorslam.pipeline import SLAM
    from vorslam.sim.simulate import simulate
    from vorslam.sim.world import load_world

    sim = simulate(load_world(worlds_dir / "arched_corridor.geojson"), 3, steps=60)
    scans = []
    for k, scan in enumerate(sim.scans):
        if 20 <= k < 35:  # all but 3 beams gone: too few points for the laser odometry
            valid = np.zeros_like(scan.valid)
            valid[np.flatnonzero(scan.valid)[:3]] = True
            scan = dataclasses.replace(scan, valid=valid)
        scans.append(scan)
    counts = {}
    for split in (False, True):
        slam = SLAM(_config(**{"backend.segment_wheel_tracked": split}), simulated=True)
        for scan in scans:
            slam.step(scan)
        reasons = [loss["reason"] for loss in slam.tracking_losses()]
        assert "odometry_failed" in reasons
        counts[split] = len(slam.segments.rows())
    assert counts == {False: 1, True: 2}
