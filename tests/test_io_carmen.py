"""CARMEN reader: counts on the real logs, no-return handling against the raw tokens,
strict and lenient handling of corrupted copies, the writer round trip, ODOM pairing,
timestamps, overrides, streaming; and the TUM / pose-file readers."""

from __future__ import annotations

import gzip
import inspect
import math
import shutil
import tracemalloc
import weakref
from pathlib import Path

import numpy as np
import pytest

from vorslam.errors import LogFormatError
from vorslam.geometry import compose, wrap_angle
from vorslam.io import (
    CarmenReader,
    LogOptions,
    open_log,
    read_pose_file,
    read_tum,
    write_tum,
)
from vorslam.io.carmen import FLASER_DEFAULT_MAX_RANGE, MIN_RANGE, NO_RETURN_FRACTION, flaser_angles
from vorslam.io.carmen_writer import CarmenWriter
from vorslam.scan import Scan

REPO_SAMPLE = Path(__file__).resolve().parents[1] / "data" / "samples" / "square_room"

INTEL = "intel/intel-910scans-odom.clf"
CSAIL = "mit-csail/mit-csail.clf.gz"
CSAIL_RL1 = "mit-csail/csail-course-robotlaser1.log"

# Scan message lines in each shared CARMEN log, counted once with
# ``zcat -f LOG | grep -c '^FLASER'`` (``^ROBOTLASER1`` for the ROBOTLASER1 log).
REAL_LOGS = [
    # path, scans, beams, first-to-last beam span (deg), scan message
    (INTEL, 910, 180, 179.0, "FLASER"),
    ("intel/intel.gfs.log", 910, 180, 179.0, "FLASER"),
    (CSAIL, 1988, 361, 180.0, "FLASER"),
    (CSAIL_RL1, 686, 361, 360 * math.degrees(0.008727), "ROBOTLASER1"),
    ("aces/aces-corrected.log.gz", 440, 180, 179.0, "FLASER"),
    ("fr079/freiburg-079-corrected.log.gz", 4791, 360, 179.5, "FLASER"),
    ("mit-infinite-corridor/infinite-corridor-corrected.log.gz", 1941, 180, 179.0, "FLASER"),
    ("freiburg-campus/freiburg-campus-corrected.log.gz", 2008, 360, 179.5, "FLASER"),
]


def raw_lines(path: Path, keyword: str) -> list[list[str]]:
    """The token lists of the lines of ``path`` that start with ``keyword`` (independent of
    the reader: plain text processing)."""
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        return [line.split() for line in f if line.startswith(keyword + " ")]


def flaser_line(ranges, odom=(0.0, 0.0, 0.0), ts: str = "1.0", name: str = "FLASER") -> str:
    pose = " ".join(repr(float(v)) for v in odom)
    readings = " ".join(str(r) for r in ranges)
    return f"{name} {len(ranges)} {readings} {pose} {pose} {ts} host {ts}"


def rawlaser_line(ranges, ts: str, name: str = "RAWLASER1") -> str:
    readings = " ".join(str(r) for r in ranges)
    header = "0 -1.5707963 3.1415926 0.0174533 30.0 0.01 0"
    return f"{name} {header} {len(ranges)} {readings} 0 {ts} h {ts}"


def odom_line(x: float, y: float, theta: float, ts: str) -> str:
    return f"ODOM {x!r} {y!r} {theta!r} 0 0 0 {ts} h {ts}"


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def accounted(stats) -> int:
    """Lines the statistics account for: each line is exactly one of these."""
    return stats.scans + stats.bad_lines + sum(stats.skipped.values()) + sum(stats.used.values())


# --------------------------------------------------------------------------- real logs


@pytest.mark.data
@pytest.mark.parametrize(("name", "scans", "beams", "span_deg", "message"), REAL_LOGS)
def test_real_log_counts(shared_data: Path, name, scans, beams, span_deg, message) -> None:
    reader = open_log(shared_data / name)
    count = 0
    for scan in reader:
        assert scan.index == count
        assert scan.num_beams == beams
        assert scan.odometry is not None and np.isfinite(scan.odometry).all()
        count += 1
    assert count == scans == reader.stats.scans
    assert reader.stats.bad_lines == 0
    assert reader.meta.format == "carmen"
    assert reader.meta.scan_message == message
    assert reader.meta.sensor == "sick"
    assert accounted(reader.stats) == reader.stats.lines
    assert math.degrees(scan.angles[-1] - scan.angles[0]) == pytest.approx(span_deg, abs=1e-9)
    assert scan.angles[0] == pytest.approx(-math.pi / 2, abs=1e-6)


