"""Absolute fixes: the fix-file reader and writer, CARMEN NMEA-GGA lines to local metres
(against the ellipsoid's radii of curvature), and the linear interpolation to scan times
(against positions on known straight and curved motions)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vorslam.errors import LogFormatError
from vorslam.fixes import (
    WGS84_A,
    WGS84_F,
    Fixes,
    degrees_from_nmea,
    interpolate_fixes,
    local_east_north,
)
from vorslam.io import CarmenReader, LogOptions
from vorslam.io.carmen import read_carmen_fixes
from vorslam.io.fixes import DEFAULT_SIGMA, read_fixes, write_fixes

# --------------------------------------------------------------------------- fix files


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_reader_takes_three_four_and_tum_columns_and_skips_comments(tmp_path):
    path = write(tmp_path / "f.txt", "# t x y sigma\n\n0 1 2\n0.5 3 4 0.25\n"
                 "1.5 5 6 0 0 0 0 1\n  # indented comment\n2e0 -7 8.5 2\n")
    fixes = read_fixes(path, default_sigma=0.7)
    np.testing.assert_array_equal(fixes.timestamps, [0.0, 0.5, 1.5, 2.0])
    np.testing.assert_array_equal(fixes.xy, [[1, 2], [3, 4], [5, 6], [-7, 8.5]])
    np.testing.assert_array_equal(fixes.sigma, [0.7, 0.25, 0.7, 2.0])
    assert fixes.stamps == ("0", "0.5", "1.5", "2e0") and fixes.origin is None
    assert read_fixes(path).sigma[0] == DEFAULT_SIGMA


@pytest.mark.parametrize(("text", "line", "reason"), [
    ("0 1 2\n1 2\n", 2, "expected 3 columns .* found 2"),
    ("# c\n0 1 2 3 4\n", 2, "found 5"),
    ("0 1 2\n1 x 2\n", 2, "column \\(field 2\\)"),
    ("0 1 nan\n", 1, "column \\(field 3\\)"),
    ("0 1 2 0\n", 1, "sigma \\(column 4\\) must be > 0 m, got 0"),
    ("0 1 2 -1\n", 1, "must be > 0"),
    ("0 1 2\n1 1 2\n1 1 3\n", 3, "timestamp 1 is not after the previous fix's 1"),
    ("5 1 2\n4 1 2\n", 2, "not after"),
])
def test_reader_names_file_line_and_reason(tmp_path, text, line, reason):
    path = write(tmp_path / "bad.txt", text)
    with pytest.raises(LogFormatError, match=rf"^{path}:{line}: .*{reason}") as caught:
        read_fixes(path)
    assert "\n" not in str(caught.value)


def test_reader_missing_file(tmp_path):
    with pytest.raises(LogFormatError, match="absent.txt: no such file"):
        read_fixes(tmp_path / "absent.txt")


def test_write_then_read_gives_the_same_numbers(tmp_path):
    rng = np.random.default_rng(3)
    fixes = Fixes(np.cumsum(rng.uniform(0.1, 1, 20)), rng.normal(0, 100, (20, 2)),
                  rng.uniform(0.01, 2, 20))
    write_fixes(tmp_path / "f.txt", fixes, header="two\nlines")
    back = read_fixes(tmp_path / "f.txt")
    assert (tmp_path / "f.txt").read_text().startswith("# two\n# lines\n")
    np.testing.assert_array_equal(back.timestamps, fixes.timestamps)
    np.testing.assert_array_equal(back.xy, fixes.xy)
    np.testing.assert_array_equal(back.sigma, fixes.sigma)


def test_fixes_refuse_unordered_or_bad_values():
    with pytest.raises(ValueError, match="strictly increasing"):
        Fixes(np.array([0.0, 0.0]), np.zeros((2, 2)), np.ones(2))
    with pytest.raises(ValueError, match="sigma"):
        Fixes(np.array([0.0]), np.zeros((1, 2)), np.zeros(1))


# --------------------------------------------------------------------------- interpolation


def test_interpolation_recovers_uniform_motion_exactly():
    # A robot at constant velocity: linear interpolation is exact between fixes.
    t_fix = np.arange(0.0, 10.0 + 1e-9, 1.0)
    velocity = np.array([0.4, -0.3])
    fixes = Fixes(t_fix, t_fix[:, None] * velocity + [2, 5], np.full(len(t_fix), 0.1))
    times = np.arange(0.0, 10.0 + 1e-9, 0.2)
    result = interpolate_fixes(fixes, times, max_gap=1.5)
    assert result.valid.all()
    np.testing.assert_allclose(result.xy, times[:, None] * velocity + [2, 5], atol=1e-12)
    np.testing.assert_allclose(result.sigma, 0.1)


def test_interpolation_on_a_circle_matches_the_chord():
    # On a curve the interpolated point lies on the chord: at the midpoint of a chord of a
    # circle of radius r over angle a, it is r (1 - cos(a/2)) inside the circle.
    r, omega = 5.0, 0.5  # m, rad/s
    t_fix = np.arange(0.0, 6.0, 1.0)
    xy = r * np.column_stack((np.cos(omega * t_fix), np.sin(omega * t_fix)))
    fixes = Fixes(t_fix, xy, np.linspace(0.1, 0.6, len(t_fix)))
    mid = t_fix[:-1] + 0.5
    result = interpolate_fixes(fixes, mid, max_gap=1.0)
    np.testing.assert_allclose(np.hypot(*result.xy.T), r * math.cos(omega * 1.0 / 2),
                               atol=1e-12)
    np.testing.assert_allclose(np.arctan2(result.xy[:, 1], result.xy[:, 0]), omega * mid,
                               atol=1e-12)
    np.testing.assert_allclose(result.sigma, 0.5 * (fixes.sigma[:-1] + fixes.sigma[1:]))


def test_interpolation_never_extrapolates_nor_bridges_a_long_gap():
    t_fix = np.array([1.0, 2.0, 3.0, 8.0, 9.0])
    fixes = Fixes(t_fix, np.column_stack((t_fix, 2 * t_fix)), np.ones(5))
    times = np.array([0.5, 1.0, 1.5, 3.0, 3.1, 5.0, 7.9, 8.0, 8.5, 9.0, 9.01])
    result = interpolate_fixes(fixes, times, max_gap=2.0)
    expected_valid = [False, True, True, True, False, False, False, True, True, True, False]
    np.testing.assert_array_equal(result.valid, expected_valid)
    np.testing.assert_allclose(result.xy[result.valid],
                               np.column_stack((times, 2 * times))[result.valid], atol=1e-12)
    assert np.isnan(result.xy[~result.valid]).all() and np.isnan(result.sigma[~result.valid]).all()
    # The same gap is bridged once the limit allows it.
    assert interpolate_fixes(fixes, times, max_gap=5.0).valid[4:7].all()


def test_interpolation_of_a_single_fix_and_of_none():
    one = Fixes(np.array([2.0]), np.array([[1.0, 1.0]]), np.array([0.5]))
    result = interpolate_fixes(one, np.array([1.0, 2.0, 3.0]), max_gap=1.0)
    np.testing.assert_array_equal(result.valid, [False, True, False])
    empty = Fixes(np.zeros(0), np.zeros((0, 2)), np.zeros(0))
    assert not interpolate_fixes(empty, np.array([0.0]), max_gap=1.0).valid.any()


# --------------------------------------------------------------------------- GPS


def radii(latitude_deg: float) -> tuple[float, float]:
    """Meridian and prime-vertical radii of curvature of WGS-84 (m), the textbook formulas."""
    e2 = WGS84_F * (2 - WGS84_F)
    s2 = math.sin(math.radians(latitude_deg)) ** 2
    return WGS84_A * (1 - e2) / (1 - e2 * s2) ** 1.5, WGS84_A / math.sqrt(1 - e2 * s2)


def test_nmea_degrees_and_minutes():
    assert degrees_from_nmea(4807.038) == pytest.approx(48 + 7.038 / 60, abs=1e-12)
    assert degrees_from_nmea(1131.0) == pytest.approx(11 + 31 / 60, abs=1e-12)
    assert degrees_from_nmea(0.5) == pytest.approx(0.5 / 60, abs=1e-15)
    with pytest.raises(ValueError, match="minutes"):
        degrees_from_nmea(4861.0)


def test_east_north_against_the_radii_of_curvature():
    origin = (48.0, 7.85)
    d = 1.0 / 60.0  # one arc minute
    enu = local_east_north(np.array([48.0, 48.0 + d, 48.0, 48.0 - d]),
                           np.array([7.85, 7.85, 7.85 + d, 7.85]), origin)
    m_mid_north, _ = radii(48.0 + d / 2)
    m_mid_south, _ = radii(48.0 - d / 2)
    _, n0 = radii(48.0)
    np.testing.assert_allclose(enu[0], [0, 0], atol=1e-9)
    # A minute north: along the meridian, M at the mid latitude times the angle (to 1 mm).
    assert enu[1, 0] == pytest.approx(0.0, abs=1e-6)
    assert enu[1, 1] == pytest.approx(m_mid_north * math.radians(d), abs=1e-3)
    assert enu[3, 1] == pytest.approx(-m_mid_south * math.radians(d), abs=1e-3)
    # A minute east: along the parallel, N cos(lat) times the angle; the parallel curves
    # away from the tangent plane's east axis, north by N cos sin (d lam)^2 / 2.
    lam = math.radians(d)
    phi = math.radians(48.0)
    assert enu[2, 0] == pytest.approx(n0 * math.cos(phi) * lam, abs=1e-3)
    assert enu[2, 1] == pytest.approx(n0 * math.cos(phi) * math.sin(phi) * lam**2 / 2, abs=1e-3)


def flaser(ts: float) -> str:
    ranges = " ".join(["2.0"] * 180)
    return f"FLASER 180 {ranges} 0 0 0 0 0 0 {ts!r} host {ts!r}"


def gga(ts: float, lat: str, ns: str, lon: str, ew: str, quality: int = 4,
        hdop: str = "1.5", name: str = "NMEAGGA") -> str:
    return (f"{name} 1 120000.00 {lat} {ns} {lon} {ew} {quality} 9 {hdop} 250.0 0.0 48.0 0.0 "
            f"0 {ts!r} host {ts!r}")


def test_carmen_gga_lines_become_fixes_in_metres(tmp_path):
    # 48 07.038 N, 11 31.000 E (the NMEA example), then one minute north, then one east.
    lines = [
        flaser(0.0), gga(0.5, "4807.038", "N", "01131.000", "E"),
        flaser(1.0), gga(1.5, "4808.038", "N", "01131.000", "E", quality=0),
        gga(2.0, "4808.038", "N", "01131.000", "E", quality=1, name="GPSNMEA"),
        flaser(2.5), gga(3.0, "4807.038", "N", "01132.000", "E", quality=2, hdop="0"),
    ]
    path = tmp_path / "gps.clf"
    path.write_text("\n".join(lines) + "\n")
    reader = CarmenReader(path)
    scans = list(reader)
    assert len(scans) == 3
    fixes = reader.fixes
    standalone = read_carmen_fixes(path)
    np.testing.assert_array_equal(fixes.xy, standalone.xy)
    np.testing.assert_array_equal(fixes.timestamps, [0.5, 2.0, 3.0])
    lat0 = 48 + 7.038 / 60
    assert fixes.origin == pytest.approx((lat0, 11 + 31 / 60))
    m, _ = radii(lat0 + 1 / 120)
    _, n0 = radii(lat0)
    np.testing.assert_allclose(fixes.xy[0], [0, 0], atol=1e-9)
    assert fixes.xy[1, 1] == pytest.approx(m * math.radians(1 / 60), abs=2e-3)
    assert fixes.xy[2, 0] == pytest.approx(n0 * math.cos(math.radians(lat0))
                                           * math.radians(1 / 60), abs=2e-3)
    # sigma: RTK fixed 0.02 m per HDOP unit, GPS 3 m, DGPS 1 m with HDOP unknown (0)
    np.testing.assert_allclose(fixes.sigma, [0.03, 4.5, 1.0])
    assert reader.stats.used["NMEAGGA"] == 2 and reader.stats.used["GPSNMEA"] == 1
    assert reader.stats.skipped["NMEAGGA"] == 1  # the quality-0 line


def test_carmen_gga_southern_and_western_hemispheres(tmp_path):
    path = tmp_path / "gps.clf"
    path.write_text("\n".join([gga(0.0, "3352.000", "S", "15112.000", "W"), flaser(0.1),
                               gga(1.0, "3351.000", "S", "15112.000", "W")]) + "\n")
    fixes = read_carmen_fixes(path)
    assert fixes.origin == pytest.approx((-(33 + 52 / 60), -(151 + 12 / 60)))
    assert fixes.xy[1, 1] > 1800  # one minute less south is north


@pytest.mark.parametrize(("line", "reason"), [
    (gga(1.0, "4807.038", "N", "01131.000", "E").rsplit(" ", 1)[0], "needs 18 fields"),
    (gga(1.0, "4807.038", "X", "01131.000", "E"), "latitude hemisphere \\(field 5\\)"),
    (gga(1.0, "4867.038", "N", "01131.000", "E"), "latitude \\(field 4\\).*minutes"),
    (gga(1.0, "9107.038", "N", "01131.000", "E"), "beyond 90 degrees"),
    (gga(1.0, "4807.038", "N", "01131.000", "E", quality=9), "gps_quality \\(field 8\\)"),
    (gga(1.0, "4807.038", "N", "abc", "E"), "longitude \\(field 6\\)"),
    (gga(0.1, "4807.038", "N", "01131.000", "E"), "not after the previous fix"),
])
def test_carmen_gga_malformed_lines(tmp_path, line, reason):
    path = tmp_path / "bad.clf"
    path.write_text("\n".join([flaser(0.0), gga(0.5, "4807.038", "N", "01131.000", "E"),
                               line, flaser(2.0)]) + "\n")
    with pytest.raises(LogFormatError, match=rf"^{path}:3: (NMEAGGA: )?.*{reason}") as caught:
        read_carmen_fixes(path)
    assert "\n" not in str(caught.value)
    with pytest.raises(LogFormatError, match=rf"^{path}:3: NMEAGGA: .*{reason}"):
        list(CarmenReader(path))
    lenient = CarmenReader(path, LogOptions(lenient=True))
    assert len(list(lenient)) == 2 and lenient.stats.bad_lines == 1
    assert len(lenient.fixes) == 1
    assert len(read_carmen_fixes(path, LogOptions(lenient=True))) == 1


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**31), max_gap=st.floats(0.2, 3.0))
def test_interpolation_properties(seed, max_gap):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 12))
    t_fix = np.cumsum(rng.uniform(0.05, 2.5, n))
    fixes = Fixes(t_fix, rng.normal(0, 10, (n, 2)), rng.uniform(0.1, 1.0, n))
    times = np.concatenate((rng.uniform(t_fix[0] - 1, t_fix[-1] + 1, 30), t_fix[:3]))
    result = interpolate_fixes(fixes, times, max_gap)
    for k, t in enumerate(times):
        if t in t_fix:
            j = int(np.flatnonzero(t_fix == t)[0])
            assert result.valid[k] and (result.xy[k] == fixes.xy[j]).all()
            continue
        b = int(np.searchsorted(t_fix, t))
        bracketed = 0 < b < n and t_fix[b] - t_fix[b - 1] <= max_gap
        assert result.valid[k] == bracketed
        if bracketed:
            # on the segment between the two fixes, at the time's fraction of the way
            f = (t - t_fix[b - 1]) / (t_fix[b] - t_fix[b - 1])
            np.testing.assert_allclose(result.xy[k], fixes.xy[b - 1]
                                       + f * (fixes.xy[b] - fixes.xy[b - 1]), atol=1e-9)
            low, high = sorted((fixes.sigma[b - 1], fixes.sigma[b]))
            assert low - 1e-12 <= result.sigma[k] <= high + 1e-12
