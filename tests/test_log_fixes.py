"""GPS fixes carried by the log itself: a simulated run whose true-position fixes are written
into its CARMEN log as NMEA GGA lines is run as it is (the fixes become position factors),
with the same fixes given as a file (the same run, byte for byte), and with ``--fixes none``
(the run of the log without GGA lines, byte for byte); a configuration that cannot use them
says so instead of failing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.config import Config, with_overrides
from vorslam.io.fixes import read_fixes, read_log_fixes, write_fixes
from vorslam.io.logs import log_info
from vorslam.runner import run_log

ORIGIN = (48.0, 7.85)  # degrees: where the simulated world's origin is put on the Earth
WGS84_A = 6378137.0
WGS84_E2 = (1.0 / 298.257223563) * (2.0 - 1.0 / 298.257223563)
RTK_UERE = 0.02  # m per HDOP unit of a quality-4 (RTK fixed) GGA line


def nmea(degrees: float, width: int) -> str:
    """``ddmm.mmmmmmmm`` (``dddmm...`` for ``width`` 3) of a non-negative angle."""
    whole = math.floor(degrees)
    return f"{whole:0{width}d}{(degrees - whole) * 60.0:011.8f}"


def gga_line(t: float, east: float, north: float, sigma: float) -> str:
    """A CARMEN ``NMEAGGA`` line of a position ``east, north`` metres from :data:`ORIGIN`
    (first-order radii of curvature: the reader's exact conversion puts it within mm)."""
    s2 = math.sin(math.radians(ORIGIN[0])) ** 2
    meridian = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * s2) ** 1.5
    normal = WGS84_A / math.sqrt(1 - WGS84_E2 * s2)
    latitude = ORIGIN[0] + math.degrees(north / meridian)
    longitude = ORIGIN[1] + math.degrees(east / (normal * math.cos(math.radians(ORIGIN[0]))))
    hdop = sigma / RTK_UERE
    return (f"NMEAGGA 1 120000.00 {nmea(latitude, 2)} N {nmea(longitude, 3)} E 4 9 {hdop!r} "
            f"250.0 0.0 48.0 0.0 0 {t!r} host {t!r}")


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """A 40-scan arched-corridor run (1 Hz fixes, σ 5 cm): its log, and the log with the fixes
    as GGA lines, each after the last scan line at or before its time."""
    from vorslam.sim.simulate import FixModel, simulate, write_simulation
    from vorslam.sim.world import load_world

    root = tmp_path_factory.mktemp("log_fixes")
    world = load_world(Path(__file__).parents[1] / "data" / "worlds" / "arched_corridor.geojson")
    write_simulation(simulate(world, 1, steps=40, fixes=FixModel(1.0, 0.05)), root / "sim")
    fixes = read_fixes(root / "sim" / "fixes.txt")
    pending = [gga_line(float(t), float(x), float(y), float(s)) for t, (x, y), s in
               zip(fixes.timestamps, fixes.xy, fixes.sigma, strict=True)]
    times = list(fixes.timestamps)
    lines = []
    for line in (root / "sim" / "log.clf").read_text().splitlines():
        lines.append(line)
        tokens = line.split()
        if tokens and tokens[0] == "ROBOTLASER1":
            while times and times[0] <= float(tokens[-3]):
                times.pop(0)
                lines.append(pending.pop(0))
    lines += pending
    (root / "gps.clf").write_text("\n".join(lines) + "\n")
    return {"plain": root / "sim" / "log.clf", "gps": root / "gps.clf", "root": root,
            "fixes": root / "sim" / "fixes.txt"}


def _config() -> Config:
    return with_overrides(Config(), {"pipeline.predict_source": "scanmatch",
                                     "loops.enabled": False})


def test_the_logs_fixes_are_the_simulated_ones(logs):
    fixes = read_log_fixes(logs["gps"])
    truth = read_fixes(logs["fixes"])
    assert len(fixes) == len(truth) == 8
    np.testing.assert_allclose(fixes.timestamps, truth.timestamps)
    # metres about the first fix, to the mm of the first-order conversion
    np.testing.assert_allclose(fixes.xy, truth.xy - truth.xy[0], atol=2e-3)
    np.testing.assert_allclose(fixes.sigma, truth.sigma)
    assert len(read_log_fixes(logs["plain"])) == 0
    assert log_info(logs["gps"])["gps_fixes"] == 8 and log_info(logs["plain"])["gps_fixes"] == 0


def test_vorslam_info_counts_the_fixes(logs, capsys):
    assert main(["info", str(logs["gps"])]) == 0
    assert "GPS fixes:     8 (position factors in 'vorslam run'" in capsys.readouterr().out


def test_a_log_with_gps_fixes_uses_them(logs, tmp_path):
    config = _config()
    own = run_log(logs["gps"], tmp_path / "own", config, handle_sigterm=False)
    assert own.summary["fixes"] == {"from": "log", "source": str(logs["gps"]), "count": 8}
    assert any("8 GPS fixes in the log: position factors" in note
               for note in own.summary["log_notes"])
    assert own.summary["backend"]["factors"]["fix"] > 0
    # the same fixes as a file: the same run
    write_fixes(tmp_path / "fixes.txt", read_log_fixes(logs["gps"]))
    given = run_log(logs["gps"], tmp_path / "given", config, fixes=tmp_path / "fixes.txt",
                    handle_sigterm=False)
    assert given.summary["fixes"]["from"] == "file"
    assert ((tmp_path / "own" / "trajectory.tum").read_bytes()
            == (tmp_path / "given" / "trajectory.tum").read_bytes())
    # without them: the run of the log without GGA lines
    without = run_log(logs["gps"], tmp_path / "without", config, log_fixes=False,
                      handle_sigterm=False)
    plain = run_log(logs["plain"], tmp_path / "plain", config, handle_sigterm=False)
    assert without.summary["fixes"] is None and plain.summary["fixes"] is None
    assert without.summary["backend"]["factors"].get("fix", 0) == 0
    assert ((tmp_path / "without" / "trajectory.tum").read_bytes()
            == (tmp_path / "plain" / "trajectory.tum").read_bytes())
    assert ((tmp_path / "own" / "trajectory.tum").read_bytes()
            != (tmp_path / "plain" / "trajectory.tum").read_bytes())


def test_fixes_the_run_cannot_use_are_a_note_not_an_error(logs, tmp_path, capsys):
    code = main(["run", str(logs["gps"]), "-o", str(tmp_path / "ekf"), "--quiet",
                 "--set", "backend.kind=ekf", "--set", "loops.enabled=false"])
    assert code == 0
    err = capsys.readouterr().err
    assert "note: 8 GPS fixes in the log not used: fixes need the factor graph" in err
    code = main(["run", str(logs["gps"]), "-o", str(tmp_path / "none"), "--quiet",
                 "--fixes", "none", "--stop-after", "3"])
    assert code == 0
    assert "GPS fixes" not in capsys.readouterr().err


def test_a_session_on_a_saved_map_leaves_the_logs_fixes_out(logs, tmp_path):
    # The saved map's fixes were metres about another first fix: pairing this log's would
    # put them in a frame the map's F does not describe.
    config = _config()
    first = run_log(logs["gps"], tmp_path / "first", config, stop_after=20,
                    save=tmp_path / "state.npz", handle_sigterm=False)
    assert first.summary["fixes"]["count"] == 8
    second = run_log(logs["gps"], tmp_path / "second", config,
                     map_state=tmp_path / "state.npz", handle_sigterm=False)
    assert second.summary["fixes"] is None
    assert any("8 GPS fixes in the log not used: with --map" in note
               for note in second.summary["log_notes"])