@pytest.mark.data
def test_flaser_180_beams_cover_180_degrees(shared_data: Path) -> None:
    scan = next(iter(open_log(shared_data / INTEL)))
    steps = np.diff(scan.angles)
    np.testing.assert_allclose(steps, math.radians(1.0), rtol=0, atol=1e-12)
    assert scan.num_beams * math.degrees(steps[0]) == pytest.approx(180.0)
    assert math.degrees(scan.angles[-1]) == pytest.approx(89.0)


def test_flaser_angle_rule() -> None:
    for n, step_deg, last_deg in ((180, 1.0, 89.0), (181, 1.0, 90.0), (360, 0.5, 89.5),
                                  (361, 0.5, 90.0), (100, 1.8, 88.2), (91, 2.0, 90.0)):
        angles = flaser_angles(n)
        assert len(angles) == n
        assert math.degrees(angles[0]) == pytest.approx(-90.0)
        np.testing.assert_allclose(np.degrees(np.diff(angles)), step_deg, atol=1e-9)
        assert math.degrees(angles[-1]) == pytest.approx(last_deg)


@pytest.mark.data
def test_intel_no_return_equals_max_range_tokens(shared_data: Path) -> None:
    rows = raw_lines(shared_data / INTEL, "FLASER")
    scans = list(open_log(shared_data / INTEL))
    checked = 0
    for k in (2, 100, 500, 909):
        tokens = rows[k][2:182]
        no_return = sum(float(t) >= 81.83 for t in tokens)
        assert no_return == tokens.count("81.83")
        assert int((~scans[k].valid).sum()) == no_return
        np.testing.assert_array_equal(scans[k].ranges, np.array(tokens, dtype=float))
        checked += no_return
    assert checked > 0  # the chosen scans do contain no-return readings
    assert scans[2].stamp == rows[2][-3]


@pytest.mark.data
def test_robotlaser1_fields_and_no_return(shared_data: Path) -> None:
    rows = raw_lines(shared_data / CSAIL_RL1, "ROBOTLASER1")
    scans = iter(open_log(shared_data / CSAIL_RL1))
    for k, scan in enumerate(scans):
        if k not in (0, 1, 300):
            continue
        row = rows[k]
        n = int(row[8])
        tokens = row[9:9 + n]
        assert int((~scan.valid).sum()) == sum(float(t) >= 80.0 for t in tokens)
        assert int((~scan.valid).sum()) == tokens.count("81.91")
        assert scan.max_range == 80.0
        np.testing.assert_allclose(scan.angles, -1.570796 + 0.008727 * np.arange(n), atol=1e-12)
        robot = np.array(row[-11:-8], dtype=float)
        np.testing.assert_array_equal(scan.odometry, robot)
        np.testing.assert_allclose(scan.laser_pose, 0.0, atol=1e-12)  # laser pose = robot pose
        assert scan.stamp == row[-3]
        assert scan.timestamp == float(row[-3])


@pytest.mark.data
def test_aces_codes_50_are_no_return(shared_data: Path) -> None:
    name = "aces/aces-corrected.log.gz"
    rows = raw_lines(shared_data / name, "FLASER")
    scans = list(open_log(shared_data / name))
    with_code = [k for k, row in enumerate(rows) if "50" in row[2:182]]
    assert with_code
    for k in with_code[:5]:
        tokens = rows[k][2:182]
        assert int((~scans[k].valid).sum()) == sum(
            float(t) >= NO_RETURN_FRACTION * FLASER_DEFAULT_MAX_RANGE or float(t) < MIN_RANGE
            for t in tokens)
        assert int((~scans[k].valid).sum()) >= tokens.count("50")
    assert max(float(r) for s in scans for r in s.ranges[s.valid]) < 50.0


@pytest.mark.data
def test_param_laser_offset_and_max_range(shared_data: Path) -> None:
    reader = open_log(shared_data / "fr079/freiburg-079-corrected.log.gz")
    scan = next(iter(reader))
    np.testing.assert_array_equal(scan.laser_pose, [-0.04, 0.0, 0.0])
    assert scan.max_range == 80.99
    assert reader.meta.params["robot_frontlaser_offset"] == -0.04
    assert reader.meta.params["robot_front_laser_max"] == 80.99


