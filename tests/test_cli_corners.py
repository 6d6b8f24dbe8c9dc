"""``vorslam corners`` and ``vorslam plot-scan`` on a simulated and on a real log."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from segmentation import extract
from vorslam.cli.corners import COLUMNS
from vorslam.cli.main import main
from vorslam.io.logs import open_log
from vorslam.sim.simulate import simulate, write_simulation
from vorslam.sim.world import load_world

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def simulated_log(tmp_path_factory: pytest.TempPathFactory, worlds_dir: Path) -> Path:
    out = tmp_path_factory.mktemp("sim")
    world = load_world(worlds_dir / "square_room.geojson")
    write_simulation(simulate(world, 4, steps=40), out)
    return out / "log.clf"


def _read(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        return list(reader.fieldnames or []), list(reader)


def _check_corners_file(log: Path, output: Path, capsys: pytest.CaptureFixture,
                        extra: list[str] | None = None) -> list[dict[str, str]]:
    assert main(["corners", str(log), "-o", str(output), *(extra or [])]) == 0
    printed = capsys.readouterr().out
    header, rows = _read(output)
    assert tuple(header) == COLUMNS
    # the same corners as the library gives, scan by scan, timestamps verbatim
    expected = []
    for scan in open_log(log):
        corners = extract(scan).corners
        for k in range(len(corners)):
            expected.append((scan.index, scan.stamp, *corners.features[k], corners.kind[k],
                             corners.cov[k]))
    assert len(rows) == len(expected) > 0
    for row, (step, stamp, x, y, phi, kind, cov) in zip(rows, expected, strict=True):
        assert int(row["step"]) == step and row["timestamp"] == stamp
        assert (float(row["x"]), float(row["y"]), float(row["phi"])) == (x, y, phi)
        assert row["kind"] == kind
        written = np.array([[row["cxx"], row["cxy"], row["cxphi"]],
                            [row["cxy"], row["cyy"], row["cyphi"]],
                            [row["cxphi"], row["cyphi"], row["cphiphi"]]], dtype=float)
        np.testing.assert_array_equal(written, cov)
        assert (0 < float(row["angle"]) < np.pi) == (kind == "concave")
    scans = len({int(r["step"]) for r in rows})
    assert f"{len(rows)} corners" in printed and "scans" in printed and scans > 0
    return rows


def test_corners_on_a_simulated_log(simulated_log: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture) -> None:
    rows = _check_corners_file(simulated_log, tmp_path / "corners.csv", capsys)
    assert {r["kind"] for r in rows} == {"concave", "convex"}  # room corners and the pillar


@pytest.mark.slow
def test_corners_on_a_real_log(shared_data: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture) -> None:
    log = shared_data / "intel" / "intel-910scans-odom.clf"
    rows = _check_corners_file(log, tmp_path / "corners.csv", capsys)
    # the stamps keep all their digits (microseconds)
    assert all(len(r["timestamp"].split(".")[-1]) >= 5 for r in rows[:20])


def test_corners_accepts_config_overrides(simulated_log: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture) -> None:
    """A band that admits no right angle leaves no corner in the square room."""
    out = tmp_path / "none.csv"
    assert main(["corners", str(simulated_log), "-o", str(out), "--set",
                 "segmentation.corner_min_angle=1.7", "--set",
                 "segmentation.corner_max_angle=2.0"]) == 0
    assert _read(out)[1] == []
    assert main(["corners", str(simulated_log), "-o", str(out), "--set",
                 "segmentation.split_sigmas=-1"]) == 1
    assert "segmentation.split_sigmas" in capsys.readouterr().err
    # a cross-field check of the section is an error message too, not a traceback
    assert main(["plot-scan", str(simulated_log), "--scan", "0", "-o", str(tmp_path / "x.png"),
                 "--set", "segmentation.corner_min_angle=2.5"]) == 1
    assert "corner_min_angle" in capsys.readouterr().err


def test_corners_reports_a_missing_log(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["corners", str(tmp_path / "nope.clf"), "-o", str(tmp_path / "c.csv")]) == 1
    assert "nope.clf" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".png", ".svg"])
def test_plot_scan_on_a_simulated_log(simulated_log: Path, tmp_path: Path, suffix: str,
                                      capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / f"scan{suffix}"
    assert main(["plot-scan", str(simulated_log), "--scan", "7", "-o", str(out),
                 "--ellipse-scale", "5"]) == 0
    data = out.read_bytes()
    assert data.startswith(PNG_MAGIC) if suffix == ".png" else b"<svg" in data[:400]
    assert "scan 7" in capsys.readouterr().out


def test_plot_scan_on_a_real_log(shared_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "mines.png"
    assert main(["plot-scan", str(shared_data / "urg04lx-mines" / "exp1.dat"), "--scan", "300",
                 "-o", str(out)]) == 0
    assert out.read_bytes().startswith(PNG_MAGIC) and out.stat().st_size > 10_000


def test_plot_scan_errors(simulated_log: Path, tmp_path: Path,
                          capsys: pytest.CaptureFixture) -> None:
    assert main(["plot-scan", str(simulated_log), "--scan", "40", "-o",
                 str(tmp_path / "x.png")]) == 1
    assert "has 40 scans" in capsys.readouterr().err
    assert main(["plot-scan", str(simulated_log), "--scan", "1", "-o",
                 str(tmp_path / "x.gif")]) == 1
    assert ".gif" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["plot-scan", str(simulated_log), "--scan", "-3", "-o", str(tmp_path / "x.png")])
