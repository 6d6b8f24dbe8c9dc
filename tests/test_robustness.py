"""Robustness suite: awkward but real-world logs run end to end through
:func:`vorslam.runner.run_log` or the ``vorslam`` CLI, and the outputs checked against the
docs/method.md section 5 contract and against the simulator's truth.

Cases: every beam invalid; duplicated and non-increasing timestamps; the beam count
changing mid-log; a robot standing still for 1000 scans; SIGTERM in the middle of a run
(a real subprocess, and a deterministic in-process signal delivered inside a step);
garbage lines and a truncated last line, strict and ``--lenient``.

The logs are small and written to ``tmp_path``: simulated scans of the square room
(:mod:`vorslam.sim`) through :class:`~vorslam.io.carmen_writer.CarmenWriter`, or FLASER
lines built here. A log written with the simulator's header comment is "simulated" (the
filter predicts with wheel odometry); without it, it is taken as a real log (laser
odometry), so both prediction paths meet each case.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.config import Config, with_overrides
from vorslam.errors import LogFormatError
from vorslam.io import log_info
from vorslam.io.carmen_writer import CarmenWriter
from vorslam.io.maps import read_cells_geojson, read_local_maps_npz, read_map_yaml, read_pgm
from vorslam.io.options import LogOptions
from vorslam.io.results import ASSOCIATION_COLUMNS, read_csv_columns, read_pose_covariance
from vorslam.io.tum import read_tum
from vorslam.runner import run_log
from vorslam.scan import Scan
from vorslam.sim import Simulation, load_world, simulate
from vorslam.sim.simulate import log_header

RUN_FILES = ("trajectory.tum", "pose_covariance.csv", "features.csv", "associations.csv",
             "config.toml", "summary.json", "local_maps.npz", "cells.geojson", "map.pgm",
             "map.yaml")

ROOM_STEPS = 40


# --------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def room(worlds_dir: Path) -> Simulation:
    """40 simulated scans of the square room (seed 3, default odometry noise)."""
    return simulate(load_world(worlds_dir / "square_room.geojson"), 3, steps=ROOM_STEPS)


def write_log(path: Path, sim: Simulation, scans: list[Scan], simulated: bool = True) -> Path:
    """``scans`` as ROBOTLASER1 + ODOM lines; ``simulated`` writes the simulator's header."""
    with CarmenWriter(path) as log:
        if simulated:
            log.comment(log_header(sim))
        for scan in scans:
            log.robotlaser1(scan)
            log.odom(scan.odometry, scan.timestamp)
    return path


def restamped(scan: Scan, stamp: str, index: int | None = None) -> Scan:
    """``scan`` with the log timestamp ``stamp`` (and another index)."""
    return dataclasses.replace(scan, stamp=stamp, timestamp=float(stamp),
                               index=scan.index if index is None else index)


def flaser_line(ranges, odom, stamp: str) -> str:
    pose = " ".join(repr(float(v)) for v in odom)
    readings = " ".join(str(r) for r in ranges)
    return f"FLASER {len(ranges)} {readings} {pose} {pose} {stamp} host {stamp}"


def check_outputs(out: Path, scans: int) -> dict:
    """Every result file (README) exists and parses; the per-scan files hold ``scans`` rows that
    agree with each other and with the summary. Returns the summary."""
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"] == scans
    trajectory = read_tum(out / "trajectory.tum")
    assert len(trajectory) == scans
    assert np.isfinite(trajectory.poses).all()
    stamps, cov = read_pose_covariance(out / "pose_covariance.csv")
    assert stamps == list(trajectory.stamps)
    assert np.isfinite(cov).all()
    # positive semi-definite (the first pose is known exactly: zero covariance)
    assert (np.linalg.eigvalsh(cov) > -1e-12).all()
    header = (out / "associations.csv").read_text().splitlines()[0].split(",")
    assert tuple(header[:11]) == ASSOCIATION_COLUMNS
    assoc = read_csv_columns(out / "associations.csv")
    assert set(assoc["decision"]) <= {"matched", "new", "rejected"}
    if scans:
        assert {int(s) for s in assoc["step"]} <= set(range(summary["last_step"] + 1))
    features = read_csv_columns(out / "features.csv")
    ids = {int(i) for i in features["id"]}
    assert len(ids) == summary["features"]
    assert set(features["kind"]) <= {"concave", "convex"}
    assert set(read_local_maps_npz(out / "local_maps.npz")) == ids
    assert set(read_cells_geojson(out / "cells.geojson")) <= ids
    image = read_pgm(out / "map.pgm")
    assert image.ndim == 2 and image.size > 0
    assert read_map_yaml(out / "map.yaml")["image"] == "map.pgm"
    tomllib.loads((out / "config.toml").read_text())
    return summary