@pytest.mark.data
def test_real_timestamp_problems_are_reported(shared_data: Path) -> None:
    campus = open_log(shared_data / "freiburg-campus/freiburg-campus-corrected.log.gz")
    for _ in campus:
        pass
    assert campus.stats.constant_timestamps
    assert campus.stats.nonincreasing_timestamps == 2007
    corridor = open_log(shared_data / "mit-infinite-corridor/infinite-corridor-corrected.log.gz")
    for _ in corridor:
        pass
    assert not corridor.stats.constant_timestamps
    assert corridor.stats.nonincreasing_timestamps == 1939
    intel = open_log(shared_data / INTEL)
    for _ in intel:
        pass
    assert intel.stats.nonincreasing_timestamps == 0
    assert not intel.stats.constant_timestamps


@pytest.mark.data
def test_gfs_log_odom_lines_are_skipped_not_bad(shared_data: Path) -> None:
    reader = open_log(shared_data / "intel/intel.gfs.log")
    assert sum(1 for _ in reader) == 910
    assert reader.stats.skipped == {"ODOM": 14541, "NEFF": 910}
    assert reader.stats.bad_lines == 0


@pytest.mark.data
def test_gzip_detected_by_magic_bytes(shared_data: Path, tmp_path: Path) -> None:
    renamed = tmp_path / "csail-no-suffix.clf"
    shutil.copyfile(shared_data / CSAIL, renamed)
    reader = open_log(renamed)
    assert reader.meta.compressed
    assert sum(1 for _ in reader) == 1988
    plain_named_gz = tmp_path / "intel.clf.gz"
    shutil.copyfile(shared_data / INTEL, plain_named_gz)
    assert sum(1 for _ in open_log(plain_named_gz)) == 910


@pytest.mark.data
def test_streaming_does_not_hold_the_scans(shared_data: Path, tmp_path: Path) -> None:
    text = (shared_data / INTEL).read_bytes()
    big = tmp_path / "intel-x20.clf"
    with open(big, "wb") as out:
        for _ in range(20):
            out.write(text)
    reader = open_log(big)
    scans = iter(reader)
    assert inspect.isgenerator(scans)
    alive = []
    count = 0
    for scan in scans:
        count += 1
        if count % 100 == 0:
            alive.append(weakref.ref(scan))
    del scan
    assert count == 20 * 910
    assert reader.stats.nonincreasing_timestamps == 19  # one per restart of the copy
    assert sum(ref() is not None for ref in alive) == 0  # the reader kept none of them


