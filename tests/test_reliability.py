"""Reliability of ``vorslam run`` / ``eval`` / ``corners`` (issue: stale or mixed outputs,
tracebacks, silent wrong results, file modes, progress, command-line hints).

Every test runs the real command on a small simulated log (or a short stretch of a real
one) and checks what a user would see: the files left in the folder, the exit code and
the one-line message on stderr.
"""

from __future__ import annotations

import errno
import io
import json
import os
import stat
import tempfile
from pathlib import Path

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.io.tum import read_tum
from vorslam.sim import load_world, simulate, write_simulation


@pytest.fixture(scope="module")
def rooms(tmp_path_factory, worlds_dir):
    """Two simulated logs of the same room (seeds 3 and 4)."""
    out = tmp_path_factory.mktemp("rooms")
    world = load_world(worlds_dir / "square_room.geojson")
    for seed in (3, 4):
        write_simulation(simulate(world, seed, steps=40), out / f"s{seed}")
    return out / "s3", out / "s4"


def run(*args: str) -> int:
    return main(["run", *args, "--quiet"])


def one_line_error(capsys) -> str:
    """The stderr of the last command, checked to be a single line without a traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def rows(path: Path) -> int:
    return sum(1 for line in path.read_text().splitlines() if line and line[0] != "#")


# ----------------------------------------------------------------------- outputs and state
def test_a_reused_directory_keeps_only_the_new_runs_files(rooms, tmp_path) -> None:
    log = str(rooms[0] / "log.clf")
    out = tmp_path / "o"
    assert run(log, "-o", str(out), "--stop-after", "30", "--method", "nn") == 0
    # What an earlier run and the commands after it left: all derived from the old run.
    for name in ("eval.json", "partition.png", "partition.svg", "partition_vsvb.png",
                 "trajectory_smoothed.tum", "trajectory_online.tum", "segments.csv",
                 ".summary.json.x1y2.tmp"):
        (out / name).write_text("old\n")
    (out / "notes.txt").write_text("the user's own file\n")
    assert run(log, "-o", str(out), "--stop-after", "10", "--method", "nn") == 0
    left = sorted(p.name for p in out.iterdir())
    for name in ("eval.json", "partition.png", "partition.svg", "partition_vsvb.png",
                 "trajectory_smoothed.tum", ".summary.json.x1y2.tmp"):
        assert name not in left, name
    assert rows(out / "trajectory_online.tum") == 10  # this run's, not the old text
    # Every graph run writes its segments: this run's table, not the old text.
    assert (out / "segments.csv").read_text().startswith("segment,first_scan")
    assert (out / "notes.txt").read_text() == "the user's own file\n"
    assert len(read_tum(out / "trajectory.tum")) == 10
    assert json.loads((out / "summary.json").read_text())["scans"] == 10


def test_a_second_run_into_a_locked_directory_fails_clearly(rooms, tmp_path, capsys) -> None:
    import fcntl

    out = tmp_path / "o"
    out.mkdir()
    # Another process's run holds the directory: an flock on a separate open file
    # description conflicts exactly as one from another process does.
    with open(out / ".vorslam.lock", "a+") as holder:
        fcntl.flock(holder.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn") == 1
        message = one_line_error(capsys)
        assert "another vorslam run" in message and str(out) in message
        assert not (out / "summary.json").exists()
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn",
               "--stop-after", "3") == 0


def test_save_to_a_directory_fails_before_the_run(rooms, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--save", str(tmp_path)) == 1
    assert "is a directory" in one_line_error(capsys)
    assert not (out / "trajectory.tum").exists()  # nothing was run


def test_a_failed_save_at_the_end_keeps_every_other_output(rooms, tmp_path, capsys,
                                                           monkeypatch) -> None:
    import vorslam.runner

    def refuse(path, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    monkeypatch.setattr(vorslam.runner, "save_state", refuse)
    out = tmp_path / "o"
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn",
               "--save", str(tmp_path / "state.npz")) == 1
    assert "the state was not saved" in one_line_error(capsys)
    for name in ("trajectory.tum", "features.csv", "local_maps.npz", "cells.geojson",
                 "map.pgm", "map.yaml", "config.toml", "summary.json"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert "the state was not saved" in summary["error"] and summary["saved_state"] is None


def test_resume_with_another_log_is_refused(rooms, tmp_path, capsys) -> None:
    state = tmp_path / "state.npz"
    assert run(str(rooms[0] / "log.clf"), "-o", str(tmp_path / "a"), "--method", "nn",
               "--stop-after", "20", "--save", str(state)) == 0
    assert run(str(rooms[1] / "log.clf"), "-o", str(tmp_path / "b"), "--resume",
               str(state)) == 1
    message = one_line_error(capsys)
    assert "another log" in message and "s3" in message
    assert not (tmp_path / "b" / "trajectory.tum").exists()
    # The same log under another name is the same log.
    copy = tmp_path / "copy.clf"
    copy.write_bytes((rooms[0] / "log.clf").read_bytes())
    assert run(str(copy), "-o", str(tmp_path / "c"), "--resume", str(state)) == 0
    assert len(read_tum(tmp_path / "c" / "trajectory.tum")) == 40


def test_disk_full_says_so_and_keeps_what_was_written(rooms, tmp_path, capsys,
                                                      monkeypatch) -> None:
    from vorslam.io.results import StepFiles

    original = StepFiles.write
    calls = {"n": 0}

    def write(self, record):
        if calls["n"] == 12:
            raise OSError(errno.ENOSPC, "No space left on device")
        calls["n"] += 1
        original(self, record)

    monkeypatch.setattr(StepFiles, "write", write)
    out = tmp_path / "o"
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn") == 1
    assert f"no space left on {out}" in one_line_error(capsys)
    # the steps written before the disk filled; the final answer covers every step done
    assert rows(out / "trajectory_online.tum") == 12
    assert rows(out / "trajectory.tum") == 13
    summary = json.loads((out / "summary.json").read_text())
    assert "no space left" in summary["error"]
    assert (out / "features.csv").is_file() and (out / "config.toml").is_file()


# ------------------------------------------------------------- one-line errors, no traceback
def test_a_config_that_is_not_utf8_is_a_one_line_error(rooms, tmp_path, capsys) -> None:
    config = tmp_path / "bad.toml"
    config.write_bytes(b"[shape]\nvs_max = 0.5\n# caf\xe9\n")
    assert run(str(rooms[0] / "log.clf"), "-o", str(tmp_path / "o"), "--config",
               str(config)) == 1
    message = one_line_error(capsys)
    assert f"{config}:3" in message and "UTF-8" in message


def test_relations_that_are_not_utf8_are_a_one_line_error(rooms, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn") == 0
    relations = tmp_path / "bad.relations"
    relations.write_bytes(b"0.0 0.4 0 0 0 0 0 0\n0.4 \xff\xfe 0 0 0 0 0 0\n")
    assert main(["eval", str(out), "--relations", str(relations)]) == 1
    assert f"{relations}:2" in one_line_error(capsys)


def test_read_only_output_directory_is_a_one_line_error(rooms, tmp_path, capsys,
                                                        monkeypatch) -> None:
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    if os.access(out, os.W_OK):  # root ignores the mode: the file system's answer, faked
        real = tempfile.mkstemp

        def mkstemp(*args, dir=None, **kwargs):
            if dir is not None and Path(dir) == out:
                raise PermissionError(errno.EACCES, "Permission denied", str(dir))
            return real(*args, dir=dir, **kwargs)

        monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    try:
        assert run(str(rooms[0] / "log.clf"), "-o", str(out)) == 1
        message = one_line_error(capsys)
        assert str(out) in message and "cannot write" in message
    finally:
        out.chmod(0o755)


def test_output_path_that_is_a_file_is_a_one_line_error(rooms, tmp_path, capsys) -> None:
    target = tmp_path / "a_file"
    target.write_text("x\n")
    assert run(str(rooms[0] / "log.clf"), "-o", str(target)) == 1
    assert "exists and is not a directory" in one_line_error(capsys)
    assert target.read_text() == "x\n"


def test_damaged_state_bytes_are_a_one_line_error(rooms, tmp_path, capsys) -> None:
    state = tmp_path / "state.npz"
    assert run(str(rooms[0] / "log.clf"), "-o", str(tmp_path / "a"), "--method", "nn",
               "--stop-after", "20", "--save", str(state)) == 0
    capsys.readouterr()
    data = state.read_bytes()
    # Damage the compressed bytes of the largest member at several places: whatever the
    # archive reader meets (a CRC mismatch, a zlib error, an undecodable member), one line.
    for fraction in (0.2, 0.45, 0.7):
        k = int(len(data) * fraction)
        damaged = tmp_path / f"damaged{k}.npz"
        damaged.write_bytes(data[:k] + bytes(b ^ 0x5A for b in data[k:k + 64]) + data[k + 64:])
        assert run(str(rooms[0] / "log.clf"), "-o", str(tmp_path / "b"), "--resume",
                   str(damaged)) == 1
        assert str(damaged) in one_line_error(capsys)


def test_a_nan_laser_pose_is_refused_by_the_parser(rooms, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        run(str(rooms[0] / "log.clf"), "-o", str(tmp_path / "o"), "--laser-pose", "nan,0,0")
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "finite" in err


def test_corners_into_a_missing_directory_is_a_one_line_error(rooms, tmp_path,
                                                              capsys) -> None:
    target = tmp_path / "missing_dir" / "c.csv"
    assert main(["corners", str(rooms[0] / "log.clf"), "-o", str(target)]) == 1
    message = one_line_error(capsys)
    assert "missing_dir" in message


# ------------------------------------------------------- silent wrong results, exit codes
def test_eval_with_no_usable_relation_fails_and_writes_nothing(rooms, tmp_path,
                                                               capsys) -> None:
    out = tmp_path / "o"
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn") == 0
    relations = tmp_path / "other.relations"
    relations.write_text("1000.0 1000.5 0.1 0 0 0 0 0.01\n2000.0 2000.5 0.1 0 0 0 0 0\n")
    assert main(["eval", str(out), "--relations", str(relations)]) == 1
    message = one_line_error(capsys)
    assert "none of its 2 relations" in message
    assert not (out / "eval.json").exists()


def test_a_log_without_scans_is_an_error(tmp_path, capsys) -> None:
    log = tmp_path / "odom_only.clf"
    log.write_text("PARAM robot_front_laser_max 4 0 x 0\n"
                   + "".join(f"ODOM {0.1 * k} 0 0 0 0 0 {k}.0 x {k}.0\n" for k in range(5)))
    assert run(str(log), "-o", str(tmp_path / "o")) == 1
    assert "no laser scans" in one_line_error(capsys)
    assert main(["corners", str(log), "-o", str(tmp_path / "c.csv")]) == 1
    assert "no laser scans" in one_line_error(capsys)


def _restamped(log: Path, target: Path, stamp) -> Path:
    """A copy of a simulated ROBOTLASER1 log with ``stamp(k)`` as scan k's timestamps."""
    out, k = [], 0
    for line in log.read_text().splitlines():
        tokens = line.split()
        if tokens and tokens[0] == "ROBOTLASER1":
            tokens[-3] = tokens[-1] = repr(stamp(k))
            line = " ".join(tokens)
            k += 1
        out.append(line)
    target.write_text("\n".join(out) + "\n")
    return target


