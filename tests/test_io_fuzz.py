"""Fuzzing the log readers: random garbage lines and mutated valid lines never make a reader
raise anything but ``LogFormatError`` (strict), and never raise at all in lenient mode,
where every line is accounted for (a scan, a malformed line, a skipped or a used message)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vorslam.errors import LogFormatError
from vorslam.io import CarmenReader, LogOptions, MinesReader, open_log
from vorslam.io.carmen_writer import CarmenWriter
from vorslam.scan import Scan

FUZZ = settings(max_examples=120, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


def _valid_carmen_lines(tmp: Path) -> list[str]:
    """A small valid log with every message the reader parses (written by CarmenWriter)."""
    rng = np.random.default_rng(0)
    n = 12
    angles = np.linspace(-2.0, 2.0, n)
    path = tmp / "seed.clf"
    with CarmenWriter(path) as writer:
        writer.comment("vorslam simulate fuzz")
        writer.param("robot_frontlaser_offset", 0.1)
        writer.param("robot_front_laser_max", 30.0)
        for k in range(3):
            valid = rng.random(n) > 0.3
            scan = Scan(index=k, timestamp=0.2 * k, angles=angles,
                        ranges=np.where(valid, rng.uniform(0.1, 4.0, n), 0.0), valid=valid,
                        odometry=rng.normal(0, 1, 3), max_range=4.0)
            writer.odom(scan.odometry, scan.timestamp)
            writer.robotlaser1(scan)
    lines = path.read_text().splitlines()
    ranges = " ".join(f"{r:.2f}" for r in rng.uniform(0.5, 9.0, 6))
    lines += [
        f"FLASER 6 {ranges} 0 0 0 0.1 0.2 0.3 7.5 host 7.5",
        f"RAWLASER1 0 -1.57 3.14 0.628 20 0.01 0 6 {ranges} 0 7.6 host 7.6",
        "ODOM 1 2 0.5 0 0 0 7.7 host 7.7",
        "SYNC 7.8 host 7.8",
        "NEFF 4.2 7.9 host 7.9",
        "",
    ]
    return lines


_token = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "0", "-1", "1e308", "1e999", "1_0", "abc", "",
                     "FLASER", "ROBOTLASER1", "ODOM", "PARAM", "#", "99999999999", "3", "0.5",
                     "\x00", "é", "１２"]),
    st.text(max_size=8),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**6, 10**6).map(str),
)


@st.composite
def _mutated(draw, lines: list[str]) -> list[str]:
    """Apply a few random edits to a list of lines."""
    lines = list(lines)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(
            ["replace", "delete", "insert_token", "truncate", "garbage", "duplicate", "swap"]))
        k = draw(st.integers(0, len(lines) - 1))
        tokens = lines[k].split()
        if kind == "replace" and tokens:
            tokens[draw(st.integers(0, len(tokens) - 1))] = draw(_token)
            lines[k] = " ".join(tokens)
        elif kind == "delete" and tokens:
            del tokens[draw(st.integers(0, len(tokens) - 1))]
            lines[k] = " ".join(tokens)
        elif kind == "insert_token":
            tokens.insert(draw(st.integers(0, len(tokens))), draw(_token))
            lines[k] = " ".join(tokens)
        elif kind == "truncate":
            lines[k] = lines[k][: draw(st.integers(0, max(len(lines[k]) - 1, 0)))]
        elif kind == "garbage":
            lines.insert(k, draw(st.text(max_size=60)).replace("\n", " ").replace("\r", " "))
        elif kind == "duplicate":
            lines.insert(k, lines[k])
        elif kind == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[k], lines[j] = lines[j], lines[k]
    return lines


def _write(path: Path, lines: list[str]) -> Path:
    path.write_bytes(("\n".join(lines) + "\n").encode("utf-8", errors="surrogatepass"))
    return path


def _accounted(stats) -> int:
    return stats.scans + stats.bad_lines + sum(stats.skipped.values()) + sum(stats.used.values())


def _check_reader(make_reader, path: Path) -> None:
    try:
        for scan in make_reader(path, LogOptions()):
            assert np.isfinite(scan.ranges).all()
            assert len(scan.angles) == len(scan.valid) == scan.num_beams
    except LogFormatError as error:
        assert error.line >= 0 and str(path) in str(error)
    reader = make_reader(path, LogOptions(lenient=True))
    scans = list(reader)
    assert [s.index for s in scans] == list(range(len(scans)))
    assert reader.stats.scans == len(scans)
    assert _accounted(reader.stats) == reader.stats.lines
    assert len(reader.stats.bad_line_reasons) == min(reader.stats.bad_lines, 10)


@pytest.fixture(scope="module")
def carmen_lines(tmp_path_factory) -> list[str]:
    return _valid_carmen_lines(tmp_path_factory.mktemp("seed"))


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_mutated_carmen_lines(tmp_path: Path, carmen_lines: list[str], data) -> None:
    lines = data.draw(_mutated(carmen_lines))
    path = _write(tmp_path / "fuzz.clf", lines)
    _check_reader(CarmenReader, path)


@FUZZ
@given(garbage=st.lists(st.text(max_size=80), min_size=1, max_size=10))
def test_garbage_lines_in_a_carmen_log(tmp_path: Path, carmen_lines: list[str],
                                       garbage: list[str]) -> None:
    lines = list(carmen_lines)
    for k, text in enumerate(garbage):
        lines.insert((7 * k) % len(lines), text.replace("\n", " ").replace("\r", " "))
    path = _write(tmp_path / "garbage.clf", lines)
    _check_reader(CarmenReader, path)


@FUZZ
@given(garbage=st.lists(st.text(max_size=80), max_size=6), binary=st.binary(max_size=200))
def test_open_log_on_anything(tmp_path: Path, garbage: list[str], binary: bytes) -> None:
    path = tmp_path / "anything.log"
    path.write_bytes(("\n".join(garbage)).encode("utf-8", errors="surrogatepass") + binary)
    try:
        reader = open_log(path, LogOptions(lenient=True))
    except LogFormatError:
        return  # not a log at all: a clear error, nothing else
    scans = list(reader)
    assert _accounted(reader.stats) == reader.stats.lines
    assert reader.stats.scans == len(scans)


def _mines_line(k: int) -> str:
    fields = ["0"] * 707
    fields[0], fields[2], fields[3] = str(1000 + 100_000 * k), str(10 * k), str(13 * k)
    fields[7] = "170.5"
    fields[24:706] = [str(500 + (37 * j) % 3000) for j in range(682)]
    return " ".join(fields)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_mutated_mines_lines(tmp_path: Path, data) -> None:
    lines = data.draw(_mutated([_mines_line(k) for k in range(4)]))
    path = _write(tmp_path / "fuzz.dat", lines)
    _check_reader(MinesReader, path)
