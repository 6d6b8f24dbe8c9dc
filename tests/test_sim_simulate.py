"""Simulated runs end to end: determinism, independent random streams, the written files in
the documented formats, reading them back, and the ``simulate`` and ``demo`` commands."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.sim.simulate import CORNERS_HEADER, simulate, write_simulation
from vorslam.sim.world import load_world

REPO_WORLDS = "data/worlds"


@pytest.fixture(scope="module")
def square_room(worlds_dir):
    return load_world(worlds_dir / "square_room.geojson")


def test_same_seed_gives_identical_files_and_different_seeds_differ(square_room, tmp_path):
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        write_simulation(simulate(square_room, seed, steps=40), tmp_path / name)
    log = {name: (tmp_path / name / "log.clf").read_bytes() for name in "abc"}
    assert log["a"] == log["b"]
    assert log["a"] != log["c"]
    truth = {name: (tmp_path / name / "groundtruth.tum").read_bytes() for name in "abc"}
    assert truth["a"] == truth["c"]  # the true motion does not depend on the seed


def test_a_generator_gives_the_same_run_as_its_seed(square_room):
    by_seed = simulate(square_room, 9, steps=10)
    by_generator = simulate(square_room, np.random.default_rng(9), steps=10)
    np.testing.assert_array_equal(by_seed.poses_odometry, by_generator.poses_odometry)
    for a, b in zip(by_seed.scans, by_generator.scans, strict=True):
        np.testing.assert_array_equal(a.ranges, b.ranges)


def test_range_noise_and_odometry_noise_are_independent_streams(square_room):
    default = simulate(square_room, 21, steps=30, noise="default")
    paper = simulate(square_room, 21, steps=30, noise="paper")
    quiet = simulate(square_room, 21, steps=30, noise="default", range_noise=False)
    for a, b in zip(default.scans, paper.scans, strict=True):
        np.testing.assert_array_equal(a.ranges, b.ranges)
    np.testing.assert_array_equal(default.poses_odometry, quiet.poses_odometry)
    assert not np.array_equal(default.poses_odometry, paper.poses_odometry)


def test_scans_carry_the_sensor_and_the_odometry(square_room):
    run = simulate(square_room, 1, steps=5)
    np.testing.assert_allclose(run.timestamps, [0.0, 0.2, 0.4, 0.6, 0.8])
    for k, scan in enumerate(run.scans):
        assert scan.index == k and scan.sensor == "urg04lx" and scan.num_beams == 683
        assert scan.max_range == 4.0 and scan.min_range == 0.02
        np.testing.assert_array_equal(scan.odometry, run.poses_odometry[k])
        assert scan.valid.mean() > 0.8


def test_noise_is_refused_without_a_generator(square_room):
    with pytest.raises(ValueError, match="no random generator"):
        simulate(square_room, None, steps=3)


def test_written_log_reads_back_exactly(square_room, tmp_path):
    logs = pytest.importorskip("vorslam.io.logs", reason="the log readers are not there yet")
    run = simulate(square_room, 2, steps=25, laser_pose=(0.1, -0.02, 0.05))
    paths = write_simulation(run, tmp_path)
    reader = logs.open_log(paths["log"])
    scans = list(reader)
    assert reader.meta.simulated
    assert reader.stats.bad_lines == 0
    assert len(scans) == len(run.scans)
    for written, read in zip(run.scans, scans, strict=True):
        assert read.index == written.index and read.timestamp == written.timestamp
        assert read.sensor == "urg04lx" and read.max_range == 4.0
        np.testing.assert_array_equal(read.valid, written.valid)
        np.testing.assert_array_equal(read.ranges[read.valid], written.ranges[written.valid])
        np.testing.assert_allclose(read.angles, written.angles, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(read.odometry, written.odometry)
        np.testing.assert_allclose(read.laser_pose, written.laser_pose, rtol=0, atol=1e-12)
    from vorslam.io.tum import read_tum

    truth = read_tum(paths["groundtruth"])
    assert truth.stamps == tuple(scan.stamp for scan in run.scans)
    np.testing.assert_array_equal(truth.timestamps, run.timestamps)
    np.testing.assert_allclose(truth.poses, run.poses_true, rtol=0, atol=1e-12)


def test_the_sample_log_is_what_the_simulator_writes(tmp_path, monkeypatch, worlds_dir):
    """``data/samples/square_room`` = ``vorslam simulate data/worlds/square_room.geojson
    -o data/samples/square_room --seed 0`` (all but the version in the header line)."""
    sample = worlds_dir.parent / "samples" / "square_room"
    monkeypatch.chdir(worlds_dir.parent.parent)
    assert main(["simulate", f"{REPO_WORLDS}/square_room.geojson", "-o", str(tmp_path),
                 "--seed", "0"]) == 0
    for name in ("log.clf", "groundtruth.tum", "corners.csv"):
        expected = (sample / name).read_text().splitlines()
        written = (tmp_path / name).read_text().splitlines()
        if name == "log.clf":
            expected, written = expected[1:], written[1:]
        assert written == expected, f"regenerate {sample / name}"


@pytest.fixture(scope="module")
def corridor_run(tmp_path_factory, worlds_dir):
    out = tmp_path_factory.mktemp("corridor")
    world = str(worlds_dir / "arched_corridor.geojson")
    assert main(["simulate", world, "-o", str(out), "--seed", "1"]) == 0
    return world, out


def test_simulate_command_writes_corners_csv(corridor_run):
    _, out = corridor_run
    lines = (out / "corners.csv").read_text().splitlines()
    assert lines[0] == CORNERS_HEADER == "id,x,y,phi,kind,angle"
    rows = [line.split(",") for line in lines[1:]]
    assert len(rows) == 220
    assert [int(r[0]) for r in rows] == list(range(len(rows)))
    for row in rows:
        assert len(row) == 6 and row[4] in ("concave", "convex")
        x, y, phi, angle = (float(row[i]) for i in (1, 2, 3, 5))
        assert -math.pi < phi <= math.pi and 0 < angle < 2 * math.pi
        assert (angle < math.pi) == (row[4] == "concave")


def test_simulate_command_writes_tum_ground_truth(corridor_run):
    _, out = corridor_run
    rows = np.array([[float(v) for v in line.split()]
                     for line in (out / "groundtruth.tum").read_text().splitlines()])
    assert rows.shape[1] == 8
    np.testing.assert_allclose(rows[:, 0], np.arange(len(rows)) * 0.2, atol=1e-9)
    np.testing.assert_array_equal(rows[:, 3], 0.0)  # z
    np.testing.assert_array_equal(rows[:, 4:6], 0.0)  # qx, qy
    np.testing.assert_allclose(np.hypot(rows[:, 6], rows[:, 7]), 1.0, atol=1e-12)
    np.testing.assert_allclose(rows[0, 1:3], [0.6, -0.35])
    assert 500 <= len(rows) <= 530


def test_simulate_command_writes_robotlaser1_lines(corridor_run):
    world, out = corridor_run
    lines = (out / "log.clf").read_text().splitlines()
    assert re.fullmatch(rf"# vorslam simulate {re.escape(world)} seed=1 noise=default "
                        r"version=\S+", lines[0])
    assert "PARAM robot_front_laser_max 4 " in "\n".join(lines[1:3]) + " "
    lasers = [line.split() for line in lines if line.startswith("ROBOTLASER1 ")]
    odoms = [line.split() for line in lines if line.startswith("ODOM ")]
    truth = (out / "groundtruth.tum").read_text().splitlines()
    assert len(lasers) == len(odoms) == len(truth)
    for k, fields in enumerate(lasers):
        n = int(fields[8])
        assert n == 683 and len(fields) == 24 + n
        start, fov, resolution, max_range = (float(v) for v in fields[2:6])
        assert start == pytest.approx(-341 * math.pi / 512, abs=1e-12)
        assert fov == pytest.approx(682 * math.pi / 512, abs=1e-9)
        assert resolution == pytest.approx(math.pi / 512, abs=1e-15)
        assert max_range == 4.0
        ranges = np.array(fields[9:9 + n], dtype=float)
        assert np.all((ranges == 0) | ((ranges >= 0.02) & (ranges < 4.0)))
        assert fields[9 + n] == "0"  # no remissions
        assert float(fields[-3]) == pytest.approx(0.2 * k) == float(truth[k].split()[0])
        # robot pose (odometry) = the ODOM pose of the same scan
        assert fields[-11:-8] == odoms[k][1:4]
    parameters = json.loads((out / "simulation.json").read_text())
    assert parameters["seed"] == 1 and parameters["steps"] == len(lasers)
    assert parameters["odometry_noise"]["profile"] == "default"


def test_simulate_command_errors(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "absent.geojson"), "-o", str(tmp_path)]) == 1
    assert "absent.geojson: cannot read" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_command_runs_the_whole_system(tmp_path, capsys):
    # The README's first command; a shortened corridor keeps the suite quick.
    assert main(["demo", "-o", str(tmp_path / "demo"), "--steps", "120"]) == 0
    png = tmp_path / "demo" / "demo.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    for name in ("log.clf", "groundtruth.tum", "corners.csv", "simulation.json"):
        assert (tmp_path / "demo" / "sim" / name).is_file()
    for name in ("partition.png", "vsvb.png", "run/eval.json", "run/trajectory.tum",
                 "run/local_maps.npz", "run/cells.geojson", "run/map.pgm"):
        assert (tmp_path / "demo" / name).is_file(), name
    out = capsys.readouterr().out
    assert str(png) in out and "precision" in out
    assert "trajectory error (ATE, trajectory.tum)" in out and "last pose" in out
    assert "deferred" in out and "caught by the checks" in out
