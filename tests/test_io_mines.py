"""URG-04LX "mines" reader: counts and no-return handling on the real log, wheel odometry
against analytic motions, timestamps, strict and lenient handling of corrupted lines."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vorslam.errors import ConfigError, LogFormatError
from vorslam.geometry import wrap_angle
from vorslam.io import LogOptions, MinesReader, open_log
from vorslam.io.mines import NUM_BEAMS, micros_to_stamp, mines_angles

MINES = "urg04lx-mines/exp1.dat"


def mines_line(micros: int, left: int, right: int, ranges_mm=None) -> str:
    fields = ["0"] * 707
    fields[0], fields[2], fields[3] = str(micros), str(left), str(right)
    fields[7] = "170.1"  # the real log has decimals in some fields it does not use
    ranges = ranges_mm if ranges_mm is not None else [1000 + k for k in range(NUM_BEAMS)]
    fields[24:24 + NUM_BEAMS] = [str(r) for r in ranges]
    return " ".join(fields)


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------- real log


@pytest.mark.data
def test_real_log_counts_and_layout(shared_data: Path) -> None:
    reader = open_log(shared_data / MINES)
    assert isinstance(reader, MinesReader)
    scans = list(reader)
    assert len(scans) == 756 == reader.stats.scans
    assert reader.stats.bad_lines == 0
    assert reader.stats.nonincreasing_timestamps == 0
    assert reader.meta.sensor == "urg04lx" and reader.meta.format == "mines"
    for k, scan in enumerate(scans):
        assert scan.index == k
        assert scan.num_beams == 682
        assert scan.odometry is not None and np.isfinite(scan.odometry).all()
        assert scan.sensor == "urg04lx"
    fov = math.degrees(scans[0].angles[-1] - scans[0].angles[0])
    assert fov == pytest.approx(681 * 180 / 512)
    assert 239.0 < fov < 240.0
    assert scans[0].angles[0] == pytest.approx(-scans[0].angles[-1])
    np.testing.assert_allclose(np.diff(scans[0].angles), math.pi / 512, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(scans[0].odometry, [0.0, 0.0, 0.0])
    # the robot moves: the wheel ticks change by about 182 000 over the log
    assert np.hypot(*scans[-1].odometry[:2]) > 1.0


@pytest.mark.data
def test_real_log_no_return_equals_raw_tokens(shared_data: Path) -> None:
    rows = [line.split() for line in (shared_data / MINES).read_text().splitlines()]
    scans = list(open_log(shared_data / MINES))
    for k in (0, 377, 755):
        tokens = rows[k][24:706]
        # 0 = no return, 1-19 mm = URG error codes, >= 4000 mm outside the rated range
        expected = sum(int(t) < 20 or int(t) >= 4000 for t in tokens)
        assert int((~scans[k].valid).sum()) == expected
        assert 0 < expected < 682
        metres = [float(f"{int(t) // 1000}.{int(t) % 1000:03d}") for t in tokens]  # as text
        np.testing.assert_array_equal(scans[k].ranges, metres)
        assert scans[k].stamp == micros_to_stamp(int(rows[k][0]))
        assert scans[k].timestamp == pytest.approx(int(rows[k][0]) * 1e-6, abs=1e-9)


@pytest.mark.data
def test_real_log_wheel_ticks_integrate_to_the_path_length(shared_data: Path) -> None:
    rows = [line.split() for line in (shared_data / MINES).read_text().splitlines()]
    ticks = np.array([[int(r[2]), int(r[3])] for r in rows], dtype=float)
    options = LogOptions()
    metres_per_tick = math.radians(1.0 / options.ticks_per_degree) * options.wheel_radius
    expected = np.abs(np.diff(ticks, axis=0)).mean(axis=1).sum() * metres_per_tick
    scans = list(open_log(shared_data / MINES))
    poses = np.array([s.odometry for s in scans])
    travelled = np.hypot(*np.diff(poses[:, :2], axis=0).T).sum()
    # forward motion only (no wheel turns backwards here): path = mean wheel travel
    assert travelled == pytest.approx(expected, rel=1e-3)


# --------------------------------------------------------------------------- odometry


def test_straight_motion(tmp_path: Path) -> None:
    step_ticks = 1000
    lines = [mines_line(1_000_000 + 100_000 * k, 5 + k * step_ticks, 7 + k * step_ticks)
             for k in range(5)]
    scans = list(open_log(write_lines(tmp_path / "straight.dat", lines)))
    options = LogOptions()
    step = math.radians(step_ticks / options.ticks_per_degree) * options.wheel_radius
    for k, scan in enumerate(scans):
        np.testing.assert_allclose(scan.odometry, [k * step, 0.0, 0.0], atol=1e-12)


def test_turn_in_place(tmp_path: Path) -> None:
    step_ticks = 500
    lines = [mines_line(100_000 * k, -k * step_ticks, k * step_ticks) for k in range(6)]
    options = LogOptions(half_axle=0.2)
    scans = list(open_log(write_lines(tmp_path / "turn.dat", lines), options))
    wheel = math.radians(step_ticks / options.ticks_per_degree) * options.wheel_radius
    for k, scan in enumerate(scans):
        np.testing.assert_allclose(scan.odometry[:2], [0.0, 0.0], atol=1e-12)
        assert abs(wrap_angle(scan.odometry[2] - k * wheel / 0.2)) < 1e-12  # left turn > 0


def test_constant_curvature_is_a_circle(tmp_path: Path) -> None:
    left_step, right_step, n = 180, 220, 200
    lines = [mines_line(100_000 * k, k * left_step, k * right_step) for k in range(n)]
    options = LogOptions(wheel_radius=0.05, half_axle=0.15, ticks_per_degree=10.0)
    scans = list(open_log(write_lines(tmp_path / "arc.dat", lines), options))
    d_left = math.radians(left_step / 10.0) * 0.05
    d_right = math.radians(right_step / 10.0) * 0.05
    d_theta = (d_right - d_left) / 0.3
    radius = 0.5 * (d_left + d_right) / d_theta
    for k in (1, 50, 199):
        theta = k * d_theta
        expected = [radius * math.sin(theta), radius * (1 - math.cos(theta)), wrap_angle(theta)]
        # midpoint integration of an arc: chord 2R sin(dθ/2) instead of R dθ, O(dθ³) per step
        np.testing.assert_allclose(scans[k].odometry[:2], expected[:2], atol=1e-5 * k)
        assert abs(wrap_angle(scans[k].odometry[2] - expected[2])) < 1e-12


def test_wheel_parameters_scale_the_motion(tmp_path: Path) -> None:
    lines = [mines_line(100_000 * k, k * 1000, k * 1300) for k in range(20)]
    path = write_lines(tmp_path / "params.dat", lines)
    base = list(open_log(path))[-1].odometry
    doubled = list(open_log(path, LogOptions(wheel_radius=2 * 0.077, half_axle=2 * 0.165)))
    # twice the wheel and twice the axle: same heading, twice the distance
    np.testing.assert_allclose(doubled[-1].odometry, [2 * base[0], 2 * base[1], base[2]],
                               atol=1e-12)
    finer_options = LogOptions(ticks_per_degree=2 * LogOptions().ticks_per_degree)
    finer = list(open_log(path, finer_options))[-1].odometry
    # twice the ticks per degree: half the turn (headings compared modulo 2π)
    assert abs(wrap_angle(2 * finer[2] - base[2])) < 1e-12


def test_bad_wheel_parameters(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "one.dat", [mines_line(0, 0, 0)])
    with pytest.raises(ConfigError, match="half_axle"):
        open_log(path, LogOptions(half_axle=0.0))


# --------------------------------------------------------------------------- ranges, time


def test_no_return_and_overrides(tmp_path: Path) -> None:
    ranges = [1500] * NUM_BEAMS
    ranges[:6] = [0, 1, 19, 20, 3999, 4000]
    path = write_lines(tmp_path / "ranges.dat", [mines_line(0, 0, 0, ranges)])
    (scan,) = list(open_log(path))
    assert scan.valid[:6].tolist() == [False, False, False, True, True, False]
    assert scan.valid[6:].all()
    assert scan.max_range == 4.0 and scan.min_range == 0.02
    options = LogOptions(max_range=1.0, laser_pose=(0.145, 0.0, 0.0))
    (scan,) = list(open_log(path, options))
    assert scan.valid[:6].tolist() == [False, False, False, True, False, False]
    assert not scan.valid[6:].any()
    np.testing.assert_array_equal(scan.laser_pose, [0.145, 0.0, 0.0])


def test_stamps_and_restamping(tmp_path: Path) -> None:
    assert micros_to_stamp(212387282) == "212.387282"
    assert micros_to_stamp(5) == "0.000005"
    assert micros_to_stamp(-1500000) == "-1.500000"
    lines = [mines_line(m, 0, 0) for m in (2_000_001, 1_000_000, 1_000_000)]
    path = write_lines(tmp_path / "t.dat", lines)
    reader = open_log(path)
    scans = list(reader)
    assert [s.stamp for s in scans] == ["2.000001", "1.000000", "1.000000"]
    assert reader.stats.nonincreasing_timestamps == 2
    restamped = list(open_log(path, LogOptions(time_from_index=0.2)))
    assert [s.stamp for s in restamped] == ["0.0", "0.2", "0.4"]


def test_angles_are_centred() -> None:
    angles = mines_angles()
    assert len(angles) == 682
    assert angles.mean() == pytest.approx(0.0, abs=1e-15)
    assert angles[341] - angles[340] == pytest.approx(math.pi / 512)
    assert angles[340] == pytest.approx(-0.5 * math.pi / 512)


# --------------------------------------------------------------------------- malformed lines


def _truncated(line: str) -> str:
    return " ".join(line.split()[:400])


def _nan(line: str) -> str:
    tokens = line.split()
    tokens[100] = "nan"
    return " ".join(tokens)


def _float_range(line: str) -> str:
    tokens = line.split()
    tokens[30] = "12.5"
    return " ".join(tokens)


def _word(line: str) -> str:
    tokens = line.split()
    tokens[2] = "left"
    return " ".join(tokens)


def _float_ticks(line: str) -> str:
    tokens = line.split()
    tokens[3] = "1.5"
    return " ".join(tokens)


@pytest.mark.parametrize(("corrupt", "phrase"), [
    (_truncated, "found 400"), (_nan, "'nan' is not a finite number"),
    (_float_range, "non-negative integer number of millimetres"),
    (_word, "'left' is not a number"), (_float_ticks, "right wheel ticks"),
])
def test_corrupted_line(tmp_path: Path, corrupt, phrase: str) -> None:
    lines = [mines_line(100_000 * k, 10 * k, 12 * k) for k in range(8)]
    lines[4] = corrupt(lines[4])
    path = write_lines(tmp_path / "bad.dat", lines)
    with pytest.raises(LogFormatError) as caught:
        list(open_log(path))
    assert caught.value.line == 5
    assert f"{path}:5: " in str(caught.value) and phrase in str(caught.value)
    reader = open_log(path, LogOptions(lenient=True))
    scans = list(reader)
    assert len(scans) == 7 and reader.stats.bad_lines == 1
    assert reader.stats.bad_line_reasons[0].startswith(f"{path}:5: ")
    # the ticks are cumulative: skipping a line loses no motion
    good = list(open_log(write_lines(tmp_path / "good.dat",
                                     [mines_line(100_000 * k, 10 * k, 12 * k) for k in range(8)])))
    np.testing.assert_allclose(scans[-1].odometry, good[-1].odometry, atol=1e-9)


@pytest.mark.data
def test_corrupted_real_log(shared_data: Path, tmp_path: Path) -> None:
    lines = (shared_data / MINES).read_text().splitlines()
    lines[99] = _nan(lines[99])
    lines[499] = _truncated(lines[499])
    path = write_lines(tmp_path / "exp1-damaged.dat", lines)
    with pytest.raises(LogFormatError, match=rf"{path}:100: "):
        list(open_log(path))
    reader = open_log(path, LogOptions(lenient=True))
    assert sum(1 for _ in reader) == 754
    assert reader.stats.bad_lines == 2
    assert [r.split(":")[1] for r in reader.stats.bad_line_reasons] == ["100", "500"]


def test_damaged_first_line_is_reported_not_unrecognised(tmp_path: Path) -> None:
    lines = [mines_line(100_000 * k, 10 * k, 12 * k) for k in range(4)]
    lines[0] = _truncated(lines[0])
    path = write_lines(tmp_path / "first.dat", lines)
    with pytest.raises(LogFormatError, match=rf"{path}:1: a mines scan line has 707 fields"):
        list(open_log(path))
    reader = open_log(path, LogOptions(lenient=True))
    assert sum(1 for _ in reader) == 3 and reader.stats.bad_lines == 1