@pytest.mark.parametrize("stamps", ["zero", "backward"])
def test_run_warns_on_bad_timestamps_and_never_prints_a_negative_rate(
        rooms, tmp_path, capsys, stamps) -> None:
    def stamp(k):
        return 0.0 if stamps == "zero" else 100.0 - 0.1 * k

    log = _restamped(rooms[0] / "log.clf", tmp_path / "restamped.clf", stamp)
    assert run(str(log), "-o", str(tmp_path / "o"), "--method", "nn") == 0
    captured = capsys.readouterr()
    assert "warning" in captured.err and "timestamp" in captured.err
    assert "--time-from-index" in captured.err
    assert "real-time factor" not in captured.out
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["real_time_factor"] is None and summary["warnings"]


def test_eval_rejects_a_non_unit_quaternion(rooms, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn") == 0
    lines = (out / "trajectory.tum").read_text().splitlines()
    tokens = lines[5].split()
    tokens[7] = repr(2 * float(tokens[7]) + 1)  # qw doubled: norm far from 1
    lines[5] = " ".join(tokens)
    (out / "trajectory.tum").write_text("\n".join(lines) + "\n")
    assert main(["eval", str(out), "--truth", str(rooms[0])]) == 1
    message = one_line_error(capsys)
    assert "trajectory.tum:6" in message and "norm" in message


def test_eval_rejects_a_trajectory_of_another_length(rooms, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn",
               "--stop-after", "30") == 0
    longer = (rooms[0] / "groundtruth.tum").read_text()  # 40 poses
    (out / "trajectory.tum").write_text(longer)
    assert main(["eval", str(out), "--truth", str(rooms[0])]) == 1
    assert "40 poses, but the run processed 30 scans" in one_line_error(capsys)


# ------------------------------------------------------------------------ files, progress
def test_files_get_the_users_umask(rooms, tmp_path) -> None:
    old = os.umask(0o022)
    try:
        out = tmp_path / "o"
        assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn",
                   "--save", str(tmp_path / "state.npz")) == 0
        assert main(["eval", str(out), "--truth", str(rooms[0])]) == 0
        for path in (out / "config.toml", out / "features.csv", out / "summary.json",
                     out / "eval.json", out / "trajectory.tum", tmp_path / "state.npz"):
            assert stat.S_IMODE(path.stat().st_mode) == 0o644, path
        os.umask(0o077)
        assert run(str(rooms[0] / "log.clf"), "-o", str(out), "--method", "nn",
                   "--stop-after", "5") == 0
        assert stat.S_IMODE((out / "summary.json").stat().st_mode) == 0o600
    finally:
        os.umask(old)


