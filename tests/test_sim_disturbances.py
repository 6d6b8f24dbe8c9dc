"""Simulator disturbances against the truth: blackouts (scans dropped, odometry integrating
on), kidnaps (truth carried, odometry blind to it), absolute fixes (noise statistics,
seeding, outages), the written files and the ``simulate`` options."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.geometry import compose, relative
from vorslam.io import open_log, read_fixes, read_tum
from vorslam.sim.laser import scan_ranges
from vorslam.sim.simulate import FixModel, Kidnap, TimeWindow, simulate, write_simulation
from vorslam.sim.world import is_free, load_world


@pytest.fixture(scope="module")
def corridor(worlds_dir):
    return load_world(worlds_dir / "arched_corridor.geojson")


@pytest.fixture(scope="module")
def undisturbed(corridor):
    return simulate(corridor, 4, steps=120)


def test_blackout_drops_exactly_the_scans_in_the_window(corridor, undisturbed):
    run = simulate(corridor, 4, steps=120, blackouts=[TimeWindow(6.0, 4.0)])
    t = undisturbed.timestamps
    inside = (t >= 6.0 - 1e-9) & (t < 10.0 - 1e-9)
    assert inside.sum() == 20  # 6.0, 6.2, ..., 9.8
    np.testing.assert_array_equal(run.timestamps, t[~inside])
    assert len(run) == 100 and run.steps_driven == 120
    assert [s.index for s in run.scans] == list(range(100))
    kept = [s for s, drop in zip(undisturbed.scans, inside, strict=True) if not drop]
    for a, b in zip(kept, run.scans, strict=True):
        assert a.timestamp == b.timestamp
        np.testing.assert_array_equal(a.ranges, b.ranges)  # same range-noise stream
    # The robot kept moving and the odometry kept integrating: the first scan after the gap
    # carries the odometry of the undisturbed run at that time, 4.2 s of motion later.
    np.testing.assert_array_equal(run.poses_odometry, undisturbed.poses_odometry[~inside])
    np.testing.assert_array_equal(run.poses_true, undisturbed.poses_true[~inside])
    after = int(np.flatnonzero(run.timestamps == 10.0)[0])
    moved = np.hypot(*(run.poses_true[after, :2] - run.poses_true[after - 1, :2]))
    assert moved > 10 * 0.18 and run.timestamps[after] - run.timestamps[after - 1] == \
        pytest.approx(4.2)
    assert run.distance_driven == pytest.approx(undisturbed.distance_driven)


def test_blackout_log_has_the_gap_and_odometry_lines_go_on(corridor, tmp_path):
    run = simulate(corridor, 4, steps=60, blackouts=[TimeWindow(2.0, 1.0),
                                                     TimeWindow(8.0, 0.5)])
    paths = write_simulation(run, tmp_path)
    lines = paths["log"].read_text().splitlines()
    assert sum(line.startswith("ROBOTLASER1 ") for line in lines) == 60 - 5 - 3
    assert sum(line.startswith("ODOM ") for line in lines) == 60
    scans = list(open_log(paths["log"]))
    gaps = np.diff([s.timestamp for s in scans])
    np.testing.assert_allclose(sorted(gaps)[-2:], [0.8, 1.2], atol=1e-9)
    truth = read_tum(paths["groundtruth"])
    np.testing.assert_array_equal(truth.timestamps, [s.timestamp for s in scans])
    parameters = json.loads(paths["parameters"].read_text())
    assert parameters["steps"] == 52 and parameters["steps_driven"] == 60
    assert parameters["blackouts"] == [{"start_s": 2.0, "duration_s": 1.0},
                                       {"start_s": 8.0, "duration_s": 0.5}]


def test_kidnap_moves_the_truth_and_not_the_odometry(corridor, undisturbed):
    offset = (1.0, 0.2, 0.6)
    run = simulate(corridor, 4, steps=120, kidnaps=[Kidnap(50, offset)], range_noise=False)
    np.testing.assert_array_equal(run.poses_true[:50], undisturbed.poses_true[:50])
    np.testing.assert_allclose(run.poses_true[50], compose(undisturbed.poses_true[50], offset),
                               atol=1e-12)
    # The odometry up to the kidnap is the undisturbed run's, draw for draw: the carrying
    # is invisible to the wheels (the true increment of step 50 includes it).
    np.testing.assert_array_equal(run.poses_odometry[:50], undisturbed.poses_odometry[:50])
    np.testing.assert_allclose(run.poses_odometry[50], undisturbed.poses_odometry[50],
                               rtol=0, atol=1e-12)
    true_step = relative(run.poses_true[49], run.poses_true[50])
    np.testing.assert_allclose(
        true_step, compose(relative(undisturbed.poses_true[49], undisturbed.poses_true[50]),
                           offset), atol=1e-12)
    # After it, the robot drives back to its path, in free space, and the scans are cast
    # from the true (carried) pose.
    assert is_free(corridor, run.poses_true[:, :2]).all()
    steps = np.hypot(*np.diff(run.poses_true[51:, :2], axis=0).T)
    assert steps.max() <= corridor.speed + 1e-9
    for k in (50, 51, 80):
        exact = scan_ranges(corridor.edges, compose(run.poses_true[k], run.laser_pose),
                            run.laser)
        valid = run.scans[k].valid
        np.testing.assert_allclose(run.scans[k].ranges[valid], exact[valid], atol=6e-4)
    assert run.kidnaps == (Kidnap(50, offset),)


def test_kidnap_into_a_wall_or_beyond_the_run_is_refused(corridor):
    with pytest.raises(ValueError, match="kidnap at step 30: .*inside a wall or outside"):
        simulate(corridor, 1, steps=60, kidnaps=[Kidnap(30, (0.0, 3.0, 0.0))])
    with pytest.raises(ValueError, match="kidnap at step 30: .*inside a wall"):
        simulate(corridor, 1, steps=60, kidnaps=[Kidnap(30, (0.8, 1.85, 0.0))])
    # beside a pillar (x 6.5-7.1, y -1.7..-1.3), the way back to the path crosses it
    with pytest.raises(ValueError, match="kidnap at step 30: driving back .*crosses a wall"):
        simulate(corridor, 1, steps=60, kidnaps=[Kidnap(30, (0.3, -1.15, 0.0))])
    with pytest.raises(ValueError, match="only 60 steps"):
        simulate(corridor, 1, steps=60, kidnaps=[Kidnap(60, (0.1, 0.0, 0.0))])
    with pytest.raises(ValueError, match="integer >= 1"):
        Kidnap(0, (0.0, 0.0, 0.0))


def test_fixes_are_the_truth_plus_the_stated_noise(corridor):
    run = simulate(corridor, 11, steps=500, fixes=FixModel(rate=1.0, sigma=0.3))
    fixes = run.fixes
    assert len(fixes) == 100  # t = 0, 1, ..., 99 s of a 99.8 s run
    np.testing.assert_array_equal(fixes.timestamps, np.arange(100.0))
    np.testing.assert_array_equal(fixes.sigma, 0.3)
    truth = run.poses_true[::5, :2]  # 1 Hz = every fifth 0.2 s scan
    residual = fixes.xy - truth
    # 200 N(0, 0.3²) draws: the mean within 4 standard errors, the variance within the
    # chi-square(200) 99.9 % interval.
    assert np.abs(residual.mean(axis=0)).max() < 4 * 0.3 / np.sqrt(100)
    ratio = np.mean(residual**2) / 0.3**2
    assert 0.70 < ratio < 1.35


def test_fixes_are_seeded_and_leave_the_log_unchanged(corridor, tmp_path):
    model = FixModel(rate=2.0, sigma=0.5)
    a = simulate(corridor, 5, steps=40, fixes=model)
    b = simulate(corridor, 5, steps=40, fixes=model)
    c = simulate(corridor, 6, steps=40, fixes=model)
    np.testing.assert_array_equal(a.fixes.xy, b.fixes.xy)
    assert not np.array_equal(a.fixes.xy, c.fixes.xy)
    plain = simulate(corridor, 5, steps=40)
    write_simulation(a, tmp_path / "a")
    write_simulation(plain, tmp_path / "plain")
    log = (tmp_path / "a" / "log.clf").read_bytes()
    assert log == (tmp_path / "plain" / "log.clf").read_bytes()
    assert not (tmp_path / "plain" / "fixes.txt").exists()
    back = read_fixes(tmp_path / "a" / "fixes.txt")
    np.testing.assert_array_equal(back.timestamps, a.fixes.timestamps)
    np.testing.assert_array_equal(back.xy, a.fixes.xy)
    np.testing.assert_array_equal(back.sigma, a.fixes.sigma)


def test_fix_outages_remove_only_their_fixes(corridor):
    full = simulate(corridor, 5, steps=100, fixes=FixModel(1.0, 0.5)).fixes
    windows = (TimeWindow(3.0, 4.0), TimeWindow(12.0, 0.5))
    cut = simulate(corridor, 5, steps=100, fixes=FixModel(1.0, 0.5, windows)).fixes
    keep = ~np.isin(full.timestamps, [3.0, 4.0, 5.0, 6.0, 12.0])
    np.testing.assert_array_equal(cut.timestamps, full.timestamps[keep])
    np.testing.assert_array_equal(cut.xy, full.xy[keep])


def test_simulate_command_with_every_disturbance(worlds_dir, tmp_path, capsys):
    world = str(worlds_dir / "arched_corridor.geojson")
    out = tmp_path / "run"
    assert main(["simulate", world, "-o", str(out), "--steps", "80", "--seed", "2",
                 "--blackout", "4:2", "--kidnap", "40:0.5,0.1,0.3", "--fixes", "1:0.5",
                 "--fix-outage", "1:2", "--fix-outage", "10:1"]) == 0
    text = capsys.readouterr().out
    assert "blackouts: 10 scans dropped" in text and "kidnap at step 40" in text
    parameters = json.loads((out / "simulation.json").read_text())
    assert parameters["kidnaps"] == [{"step": 40, "offset": [0.5, 0.1, 0.3]}]
    assert parameters["fixes"]["count"] == 16 - 3  # t = 0..15 s, without 1, 2 and 10
    assert parameters["fixes"]["outages"][1] == {"start_s": 10.0, "duration_s": 1.0}
    fixes = read_fixes(out / "fixes.txt")
    assert len(fixes) == 13 and (fixes.sigma == 0.5).all()
    truth = read_tum(out / "groundtruth.tum")
    assert len(truth) == 70


@pytest.mark.parametrize("options", [
    ["--blackout", "4"], ["--blackout", "4:-1"], ["--kidnap", "0:1,0,0"],
    ["--kidnap", "5:1,0"], ["--fixes", "0:1"], ["--fixes", "1"],
])
def test_simulate_command_refuses_malformed_disturbances(worlds_dir, tmp_path, capsys, options):
    world = str(worlds_dir / "arched_corridor.geojson")
    with pytest.raises(SystemExit) as caught:
        main(["simulate", world, "-o", str(tmp_path), *options])
    assert caught.value.code == 2
    assert "expected" in capsys.readouterr().err


def test_simulate_command_errors_on_impossible_disturbances(worlds_dir, tmp_path, capsys):
    world = str(worlds_dir / "arched_corridor.geojson")
    assert main(["simulate", world, "-o", str(tmp_path), "--steps", "40",
                 "--kidnap", "20:0,3,0"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "inside a wall" in err
    assert main(["simulate", world, "-o", str(tmp_path), "--fix-outage", "1:1"]) == 1
    assert "needs --fixes" in capsys.readouterr().err
