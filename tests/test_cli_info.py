"""``vorslam info``: JSON and text summaries of the shared logs, errors and options."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vorslam.cli.main import main

INTEL = "intel/intel-910scans-odom.clf"
CSAIL = "mit-csail/mit-csail.clf.gz"
MINES = "urg04lx-mines/exp1.dat"


def info_json(capsys, *args: str) -> dict:
    assert main(["info", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.data
@pytest.mark.parametrize(("name", "scans", "beams", "fov_deg", "duration_s", "sensor"), [
    # durations: last minus first scan timestamp of the raw files
    (INTEL, 910, 180, 179.0, 976055541.103089 - 976052890.244111, "sick"),
    (CSAIL, 1988, 361, 180.0, 1134865053.892206 - 1134864629.895182, "sick"),
    (MINES, 756, 682, 681 * 180 / 512, (287007421 - 212387282) * 1e-6, "urg04lx"),
])
def test_info_json_counts(shared_data: Path, capsys, name, scans, beams, fov_deg, duration_s,
                          sensor) -> None:
    info = info_json(capsys, str(shared_data / name))
    assert info["scans"] == scans
    assert info["beams"] == beams
    assert info["beam_counts"] == {}
    assert info["fov_deg"] == pytest.approx(fov_deg, abs=1e-6)
    assert info["duration_s"] == pytest.approx(duration_s, abs=1e-6)
    assert info["odometry"] is True
    assert info["bad_lines"] == 0
    assert info["sensor"] == sensor
    assert info["nonincreasing_timestamps"] == 0
    assert info["constant_timestamps"] is False


@pytest.mark.data
def test_info_text(shared_data: Path, capsys) -> None:
    assert main(["info", str(shared_data / INTEL)]) == 0
    out = capsys.readouterr().out
    assert "scans:" in out and " 910\n" in out
    assert "179.000 deg" in out
    assert "timestamps:" in out and "increasing" in out


@pytest.mark.data
def test_info_constant_timestamps_and_restamping(shared_data: Path, capsys) -> None:
    campus = str(shared_data / "freiburg-campus/freiburg-campus-corrected.log.gz")
    info = info_json(capsys, campus)
    assert info["constant_timestamps"] is True and info["duration_s"] == 0.0
    assert info["laser_pose"] == [-0.04, 0.0, 0.0] and info["max_range"] == 80.99
    assert main(["info", campus]) == 0
    assert "--time-from-index" in capsys.readouterr().out
    restamped = info_json(capsys, campus, "--time-from-index", "0.1")
    assert restamped["duration_s"] == pytest.approx(2007 * 0.1)
    assert restamped["last_stamp"] == "200.7"


def test_info_lenient_and_strict(tmp_path: Path, capsys) -> None:
    good = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 {t} host {t}"
    lines = [good.format(t=k) for k in range(5)]
    lines[2] = "FLASER 3 1.0 nan 3.0 0 0 0 0 0 0 2 host 2"
    path = tmp_path / "damaged.clf"
    path.write_text("\n".join(lines) + "\n")
    assert main(["info", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"{path}:3:" in err and "nan" in err
    info = info_json(capsys, str(path), "--lenient")
    assert info["scans"] == 4 and info["bad_lines"] == 1
    assert info["bad_line_reasons"][0].startswith(f"{path}:3:")
    assert info["fov_deg"] == pytest.approx(180.0)  # 3 beams (odd) of a FLASER: 90° steps
    assert main(["info", str(path), "--lenient"]) == 0
    assert "bad line:" in capsys.readouterr().out


def test_info_overrides(tmp_path: Path, capsys) -> None:
    path = tmp_path / "one.clf"
    path.write_text("FLASER 4 1.0 2.0 3.0 60.0 0 0 0 0 0 0 1 host 1\n")
    info = info_json(capsys, str(path), "--max-range", "2.5", "--laser-pose", "0.1,0,0")
    assert info["max_range"] == 2.5 and info["laser_pose"] == [0.1, 0.0, 0.0]


@pytest.mark.data
@pytest.mark.parametrize(("name", "scans", "beams"),
                         [("laser_scan_matcher_demo.bag", 360, 681),  # bag v2.0
                          ("laser_scan_sparsifier_demo.bag", 123, 512)])  # ROSRECORD V1.2
def test_info_ros_bags(shared_data: Path, capsys, name: str, scans: int, beams: int) -> None:
    bag = shared_data / "ccny-scan-tools-bags" / name
    assert main(["info", str(bag), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["scans"] == scans and info["beams"] == beams and info["odometry"] is False


def test_info_missing_file(tmp_path: Path, capsys) -> None:
    assert main(["info", str(tmp_path / "absent.clf")]) == 1
    assert "no such file" in capsys.readouterr().err