def test_progress_lines_every_ten_percent_when_not_a_terminal() -> None:
    from vorslam.cli.run import ProgressDisplay
    from vorslam.runner import Progress

    stream = io.StringIO()
    display = ProgressDisplay(True, stream=stream)
    for k in range(1, 201):
        display(Progress(k, features=k // 10, elapsed_s=0.05 * k, loops=k // 100, total=200))
    display.close()
    lines = stream.getvalue().splitlines()
    assert [line.split("%")[0].strip() for line in lines] == [
        str(p) for p in range(10, 101, 10)]
    assert "200/200" in lines[-1] and "features=20" in lines[-1] and "loops=2" in lines[-1]
    assert "20/200" in lines[0] and "scan/s" in lines[0]
    assert "<" in lines[0]  # elapsed<remaining: the time left


def test_progress_on_a_terminal_is_a_bar_with_total_and_counts() -> None:
    from vorslam.cli.run import ProgressDisplay
    from vorslam.runner import Progress

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    stream = Terminal()
    display = ProgressDisplay(True, stream=stream)
    for k in range(1, 51):
        display(Progress(k, features=7, elapsed_s=0.1 * k, loops=1, total=50))
    display.close()
    last = stream.getvalue().split("\r")[-1]
    assert "100%" in last and "50/50" in last and "features=7, loops=1" in last
    quiet = io.StringIO()
    silent = ProgressDisplay(False, stream=quiet)
    silent(Progress(1, 0, 0.1, total=10))
    assert quiet.getvalue() == ""


def test_run_reports_progress_with_the_scan_count(rooms, tmp_path, capsys) -> None:
    assert main(["run", str(rooms[0] / "log.clf"), "-o", str(tmp_path / "o"),
                 "--method", "nn"]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "%" in line]
    assert len(lines) == 10 and "40/40" in lines[-1]
    assert main(["run", str(rooms[0] / "log.clf"), "-o", str(tmp_path / "o"),
                 "--method", "nn", "--stop-after", "5", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


# -------------------------------------------------------------------------------- CLI hints
def test_a_mistyped_option_suggests_the_nearest(rooms, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["run", str(rooms[0] / "log.clf"), "-o", str(tmp_path / "o"), "--methd", "nn"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "did you mean --method?" in err and "usage: vorslam run" in err


def test_a_mistyped_config_key_suggests_the_nearest(rooms, tmp_path, capsys) -> None:
    assert run(str(rooms[0] / "log.clf"), "-o", str(tmp_path / "o"), "--set",
               "shape.vsmax=1") == 1
    assert "did you mean 'shape.vs_max'?" in one_line_error(capsys)


# ------------------------------------------------------------------ a single bad reading
INTEL = "intel/intel-910scans-odom.clf"


def _without_reading(scan, beam: int, value: float):
    """``scan`` with beam ``beam`` replaced by an error code (-1 or 0: no reading)."""
    ranges, valid = scan.ranges.copy(), scan.valid.copy()
    ranges[beam], valid[beam] = value, False
    return scan.with_ranges(ranges, valid)


@pytest.mark.data
@pytest.mark.parametrize("value", [-1.0, 0.0])
def test_one_beam_without_reading_inside_a_wall_keeps_the_corners(shared_data,
                                                                 value) -> None:
    """Every beam of every wall of Intel's scans 4-7, at least four beams inside the
    wall's fitted ends, set to an error code in turn: the corners stay (within 1 cm).
    Splitting the wall there left a piece of four beams or fewer, too small to keep
    (``min_segment_points`` 5), and the corner at that end of the wall was lost."""
    from segmentation import extract
    from vorslam.config import Config
    from vorslam.io.logs import open_log

    config = Config().segmentation
    inside = config.min_segment_points - 1
    tried = 0
    for scan in open_log(shared_data / INTEL):
        if scan.index >= 8:
            break
        if scan.index < 4:
            continue
        clean = extract(scan, config)
        for first, stop in clean.segments.fit_range:
            ends = int(clean.beams[first]), int(clean.beams[stop - 1])
            for beam in range(ends[0] + inside, ends[1] - inside + 1):
                corrupt = extract(_without_reading(scan, beam, value), config)
                tried += 1
                assert len(corrupt.corners) == len(clean.corners), (scan.index, beam)
                assert np.allclose(corrupt.corners.xy, clean.corners.xy, atol=0.01), (
                    scan.index, beam)
    assert tried >= 300  # the loop above did test walls


@pytest.mark.data
@pytest.mark.parametrize("value", [-1.0, 0.0])
def test_a_bad_last_beam_of_a_short_wall_keeps_its_corner(shared_data, value) -> None:
    """Intel scan 6, beam 90: the last beam before the vertex of a wall of five fitted
    beams (86-90). Without it the wall had four, below ``min_segment_points``, and the
    convex corner at 2.65 m was lost; the beam without a reading still stands for the wall."""
    from segmentation import extract
    from vorslam.config import Config
    from vorslam.io.logs import open_log

    config = Config().segmentation
    scan = next(s for s in open_log(shared_data / INTEL) if s.index == 6)
    clean = extract(scan, config).corners
    corrupt = extract(_without_reading(scan, 90, value), config).corners
    assert len(clean) == 2 and len(corrupt) == 2
    assert np.allclose(corrupt.xy, clean.xy, atol=0.01)


@pytest.mark.data
@pytest.mark.parametrize("beam", [84, 94, 125, 128])
def test_one_bad_beam_does_not_move_a_short_run(shared_data, tmp_path, beam) -> None:
    """Intel scan 6 with one beam at -1 (inside the walls whose corners the filter uses):
    the first 16 poses of the laser-odometry run, online and final, stay within 2.5 cm and
    0.2° of the clean run's (the old clustering split the wall and lost a corner: the
    online estimate turned by 2-4°, 16-32 cm by scan 16)."""
    lines = (shared_data / INTEL).read_text().splitlines()
    scans, out = -1, []
    for line in lines:
        tokens = line.split()
        if tokens and tokens[0] == "FLASER":
            scans += 1
            if scans == 6:
                tokens[2 + beam] = "-1"
                line = " ".join(tokens)
        out.append(line)
    bad = tmp_path / "bad.clf"
    bad.write_text("\n".join(out) + "\n")
    for log, name in ((shared_data / INTEL, "clean"), (bad, "bad")):
        assert run(str(log), "-o", str(tmp_path / name), "--stop-after", "16") == 0
    for name in ("trajectory_online.tum", "trajectory.tum"):  # each scan's and the final
        clean = read_tum(tmp_path / "clean" / name).poses
        corrupt = read_tum(tmp_path / "bad" / name).poses
        assert np.hypot(*(clean[:, :2] - corrupt[:, :2]).T).max() < 0.025, name
        turn = np.angle(np.exp(1j * (clean[:, 2] - corrupt[:, 2])))
        assert np.abs(turn).max() < np.radians(0.2), name