def created_ids(out: Path) -> set[int]:
    """Features that ``associations.csv`` says were created."""
    assoc = read_csv_columns(out / "associations.csv")
    return {int(c) for c, d in zip(assoc["chosen"], assoc["decision"], strict=True)
            if d == "new"}


def position_errors(out: Path, truth_xy: np.ndarray) -> np.ndarray:
    trajectory = read_tum(out / "trajectory.tum")
    return np.hypot(*(trajectory.poses[:, :2] - truth_xy).T)


# --------------------------------------------------------------------------- invalid beams


@pytest.mark.parametrize("reading", ["81.9", "0"], ids=["max-range", "zero"])
def test_scans_with_every_beam_invalid(tmp_path: Path, reading: str) -> None:
    """FLASER at the SICK no-return code (81.9 m) or 0 in every beam: no points, no corners.
    The run finishes with every file, zero features, and follows the wheel odometry."""
    odometry = np.array([[0.1 * k, 0.02 * k, 0.03 * k] for k in range(20)])
    lines = [flaser_line([reading] * 180, odometry[k], f"{100 + 0.2 * k:.3f}")
             for k in range(20)]
    log = tmp_path / "invalid.clf"
    log.write_text("\n".join(lines) + "\n")
    result = run_log(log, tmp_path / "out", Config())
    summary = check_outputs(tmp_path / "out", 20)
    assert result.summary["features"] == summary["features"] == 0
    assert not summary["interrupted"]
    assert sum(1 for _ in (tmp_path / "out" / "associations.csv").open()) == 1  # header only
    assert read_local_maps_npz(tmp_path / "out" / "local_maps.npz") == {}
    # laser odometry has nothing to register: it says why, and the wheel odometry is used
    assert summary["odometry"]["failures"].get("too_few_points", 0) >= 19
    poses = read_tum(tmp_path / "out" / "trajectory.tum").poses
    np.testing.assert_allclose(poses, odometry, atol=1e-9)


def test_simulated_scans_with_every_beam_invalid(tmp_path: Path, room: Simulation) -> None:
    """The simulator's "no return" (0) in every beam of a simulated log (odometry
    prediction): zero features, the trajectory is the odometry."""
    scans = [dataclasses.replace(s, valid=np.zeros_like(s.valid)) for s in room.scans]
    log = write_log(tmp_path / "log.clf", room, scans)
    run_log(log, tmp_path / "out", Config())
    summary = check_outputs(tmp_path / "out", ROOM_STEPS)
    assert summary["features"] == 0 and summary["counts"].get("new", 0) == 0
    poses = read_tum(tmp_path / "out" / "trajectory.tum").poses
    np.testing.assert_allclose(poses, room.poses_odometry, atol=1e-9)


# --------------------------------------------------------------------------- timestamps


DUPLICATED_AT = (10, 20)  # scan k gets the stamp of scan k - 1
EARLIER_AT = 30  # gets a stamp 1 s before its predecessor's


@pytest.mark.parametrize("simulated", [True, False], ids=["odometry", "laser-odometry"])
def test_duplicated_and_nonincreasing_timestamps(tmp_path: Path, room: Simulation,
                                                 simulated: bool, capsys) -> None:
    """The readers report such timestamps (counted, never reordered, no error; docs/method.md
    section 5): the run keeps the log order and the stamps verbatim, counts the steps exactly,
    and the trajectory stays on the truth (a zero time step does not break the prediction)."""
    stamps = [f"{0.2 * k:.1f}" for k in range(ROOM_STEPS)]
    for k in DUPLICATED_AT:
        stamps[k] = stamps[k - 1]
    stamps[EARLIER_AT] = f"{0.2 * (EARLIER_AT - 1) - 1.0:.1f}"
    scans = [restamped(s, stamps[k]) for k, s in enumerate(room.scans)]
    log = write_log(tmp_path / "log.clf", room, scans, simulated=simulated)
    summary = run_log(log, tmp_path / "out", with_overrides(Config(), {
        "pipeline.method": "nn"})).summary
    check_outputs(tmp_path / "out", ROOM_STEPS)
    assert summary["log_stats"]["nonincreasing_timestamps"] == 3
    assert not summary["log_stats"]["constant_timestamps"]
    assert list(read_tum(tmp_path / "out" / "trajectory.tum").stamps) == stamps
    assert position_errors(tmp_path / "out", room.poses_true[:, :2]).max() < 0.05
    # ``vorslam info`` tells the user
    assert main(["info", str(log)]) == 0
    assert "3 of 39 steps not increasing" in capsys.readouterr().out