@pytest.mark.data
def test_streaming_memory_peak_is_constant(shared_data: Path, tmp_path: Path) -> None:
    head = (shared_data / INTEL).read_text().splitlines(keepends=True)[:102]  # 100 scans
    path = tmp_path / "intel-head-x20.clf"
    path.write_text("".join(head) * 20)
    tracemalloc.start()
    try:
        count = sum(1 for _ in open_log(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == 2000
    # holding 2000 scans of 180 beams (ranges + valid) would take more than 3 MB
    assert peak < 1_000_000, f"peak {peak} B while streaming {path.stat().st_size} B"


# --------------------------------------------------------------------------- corrupted copies


def _corrupt_truncated(tokens: list[str]) -> list[str]:
    return tokens[: len(tokens) // 2]


def _corrupt_nan(tokens: list[str]) -> list[str]:
    return tokens[:10] + ["nan"] + tokens[11:]


def _corrupt_count(tokens: list[str]) -> list[str]:
    return [tokens[0], str(int(tokens[1]) - 1)] + tokens[2:]


def _corrupt_word(tokens: list[str]) -> list[str]:
    return tokens[:-5] + ["abc"] + tokens[-4:]


def _corrupt_inf(tokens: list[str]) -> list[str]:
    return tokens[:-3] + ["inf"] + tokens[-2:]


CORRUPTIONS = {
    "truncated": (_corrupt_truncated, "truncated"),
    "nan": (_corrupt_nan, "'nan' is not a finite number"),
    "count": (_corrupt_count, "needs"),
    "word": (_corrupt_word, "'abc' is not a number"),
    "inf-timestamp": (_corrupt_inf, "ipc_timestamp"),
}


def _synthetic_flaser_log(rng: np.random.Generator, n_scans: int = 12) -> list[str]:
    lines = ["# a synthetic log", "PARAM robot_frontlaser_offset 0.1 0 host 0"]
    for k in range(n_scans):
        ranges = np.round(rng.uniform(0.5, 10.0, 181), 2)
        lines.append(flaser_line(ranges, (0.1 * k, 0.0, 0.01 * k), ts=f"{100 + k}.25"))
        lines.append(odom_line(0.1 * k, 0.0, 0.01 * k, f"{100 + k}.3"))
    return lines


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_corrupted_line_strict_and_lenient(tmp_path: Path, corruption: str) -> None:
    corrupt, phrase = CORRUPTIONS[corruption]
    lines = _synthetic_flaser_log(np.random.default_rng(1))
    bad_line_number = 7  # 1-based: a FLASER line
    assert lines[bad_line_number - 1].startswith("FLASER")
    lines[bad_line_number - 1] = " ".join(corrupt(lines[bad_line_number - 1].split()))
    path = write_lines(tmp_path / f"{corruption}.clf", lines)

    with pytest.raises(LogFormatError) as caught:
        list(open_log(path))
    assert caught.value.line == bad_line_number
    assert f"{path}:{bad_line_number}:" in str(caught.value)
    assert phrase in str(caught.value)

    reader = open_log(path, LogOptions(lenient=True))
    scans = list(reader)
    assert len(scans) == 11
    assert reader.stats.bad_lines == 1
    assert reader.stats.bad_line_reasons[0].startswith(f"{path}:{bad_line_number}:")
    assert [s.index for s in scans] == list(range(11))
    assert accounted(reader.stats) == reader.stats.lines == len(lines)


@pytest.mark.data
def test_corrupted_real_log_counts_every_bad_line(shared_data: Path, tmp_path: Path) -> None:
    lines = (shared_data / INTEL).read_text().splitlines()
    damaged = {10: _corrupt_truncated, 200: _corrupt_nan, 450: _corrupt_count,
               800: _corrupt_word}
    for number, corrupt in damaged.items():
        lines[number - 1] = " ".join(corrupt(lines[number - 1].split()))
    path = write_lines(tmp_path / "intel-damaged.clf", lines)
    with pytest.raises(LogFormatError, match=rf"{path}:10: "):
        list(open_log(path))
    reader = open_log(path, LogOptions(lenient=True))
    assert sum(1 for _ in reader) == 910 - 4
    assert reader.stats.bad_lines == 4
    assert [r.split(":")[1] for r in reader.stats.bad_line_reasons] == ["10", "200", "450", "800"]


def test_robotlaser1_wrong_remission_count(tmp_path: Path) -> None:
    scan = _synthetic_scans(np.random.default_rng(2), 2)[0]
    path = tmp_path / "rl.clf"
    with CarmenWriter(path) as writer:
        writer.robotlaser1(scan)
        writer.robotlaser1(scan)
    lines = path.read_text().splitlines()
    tokens = lines[1].split()
    n = int(tokens[8])
    tokens[9 + n] = "3"  # claims three remissions that are not there
    lines[1] = " ".join(tokens)
    write_lines(path, lines)
    with pytest.raises(LogFormatError, match=rf"{path}:2: .*num_remissions=3"):
        list(open_log(path))
    reader = open_log(path, LogOptions(lenient=True))
    assert len(list(reader)) == 1 and reader.stats.bad_lines == 1


def test_line_without_message_name_is_bad(tmp_path: Path) -> None:
    line = flaser_line([1.0, 2.0, 3.0])
    path = write_lines(tmp_path / "split.clf", [line, "FLASER 3 1.0 2.0", "3.0 0 0 0 0 0 0 1 h 1"])
    with pytest.raises(LogFormatError, match=rf"{path}:2: FLASER"):
        list(open_log(path))
    reader = open_log(path, LogOptions(lenient=True))
    assert len(list(reader)) == 1
    assert reader.stats.bad_lines == 2
    assert "message name" in reader.stats.bad_line_reasons[1]


def test_known_ignored_and_unknown_messages_are_skipped(tmp_path: Path) -> None:
    lines = [
        "# comment", "", "SYNC 1 h 1", "NEFF 12.5 1 h 1", "TRUEPOS 0 0 0 0 0 0 1 h 1",
        "PARAM robot_use_sonar off 0 h 0", "FOOBAR whatever 1 2",
        flaser_line([1.0, 2.0], ts="1.5"), "RLASER 2 1 1 0 0 0 0 0 0 2 h 2",
    ]
    reader = open_log(write_lines(tmp_path / "mixed.clf", lines))
    assert len(list(reader)) == 1
    assert reader.stats.bad_lines == 0
    assert reader.stats.skipped == {
        "(comment)": 1, "(empty)": 1, "SYNC": 1, "NEFF": 1, "TRUEPOS": 1, "PARAM": 1,
        "FOOBAR": 1, "RLASER": 1}
    assert accounted(reader.stats) == reader.stats.lines == len(lines)


def test_rear_laser_on_request(tmp_path: Path) -> None:
    lines = ["PARAM robot_rearlaser_offset -0.2 0 h 0",
             flaser_line([1.0, 2.0, 3.0], ts="1"), flaser_line([4.0, 5.0], ts="1.1", name="RLASER"),
             flaser_line([1.0, 2.0, 3.0], ts="2"), flaser_line([6.0, 7.0], ts="2.1", name="RLASER")]
    path = write_lines(tmp_path / "rear.clf", lines)
    front = CarmenReader(path)
    assert [s.num_beams for s in front] == [3, 3]
    assert front.stats.skipped == {"RLASER": 2}
    assert front.stats.used == {"PARAM": 1}
    rear = CarmenReader(path, laser="rear")
    scans = list(rear)
    assert [s.ranges.tolist() for s in scans] == [[4.0, 5.0], [6.0, 7.0]]
    np.testing.assert_allclose(scans[0].laser_pose, [-0.2, 0.0, math.pi])
    assert rear.stats.skipped == {"FLASER": 2}


def test_one_scan_message_per_log(tmp_path: Path) -> None:
    scan = _synthetic_scans(np.random.default_rng(3), 1)[0]
    path = tmp_path / "both.clf"
    with CarmenWriter(path) as writer:
        writer.robotlaser1(scan)
    with open(path, "a") as f:
        f.write(flaser_line([1.0, 2.0]) + "\n")
        f.write(rawlaser_line([1.0, 2.0], "3") + "\n")
    reader = open_log(path)
    assert [s.num_beams for s in reader] == [scan.num_beams]
    assert reader.meta.scan_message == "ROBOTLASER1"
    assert reader.stats.skipped == {"FLASER": 1, "RAWLASER1": 1}


# --------------------------------------------------------------------------- writer round trip


def _synthetic_scans(rng: np.random.Generator, count: int) -> list[Scan]:
    n = 682
    angles = (np.arange(n) - 340.5) * (np.pi / 512)
    scans = []
    for k in range(count):
        ranges = rng.uniform(0.02, 4.0, n)
        valid = rng.random(n) > 0.2
        odometry = np.array([rng.normal(0, 5), rng.normal(0, 5), rng.uniform(-np.pi, np.pi)])
        laser_pose = np.array([0.12, -0.03, 0.05])
        scans.append(Scan(index=k, timestamp=0.2 * k, stamp=f"{0.2 * k:.7f}", angles=angles,
                          ranges=np.where(valid, ranges, 0.0), valid=valid,
                          odometry=odometry, laser_pose=laser_pose, max_range=4.0))
    return scans


def test_writer_reader_round_trip(tmp_path: Path) -> None:
    scans = _synthetic_scans(np.random.default_rng(7), 6)
    path = tmp_path / "log.clf"
    with CarmenWriter(path) as writer:
        writer.comment("vorslam simulate world.geojson --seed 7")
        writer.param("robot_frontlaser_offset", 0.12)
        writer.param("simulator_seed", 7)
        for scan in scans:
            writer.odom(scan.odometry, scan.timestamp)
            writer.robotlaser1(scan)
    reader = open_log(path)
    read = list(reader)
    assert reader.meta.simulated
    assert reader.meta.sensor == "urg04lx"
    assert len(read) == len(scans)
    for original, back in zip(scans, read, strict=True):
        np.testing.assert_allclose(back.angles, original.angles, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(back.valid, original.valid)
        np.testing.assert_array_equal(back.ranges[back.valid], original.ranges[original.valid])
        np.testing.assert_array_equal(back.odometry, original.odometry)
        np.testing.assert_allclose(back.laser_pose, original.laser_pose, rtol=0, atol=1e-12)
        assert back.stamp == original.stamp
        assert back.timestamp == float(original.stamp)
        assert back.max_range == original.max_range
        assert back.sensor == "urg04lx"
    # ROBOTLASER1 carries odometry: the ODOM lines were merely skipped; one PARAM was read
    assert reader.stats.skipped == {"(comment)": 1, "ODOM": 6, "PARAM": 1}
    assert reader.stats.used == {"PARAM": 1}


def test_writer_round_trip_gzip(tmp_path: Path) -> None:
    scans = _synthetic_scans(np.random.default_rng(8), 3)
    path = tmp_path / "log.clf.gz"
    with CarmenWriter(path) as writer:
        for scan in scans:
            writer.robotlaser1(scan)
    read = list(open_log(path))
    assert [s.stamp for s in read] == [s.stamp for s in scans]
    np.testing.assert_array_equal(read[2].ranges[read[2].valid], scans[2].ranges[scans[2].valid])


# --------------------------------------------------------------------------- ODOM pairing


def test_rawlaser_odometry_interpolated_from_odom(tmp_path: Path) -> None:
    # the robot drives x = t along the axis while turning theta = 0.1 t
    lines = [rawlaser_line([1.0, 2.0], "-0.5")]  # before any ODOM: takes the first one
    for k in range(5):
        lines.append(odom_line(float(k), 0.0, 0.1 * k, str(k)))
        lines.append(rawlaser_line([1.0, 2.0], f"{k}.25"))
    lines.append(rawlaser_line([1.0, 2.0], "7.5"))  # after the last ODOM: takes the last one
    reader = open_log(write_lines(tmp_path / "raw.clf", lines))
    scans = list(reader)
    assert [s.index for s in scans] == list(range(7))
    assert [s.stamp for s in scans] == ["-0.5", "0.25", "1.25", "2.25", "3.25", "4.25", "7.5"]
    np.testing.assert_allclose(scans[0].odometry, [0.0, 0.0, 0.0], atol=1e-12)
    for k in range(1, 5):
        t = k - 1 + 0.25
        np.testing.assert_allclose(scans[k].odometry, [t, 0.0, 0.1 * t], atol=1e-12)
    np.testing.assert_allclose(scans[5].odometry, [4.0, 0.0, 0.4], atol=1e-12)  # none follows
    np.testing.assert_allclose(scans[6].odometry, [4.0, 0.0, 0.4], atol=1e-12)
    assert reader.stats.odometry_interpolated == 7
    assert reader.stats.used == {"ODOM": 5}
    assert "ODOM" not in reader.stats.skipped


def test_odometry_interpolation_across_pi(tmp_path: Path) -> None:
    lines = [odom_line(0.0, 0.0, 3.1, "0"), rawlaser_line([1.0], "0.5"),
             odom_line(0.0, 2.0, -3.1, "1")]
    (scan,) = list(open_log(write_lines(tmp_path / "wrap.clf", lines)))
    assert abs(wrap_angle(scan.odometry[2] - math.pi)) < 1e-12
    np.testing.assert_allclose(scan.odometry[:2], [0.0, 1.0], atol=1e-12)


def test_rawlaser_without_any_odom_has_no_odometry(tmp_path: Path) -> None:
    reader = open_log(write_lines(tmp_path / "raw.clf", [rawlaser_line([1.0], "1"),
                                                          rawlaser_line([2.0], "2")]))
    scans = list(reader)
    assert len(scans) == 2 and all(s.odometry is None for s in scans)
    assert scans[0].max_range == 30.0
    assert reader.stats.odometry_interpolated == 0


def test_pending_buffer_is_bounded(tmp_path: Path) -> None:
    # an ODOM stream stamped far in the past never reaches the scans' time
    lines = [odom_line(0.0, 0.0, 0.0, "0"), odom_line(1.0, 0.0, 0.0, "1")]
    lines += [rawlaser_line([1.0], str(100 + k)) for k in range(200)]
    reader = open_log(write_lines(tmp_path / "raw.clf", lines))
    scans = iter(reader)
    first = next(scans)
    # the first scan came out before the end of the file was reached
    assert reader.stats.lines < len(lines)
    np.testing.assert_allclose(first.odometry, [1.0, 0.0, 0.0])
    assert sum(1 for _ in scans) == 199


# --------------------------------------------------------------------------- timestamps, overrides


def test_nonincreasing_and_constant_timestamps(tmp_path: Path) -> None:
    stamps = ["1", "2", "2", "1.5", "3"]
    reader = open_log(write_lines(tmp_path / "t.clf", [flaser_line([1.0], ts=s) for s in stamps]))
    scans = list(reader)
    assert [s.stamp for s in scans] == stamps  # reported, not reordered
    assert reader.stats.nonincreasing_timestamps == 2
    assert not reader.stats.constant_timestamps

    zero = write_lines(tmp_path / "zero.clf", [flaser_line([1.0], ts="0")] * 4)
    reader = open_log(zero)
    list(reader)
    assert reader.stats.constant_timestamps
    assert reader.stats.nonincreasing_timestamps == 3

    restamped = list(open_log(zero, LogOptions(time_from_index=0.1)))
    assert [s.stamp for s in restamped] == ["0.0", "0.1", "0.2", "0.3"]
    np.testing.assert_allclose([s.timestamp for s in restamped], [0.0, 0.1, 0.2, 0.3],
                               rtol=0, atol=1e-15)


@pytest.mark.data
def test_overrides_win_over_the_log(shared_data: Path) -> None:
    fr079 = "fr079/freiburg-079-corrected.log.gz"
    options = LogOptions(laser_pose=(0.3, 0.1, 0.2), max_range=5.0)
    scan = next(iter(open_log(shared_data / fr079, options)))
    np.testing.assert_array_equal(scan.laser_pose, [0.3, 0.1, 0.2])
    assert scan.max_range == 5.0
    assert not (scan.ranges[scan.valid] >= 5.0).any()
    expected = (scan.ranges >= MIN_RANGE) & (scan.ranges < 5.0)
    np.testing.assert_array_equal(scan.valid, expected)
    assert expected.sum() < scan.num_beams  # the override removed readings

    rl1 = next(iter(open_log(shared_data / CSAIL_RL1, options)))
    np.testing.assert_array_equal(rl1.laser_pose, [0.3, 0.1, 0.2])
    assert rl1.max_range == 5.0 and not (rl1.ranges[rl1.valid] >= 5.0).any()


def test_robotlaser1_laser_pose_is_relative_to_robot(tmp_path: Path) -> None:
    scan = _synthetic_scans(np.random.default_rng(11), 1)[0]
    path = tmp_path / "pose.clf"
    with CarmenWriter(path) as writer:
        writer.robotlaser1(scan)
    tokens = path.read_text().split()
    n = int(tokens[8])
    laser_world = np.array(tokens[10 + n:13 + n], dtype=float)
    np.testing.assert_allclose(laser_world, compose(scan.odometry, scan.laser_pose), atol=1e-12)
    back = next(iter(open_log(path)))
    np.testing.assert_allclose(compose(back.odometry, back.laser_pose), laser_world, atol=1e-12)


def test_missing_and_unknown_files(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="no such file"):
        open_log(tmp_path / "absent.clf")
    with pytest.raises(LogFormatError, match="empty"):
        open_log(write_lines(tmp_path / "empty.clf", [""]))
    with pytest.raises(LogFormatError, match=r"not a recognised laser log"):
        open_log(write_lines(tmp_path / "text.clf", ["hello world"]))
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n\x00\x01")
    with pytest.raises(LogFormatError, match="x.bag: rosbags cannot read the bag"):
        open_log(bag)
    ros2 = tmp_path / "ros2"
    ros2.mkdir()
    (ros2 / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    with pytest.raises(LogFormatError, match="ROS 2 bag"):
        open_log(ros2)


def test_truncated_gzip_is_reported(tmp_path: Path) -> None:
    lines = _synthetic_flaser_log(np.random.default_rng(4), 40)
    full = tmp_path / "full.clf.gz"
    with gzip.open(full, "wt") as f:
        f.write("\n".join(lines) + "\n")
    data = full.read_bytes()
    cut = tmp_path / "cut.clf.gz"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(LogFormatError, match="truncated"):
        list(open_log(cut))
    reader = open_log(cut, LogOptions(lenient=True))
    scans = list(reader)
    assert 0 < len(scans) < 40
    assert reader.stats.bad_lines == 1


# --------------------------------------------------------------------------- trajectory files


def test_tum_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    poses = np.column_stack((rng.normal(0, 10, 50), rng.normal(0, 10, 50),
                             rng.uniform(-np.pi, np.pi, 50)))
    stamps = [f"976052890.{k:06d}" for k in range(50)]
    path = tmp_path / "trajectory.tum"
    write_tum(path, stamps, poses, header="estimated by a test")
    lines = path.read_text().splitlines()
    assert lines[0] == "# estimated by a test"
    first = lines[1].split()
    assert first[0] == stamps[0] and first[3] == "0" and len(first) == 8
    q = np.array(first[4:], dtype=float)
    np.testing.assert_allclose(q, [0, 0, math.sin(poses[0, 2] / 2), math.cos(poses[0, 2] / 2)],
                               atol=1e-15)
    back = read_tum(path)
    assert back.stamps == tuple(stamps)
    np.testing.assert_array_equal(back.poses[:, :2], poses[:, :2])
    np.testing.assert_allclose(wrap_angle(back.poses[:, 2] - poses[:, 2]), 0.0, atol=1e-14)
    np.testing.assert_array_equal(back.timestamps, [float(s) for s in stamps])

    floats = tmp_path / "floats.tum"
    write_tum(floats, [0.1 * k for k in range(50)], poses)
    np.testing.assert_array_equal(read_tum(floats).timestamps, [0.1 * k for k in range(50)])


def test_tum_errors(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "bad.tum", ["# header", "1 0 0 0 0 0 0 1", "2 0 0 0 0 0 nan 1"])
    with pytest.raises(LogFormatError, match=rf"{path}:3: .*'nan' is not a finite number"):
        read_tum(path)
    path = write_lines(tmp_path / "short.tum", ["1 0 0 0 0 0 0 1", "2 0 0 0 0 0 1"])
    with pytest.raises(LogFormatError, match=rf"{path}:2: expected 8 columns"):
        read_tum(path)
    path = write_lines(tmp_path / "zero.tum", ["1 0 0 0 0 0 0 1", "", "2 0 0 0 0 0 0 0"])
    with pytest.raises(LogFormatError, match=rf"{path}:3: the quaternion is zero"):
        read_tum(path)
    with pytest.raises(ValueError, match="timestamps for"):
        write_tum(tmp_path / "x.tum", ["1"], np.zeros((2, 3)))


@pytest.mark.data
def test_gmapping_pose_file_matches_the_log_stamps(shared_data: Path) -> None:
    poses = read_pose_file(shared_data / "intel/intel-910scans-gmapping-poses.txt")
    assert len(poses) == 910
    np.testing.assert_allclose(poses.poses[0], [0.600266, -0.032033, -0.354665])
    scans = list(open_log(shared_data / INTEL))
    assert poses.stamps == tuple(s.stamp for s in scans)
    # the GMapping-corrected .gfs log carries the same corrected poses as odometry, in its
    # own file order (4 pairs of scans are swapped there: its 4 non-increasing timestamps)
    corrected = np.array([s.odometry for s in open_log(shared_data / "intel/intel.gfs.log")])
    expected = poses.poses
    difference = corrected - expected
    difference[:, 2] = wrap_angle(difference[:, 2])
    differ = np.flatnonzero(np.abs(difference).max(axis=1) > 1e-6)
    np.testing.assert_array_equal(differ, [294, 295, 600, 601, 626, 627, 724, 725])
    swapped = corrected.copy()
    swapped[differ] = corrected[differ.reshape(-1, 2)[:, ::-1].ravel()]
    difference = swapped - expected
    difference[:, 2] = wrap_angle(difference[:, 2])
    assert np.abs(difference).max() <= 1e-6


def test_a_negative_reading_is_no_point(tmp_path: Path) -> None:
    """A bad beam (a reading of -1, as a faulty log writes it) is a beam without a point:
    never a point behind the laser; every other beam of the scan is read as written."""
    ranges = [2.0 + 0.01 * k for k in range(180)]
    ranges[50] = -1.0
    line = ("FLASER 180 " + " ".join(f"{r:g}" for r in ranges)
            + " 0 0 0 0 0 0 1.0 host 1.0\n")
    path = tmp_path / "bad_beam.clf"
    path.write_text(line)
    (scan,) = list(open_log(path))
    assert not scan.valid[50] and scan.valid.sum() == 179
    points = scan.points_robot()
    assert len(points) == 179
    assert np.all(np.hypot(points[:, 0], points[:, 1]) >= 2.0 - 1e-9)


@pytest.mark.parametrize("suffix", [".clf", ".clf.gz"])
def test_a_split_log_reads_as_the_whole_in_two_parts(tmp_path: Path, suffix: str) -> None:
    from vorslam.io.carmen_writer import split_carmen_log

    whole = REPO_SAMPLE / "log.clf"
    log = tmp_path / f"whole{suffix}"
    with (gzip.open if suffix.endswith(".gz") else open)(log, "wb") as handle:
        handle.write(whole.read_bytes())
    first, second = tmp_path / f"a{suffix}", tmp_path / f"b{suffix}"
    assert split_carmen_log(log, 25, first, second) == (25, 43)
    scans = list(open_log(whole))
    parts = [list(open_log(first)), list(open_log(second))]
    assert [len(p) for p in parts] == [25, 43]
    for got, expected in zip(parts[0] + parts[1], scans, strict=True):
        assert got.stamp == expected.stamp
        assert np.array_equal(got.ranges, expected.ranges)
        assert np.array_equal(got.odometry, expected.odometry)
    # the header (PARAM lines: the laser's mounting, its range) is in both parts
    params = [line for line in whole.read_text().splitlines() if line.startswith("PARAM")]
    assert params
    for part in (first, second):
        with gzip.open(part, "rt") if suffix.endswith(".gz") else open(part) as handle:
            text = handle.read()
        assert all(line in text.splitlines() for line in params)