def test_constant_timestamps_restamped_from_index(tmp_path: Path, room: Simulation) -> None:
    """All-zero timestamps: reported as constant; ``--time-from-index`` stamps scan k with
    k × PERIOD, which the trajectory then carries."""
    scans = [restamped(s, "0") for s in room.scans]
    log = write_log(tmp_path / "log.clf", room, scans)
    nn = with_overrides(Config(), {"pipeline.method": "nn"})
    summary = run_log(log, tmp_path / "plain", nn).summary
    assert summary["log_stats"]["constant_timestamps"]
    assert summary["log_stats"]["nonincreasing_timestamps"] == ROOM_STEPS - 1
    assert summary["log_duration_s"] == 0.0
    run_log(log, tmp_path / "out", nn, LogOptions(time_from_index=0.2))
    check_outputs(tmp_path / "out", ROOM_STEPS)
    trajectory = read_tum(tmp_path / "out" / "trajectory.tum")
    np.testing.assert_allclose([float(s) for s in trajectory.stamps],
                               0.2 * np.arange(ROOM_STEPS), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- beam count


@pytest.mark.parametrize("simulated", [True, False], ids=["odometry", "laser-odometry"])
def test_beam_count_changing_mid_log(tmp_path: Path, room: Simulation, simulated: bool) -> None:
    """From scan 20 on every second beam is dropped (683 -> 342 beams, twice the angular
    step). The readers take each message's own layout (documented: ROBOTLASER1 states its
    start angle and resolution), ``info`` lists both counts, and the run maps on."""
    half = ROOM_STEPS // 2
    scans = [s if k < half else dataclasses.replace(
        s, angles=s.angles[::2], ranges=s.ranges[::2], valid=s.valid[::2])
        for k, s in enumerate(room.scans)]
    log = write_log(tmp_path / "log.clf", room, scans, simulated=simulated)
    info = log_info(log)
    assert info["beam_counts"] == {"342": half} and info["beams"] == 683
    beams = [s.num_beams for s in log_reader_scans(log)]
    assert beams == [683] * half + [342] * half
    # the full method on the wheel-odometry path (local maps and shape checks meet both
    # layouts), nn on the laser-odometry path
    method = "vorslam" if simulated else "nn"
    summary = run_log(log, tmp_path / "out", with_overrides(Config(), {
        "pipeline.method": method})).summary
    check_outputs(tmp_path / "out", ROOM_STEPS)
    assert summary["features"] >= 6  # the room's 8 corners, most of them seen
    assert position_errors(tmp_path / "out", room.poses_true[:, :2]).max() < 0.05


def log_reader_scans(log: Path) -> list[Scan]:
    from vorslam.io import open_log

    return list(open_log(log))


def test_flaser_beam_count_changing_mid_log(tmp_path: Path) -> None:
    """FLASER 180 then 361 beams: each line's own count gives its angles (180 beams: 1°
    steps from -90°; 361: 0.5° steps to +90°), not an error."""
    rng = np.random.default_rng(5)
    lines = [flaser_line(np.round(rng.uniform(1, 5, n), 3), (0, 0, 0), f"{k}.5")
             for k, n in enumerate([180, 180, 361, 361, 180])]
    log = tmp_path / "flaser.clf"
    log.write_text("\n".join(lines) + "\n")
    scans = log_reader_scans(log)
    assert [s.num_beams for s in scans] == [180, 180, 361, 361, 180]
    np.testing.assert_allclose(np.diff(scans[0].angles), np.radians(1.0))
    np.testing.assert_allclose(np.diff(scans[2].angles), np.radians(0.5))
    np.testing.assert_allclose(scans[2].angles[[0, -1]], [-np.pi / 2, np.pi / 2])
    assert log_info(log)["beam_counts"] == {"361": 2}


# --------------------------------------------------------------------------- standstill


STANDSTILL = 1000


@pytest.mark.slow
def test_long_standstill_is_skipped(tmp_path: Path, room: Simulation) -> None:
    """10 scans of driving, then the last one 1000 more times (same odometry, time going
    on). With the standstill thresholds set (their default, 0, processes every scan) the
    1000 scans are skipped and counted; the map and the pose do not move, the skipped scans
    get the pose at their time, and that pose is the truth's within 3 cm."""
    driving = room.scans[:10]
    last = driving[-1]
    still = [restamped(last, repr(round(last.timestamp + 0.2 * j, 9)), index=9 + j)
             for j in range(1, STANDSTILL + 1)]
    log = write_log(tmp_path / "log.clf", room, driving + still)
    # a coarse occupancy grid: each skipped scan is still drawn into it, the run's main cost
    config = with_overrides(Config(), {"pipeline.min_translation": 0.01,
                                       "pipeline.min_rotation": 0.01,
                                       "output.occupancy_resolution": 0.25})
    features_after_driving = run_log(log, tmp_path / "drive", config,
                                     stop_after=10).summary["features"]
    summary = run_log(log, tmp_path / "out", config).summary
    check_outputs(tmp_path / "out", 10 + STANDSTILL)
    assert summary["counts"]["skipped_standstill"] == STANDSTILL
    assert summary["features"] == features_after_driving > 0
    poses = read_tum(tmp_path / "out" / "trajectory.tum").poses
    np.testing.assert_array_equal(poses[10:], np.repeat(poses[9:10], STANDSTILL, axis=0))
    assert np.hypot(*(poses[-1, :2] - room.poses_true[9, :2])) < 0.03
    _, cov = read_pose_covariance(tmp_path / "out" / "pose_covariance.csv")
    np.testing.assert_array_equal(cov[10:], np.repeat(cov[9:10], STANDSTILL, axis=0))
    assoc = read_csv_columns(tmp_path / "out" / "associations.csv")
    assert max(int(s) for s in assoc["step"]) <= 9  # nothing observed while skipped


# --------------------------------------------------------------------------- SIGTERM


@pytest.mark.slow
def test_sigterm_mid_run_leaves_valid_outputs(tmp_path: Path, worlds_dir: Path) -> None:
    """``vorslam run`` as a subprocess on a 600-scan simulated log; SIGTERM once the first
    rows reach trajectory_online.tum. Exit 130 without a traceback; every file valid, the rows
    match the processed scans, and summary.json says interrupted."""
    sim = simulate(load_world(worlds_dir / "square_room.geojson"), 4, steps=600)
    log = write_log(tmp_path / "log.clf", sim, sim.scans)
    out = tmp_path / "out"
    env = {**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "vorslam", "run", str(log), "-o", str(out), "--method", "nn",
         "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        # the per-scan file (trajectory.tum, the final answer, comes only at the end)
        trajectory = out / "trajectory_online.tum"
        while not (trajectory.is_file() and trajectory.stat().st_size > 0):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "no trajectory rows within 60 s"
            time.sleep(0.05)
        process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    assert 0 < summary["scans"] < len(sim)
    check_outputs(out, summary["scans"])
    assert f"interrupted after {summary['scans']} scans" in stdout
    stamps = list(read_tum(out / "trajectory.tum").stamps)
    assert stamps == [s.stamp for s in sim.scans[:summary["scans"]]]


def _sigterm_inside_a_step_that_creates_a_feature(monkeypatch) -> None:
    """Make SIGTERM arrive inside ``SLAM.step``, right after it added a feature (the first
    step after the first that does): where a real signal lands most of the time, since
    the run spends its time inside steps."""
    from vorslam.pipeline import SLAM

    original = SLAM._add_features
    sent = []

    def add_features(self, *args, **kwargs):
        before = self.num_features
        result = original(self, *args, **kwargs)
        if self.steps_done > 0 and self.num_features > before and not sent:
            sent.append(self.steps_done)
            os.kill(os.getpid(), signal.SIGTERM)
        return result

    monkeypatch.setattr(SLAM, "_add_features", add_features)


def test_sigterm_inside_a_step_keeps_whole_steps(tmp_path: Path, room: Simulation,
                                                 monkeypatch) -> None:
    """The interrupted run's files describe whole steps only: the trajectory, the summary
    and the map agree (the part that holds either way)."""
    _sigterm_inside_a_step_that_creates_a_feature(monkeypatch)
    log = write_log(tmp_path / "log.clf", room, room.scans)
    summary = run_log(log, tmp_path / "out", Config()).summary
    assert summary["interrupted"]
    check_outputs(tmp_path / "out", summary["scans"])
    assert 0 < summary["scans"] < ROOM_STEPS


def test_sigterm_inside_a_step_no_feature_without_its_row(tmp_path: Path, room: Simulation,
                                                          monkeypatch) -> None:
    """Every feature of features.csv was created by a 'new' row of associations.csv (the
    contract's bookkeeping), also after SIGTERM."""
    _sigterm_inside_a_step_that_creates_a_feature(monkeypatch)
    log = write_log(tmp_path / "log.clf", room, room.scans)
    summary = run_log(log, tmp_path / "out", Config()).summary
    assert summary["interrupted"]
    features = {int(i) for i in read_csv_columns(tmp_path / "out" / "features.csv")["id"]}
    assert features == created_ids(tmp_path / "out")


def _fail_in_step(monkeypatch, from_step: int) -> None:
    """Make ``SLAM.step`` raise an internal error from step ``from_step`` on (a bug, not bad
    input), in the middle of the step."""
    from vorslam.pipeline import SLAM

    original = SLAM._add_features

    def add_features(self, *args, **kwargs):
        if self.steps_done >= from_step:
            raise RuntimeError("injected failure")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(SLAM, "_add_features", add_features)


@pytest.mark.parametrize("from_step", [0, 5])
def test_a_failed_step_is_the_error_reported(tmp_path: Path, room: Simulation, monkeypatch,
                                             from_step: int) -> None:
    """The step's own error reaches the caller and summary.json, also when the run failed
    before its first pose (the end-of-run work once raised a TypeError of its own there)."""
    _fail_in_step(monkeypatch, from_step)
    log = write_log(tmp_path / "log.clf", room, room.scans)
    with pytest.raises(RuntimeError, match="injected failure"):
        run_log(log, tmp_path / "out", Config(), save=tmp_path / "state.npz",
                handle_sigterm=False)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["error"].startswith("injected failure")
    assert summary["scans"] == from_step


def test_an_end_of_run_failure_does_not_hide_the_steps(tmp_path: Path, room: Simulation,
                                                       monkeypatch) -> None:
    """When the end-of-run work fails too after a failed step, the step's error is raised
    and both are in summary.json."""
    import vorslam.runner

    def broken_finish(*args, **kwargs):
        raise TypeError("teardown failure")

    _fail_in_step(monkeypatch, 5)
    monkeypatch.setattr(vorslam.runner, "_finish", broken_finish)
    log = write_log(tmp_path / "log.clf", room, room.scans)
    with pytest.raises(RuntimeError, match="injected failure"):
        run_log(log, tmp_path / "out", Config(), handle_sigterm=False)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert "injected failure" in summary["error"] and "teardown failure" in summary["error"]
    assert summary["scans"] == 5


# --------------------------------------------------------------------------- garbage lines


GARBAGE = ["3.14 is not a message name", "ROBOTLASER1 0 -2.09 4.18 garbage", "\x00\x01\x02 7",
           "ODOM 1 2 3"]
UNKNOWN = "hello world"  # starts like a message name: an unknown message, skipped (not bad)


def damaged_log(tmp_path: Path, room: Simulation) -> tuple[Path, dict[int, str], int]:
    """The room's simulated log with garbage lines inserted and its last scan line cut in
    half (no ODOM after it, no final newline). Returns the log, the 1-based numbers of the
    bad lines (with the text each reason must name) and the number of good scans."""
    clean = write_log(tmp_path / "clean.clf", room, room.scans)
    lines = clean.read_text().splitlines()
    assert lines[-1].startswith("ODOM") and lines[-2].startswith("ROBOTLASER1")
    lines.pop()  # the last ODOM: the truncated scan becomes the last line
    last = lines.pop().split()
    at = [10, 31, 52, 73]  # 0-based positions in the final list, ascending
    for position, garbage in zip(at, GARBAGE, strict=True):
        lines.insert(position, garbage)
    lines.insert(60, UNKNOWN)
    lines.append(" ".join(last[: len(last) // 2]))
    log = tmp_path / "damaged.clf"
    log.write_text("\n".join(lines))  # the truncated line has no newline
    bad = {at[0] + 1: "not a CARMEN message", at[1] + 1: "ROBOTLASER1",
           at[2] + 1: "not a CARMEN message", at[3] + 1 + 1: "ODOM needs 10 fields",
           len(lines): "truncated"}
    return log, bad, ROOM_STEPS - 1


def test_garbage_strict_names_file_and_line(tmp_path: Path, room: Simulation, capsys) -> None:
    log, bad, _ = damaged_log(tmp_path, room)
    first = min(bad)
    with pytest.raises(LogFormatError) as caught:
        run_log(log, tmp_path / "api", Config())
    assert caught.value.line == first and caught.value.path == str(log)
    assert bad[first] in str(caught.value)
    # The partial results say why the run stopped (not a finished run's summary).
    summary = json.loads((tmp_path / "api" / "summary.json").read_text())
    assert summary["error"] == str(caught.value) and not summary["interrupted"]
    # The map of the scans before the bad line is drawn at the end by reading the log
    # again: that must stop before the bad line, not raise it a second time.
    stepped = len(read_tum(tmp_path / "api" / "trajectory.tum").poses)
    assert stepped > 0 and summary["scans"] == stepped
    assert (read_pgm(tmp_path / "api" / "map.pgm") == 0).any()  # walls drawn
    assert main(["run", str(log), "-o", str(tmp_path / "cli"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert f"{log}:{first}: " in err and bad[first] in err
    assert "Traceback" not in err


def test_truncated_last_line_strict(tmp_path: Path, room: Simulation) -> None:
    """Only the last line damaged: the error names it (a cut ROBOTLASER1)."""
    clean = write_log(tmp_path / "clean.clf", room, room.scans)
    lines = clean.read_text().splitlines()[:-1]
    lines[-1] = " ".join(lines[-1].split()[:300])
    log = tmp_path / "cut.clf"
    log.write_text("\n".join(lines))
    with pytest.raises(LogFormatError, match=rf"^{log}:{len(lines)}: ROBOTLASER1.*truncated"):
        run_log(log, tmp_path / "out", with_overrides(Config(), {"pipeline.method": "nn"}))


def test_garbage_lenient_skips_counts_and_reports(tmp_path: Path, room: Simulation,
                                                  capsys) -> None:
    """``--lenient``: the run goes through the good scans; summary.json counts every bad
    line and keeps each reason with its ``path:line``; the result equals that of the
    clean log cut before the truncated scan."""
    log, bad, good = damaged_log(tmp_path, room)
    assert main(["run", str(log), "-o", str(tmp_path / "out"), "--lenient", "--method", "nn",
                 "--quiet"]) == 0
    capsys.readouterr()
    summary = check_outputs(tmp_path / "out", good)
    stats = summary["log_stats"]
    assert stats["bad_lines"] == len(bad)
    assert stats["skipped"]["hello"] == 1
    reasons = stats["bad_line_reasons"]
    assert [r.split(":")[:2] for r in reasons] == [[str(log), str(n)] for n in sorted(bad)]
    for reason, number in zip(reasons, sorted(bad), strict=True):
        assert bad[number] in reason
    clean = write_log(tmp_path / "clean.clf", room, room.scans)
    reference = run_log(clean, tmp_path / "ref", with_overrides(Config(), {
        "pipeline.method": "nn"}), stop_after=good).summary
    assert summary["features"] == reference["features"]
    np.testing.assert_allclose(read_tum(tmp_path / "out" / "trajectory.tum").poses,
                               read_tum(tmp_path / "ref" / "trajectory.tum").poses,
                               rtol=0, atol=1e-12)
    # ``vorslam info --lenient`` reports the count too
    assert main(["info", str(log), "--lenient", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bad_lines"] == len(bad)
