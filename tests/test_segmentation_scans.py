"""Corner extraction on hand-built scans: exact geometry, degenerate input, invariances.

The scans are ray cast here against a few wall segments (no simulator needed), so the
true corners are known analytically.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from segmentation import (
    CONCAVE,
    CONVEX,
    SegmentationConfig,
    extract,
    range_limits,
    range_sigma,
    resolve_model,
)
from segmentation.config import NOISE_MODELS

URG_ANGLES = (np.arange(682) - 341) * (4 * np.pi / 3 / 681)  # 240°, 682 beams
# A laser with practically no noise: the fits are then exact up to rounding.
EXACT = SegmentationConfig(noise_model="urg04lx", urg_sigma_near=1e-6,
                           urg_sigma_fraction=1e-6)


def raycast(walls: list[tuple[tuple[float, float], tuple[float, float]]], angles: np.ndarray,
            pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Ranges (inf = no hit) of beams at ``angles`` from a laser at ``pose`` (world frame)."""
    x, y, theta = pose
    seg = np.asarray(walls, dtype=float)
    dx, dy = np.cos(angles + theta)[:, None], np.sin(angles + theta)[:, None]
    ax, ay = seg[None, :, 0, 0] - x, seg[None, :, 0, 1] - y
    ex, ey = seg[None, :, 1, 0] - seg[None, :, 0, 0], seg[None, :, 1, 1] - seg[None, :, 0, 1]
    den = dx * ey - dy * ex
    with np.errstate(all="ignore"):  # parallel beams: no hit
        t = (ax * ey - ay * ex) / den
        u = (ax * dy - ay * dx) / den
    t = np.where((t > 0) & (u >= 0) & (u <= 1) & (np.abs(den) > 1e-12), t, np.inf)
    return t.min(axis=1)


def polygon(*corners: tuple[float, float]) -> list:
    """The closed chain of wall segments through ``corners``."""
    return [(corners[k], corners[(k + 1) % len(corners)]) for k in range(len(corners))]


def urg_noise(ranges: np.ndarray, rng: np.random.Generator, sensor: str = "urg04lx"
              ) -> np.ndarray:
    """The range noise of the sensor's model (the paper's URG-04LX: 10 mm below 1 m, 1 %
    beyond; SICK: 10 mm) added to exact ranges."""
    if sensor == "sick":
        sigma = np.full(ranges.shape, 0.01)
    else:
        sigma = np.where(ranges < 1.0, 0.01, 0.01 * ranges)
    return ranges + rng.standard_normal(ranges.shape) * np.where(np.isfinite(ranges), sigma, 0)


def scan(ranges: np.ndarray, angles: np.ndarray = URG_ANGLES, **extra) -> SimpleNamespace:
    """A scan-like object (what the readers give) with URG-04LX limits."""
    valid = np.isfinite(ranges) & (ranges < 4.0)
    return SimpleNamespace(angles=angles, ranges=np.where(valid, ranges, 0.0), valid=valid,
                           sensor="urg04lx", max_range=4.0, min_range=0.02, **extra)


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


# A room (0.3 m pillar in it) seen from the origin: true corners, their bisector and angle.
ROOM = polygon((-2.0, -1.5), (2.5, -1.5), (2.5, 1.8), (-2.0, 1.8))
PILLAR = polygon((0.8, 0.3), (1.3, 0.3), (1.3, 0.8), (0.8, 0.8))
ROOM_TRUTH = {  # vertex: (phi, kind)
    (2.5, -1.5): (math.radians(135.0), CONCAVE),
    (0.8, 0.3): (math.radians(-135.0), CONVEX),
}


# ------------------------------------------------------------------------ exact geometry


def test_room_and_pillar_corners_are_exact_without_noise() -> None:
    found = extract(scan(raycast(ROOM + PILLAR, URG_ANGLES)), EXACT).corners
    assert len(found) == len(ROOM_TRUTH)
    for (vertex, (phi, kind)) in ROOM_TRUTH.items():
        k = int(np.argmin(np.hypot(*(found.xy - vertex).T)))
        np.testing.assert_allclose(found.xy[k], vertex, atol=1e-6)
        assert angle_error(found.phi[k], phi) < 1e-6
        assert found.kind[k] == kind
        expected_angle = np.pi / 2 if kind == CONCAVE else 3 * np.pi / 2
        assert found.angle[k] == pytest.approx(expected_angle, abs=1e-6)
        assert np.all(np.linalg.eigvalsh(found.cov[k]) > 0)
    # the far corner (2.5, 1.8) is hidden behind the pillar and the others are behind
    # the laser: neither is reported


@pytest.mark.parametrize("opening_deg", [50.0, 70.0, 90.0, 120.0, 130.0])
def test_opening_angle_bisector_and_kind_of_a_wedge(opening_deg: float) -> None:
    """Two walls meeting at the vertex (2, 0) with the given opening, seen from inside."""
    half = math.radians(opening_deg) / 2
    vertex = np.array([2.0, 0.0])
    # the walls leave the vertex at pi -+ half (the free space is towards the origin)
    ends = [vertex + 3.0 * np.array([math.cos(math.pi + s * half), math.sin(math.pi + s * half)])
            for s in (-1, 1)]
    walls = [(tuple(vertex), tuple(ends[0])), (tuple(vertex), tuple(ends[1]))]
    found = extract(scan(raycast(walls, URG_ANGLES)), EXACT).corners
    assert len(found) == 1
    np.testing.assert_allclose(found.xy[0], vertex, atol=1e-6)
    assert found.kind[0] == CONCAVE
    assert found.angle[0] == pytest.approx(math.radians(opening_deg), abs=1e-6)
    assert angle_error(found.phi[0], math.pi) < 1e-6


def test_convex_edge_of_a_box() -> None:
    box = polygon((1.5, -0.5), (2.5, -0.5), (2.5, 0.5), (1.5, 0.5))
    # seen from (0, 1.2): the faces x = 1.5 and y = 0.5 meet at the convex vertex (1.5, 0.5)
    ranges = raycast(box, URG_ANGLES, pose=(0.0, 1.2, 0.0))
    found = extract(scan(ranges), EXACT).corners
    assert len(found) == 1
    np.testing.assert_allclose(found.xy[0], (1.5, 0.5 - 1.2), atol=1e-6)
    assert found.kind[0] == CONVEX
    assert found.angle[0] == pytest.approx(1.5 * np.pi, abs=1e-6)
    assert angle_error(found.phi[0], math.radians(135.0)) < 1e-6


def test_opening_outside_the_band_is_not_a_corner() -> None:
    """A 160° bend (a 20° turn) is no corner by default; widening the band admits it."""
    walls = [((2.0, -3.0), (2.0, 0.0)), ((2.0, 0.0), (2.0 - 3.0 * math.sin(math.radians(20)),
                                                   3.0 * math.cos(math.radians(20))))]
    ranges = raycast(walls, URG_ANGLES)
    assert len(extract(scan(ranges), EXACT).corners) == 0
    wide = SegmentationConfig(noise_model="urg04lx", urg_sigma_near=1e-6,
                              urg_sigma_fraction=1e-6, corner_max_angle=math.radians(170))
    found = extract(scan(ranges), wide).corners
    assert len(found) == 1
    assert found.angle[0] == pytest.approx(math.radians(160.0), abs=1e-6)


def test_no_corner_across_a_range_jump() -> None:
    """Two walls whose lines meet at (2, 1) but with a doorway there: the beams through
    the doorway hit a far wall, so the walls are in different clusters."""
    walls = [((2.0, -1.0), (2.0, 0.6)), ((1.6, 1.0), (-1.0, 1.0)), ((3.5, -3.0), (3.5, 3.0))]
    found = extract(scan(raycast(walls, URG_ANGLES)), EXACT)
    assert len(found.segments) >= 2
    assert len(found.corners) == 0


def test_occluding_edge_is_not_a_corner() -> None:
    """A board in front of a wall: its ends are occlusion edges, not corners."""
    walls = [((1.0, -0.4), (1.0, 0.4)), ((3.0, -3.0), (3.0, 3.0))]
    found = extract(scan(raycast(walls, URG_ANGLES)), EXACT)
    assert len(found.segments) >= 2
    assert len(found.corners) == 0


# ------------------------------------------------------------------------ noisy geometry


def test_noisy_corner_is_unbiased_and_its_covariance_fits() -> None:
    """Monte Carlo on the room corner and the pillar edge (0.5 m faces seen obliquely,
    the case where points near the vertex may belong to either wall)."""
    exact = raycast(ROOM + PILLAR, URG_ANGLES)
    rng = np.random.default_rng(3)
    errors: dict[tuple, list] = {v: [] for v in ROOM_TRUTH}
    nees = []
    runs = 300
    for _ in range(runs):
        found = extract(scan(urg_noise(exact, rng))).corners
        for vertex, (phi, _kind) in ROOM_TRUTH.items():
            k = np.flatnonzero(np.hypot(*(found.xy - vertex).T) < 0.15)
            assert k.size <= 1
            if not k.size:
                continue
            e = np.r_[found.xy[k[0]] - vertex, np.angle(np.exp(1j * (found.phi[k[0]] - phi)))]
            errors[vertex].append(e / np.sqrt(np.diag(found.cov[k[0]])))
            nees.append(e @ np.linalg.solve(found.cov[k[0]], e))
    for vertex, z in errors.items():
        assert len(z) >= 0.95 * runs, (vertex, len(z))
        z = np.array(z)
        # no component biased by more than a fifth of its std (the naive fit with the
        # split point in both walls was biased by up to 0.7 std, see the module notes)
        assert np.all(np.abs(z.mean(axis=0)) < 0.2), (vertex, z.mean(axis=0))
    from scipy.stats import chi2

    low, high = chi2.ppf([0.005, 0.995], 3 * len(nees)) / len(nees)
    assert low < np.mean(nees) < high


def test_straight_wall_has_one_segment_and_no_corner() -> None:
    rng = np.random.default_rng(5)
    exact = raycast([((1.5, -4.0), (1.5, 4.0))], URG_ANGLES)
    for _ in range(20):
        found = extract(scan(urg_noise(exact, rng)))
        assert len(found.corners) == 0
        assert len(found.segments) == 1
        assert found.segments.rho[0] == pytest.approx(1.5, abs=0.01)
        assert angle_error(found.segments.alpha[0], 0.0) < 0.01


# ---------------------------------------------------------------------- inputs and models


def test_inputs_scan_object_tuple_and_points_agree() -> None:
    rng = np.random.default_rng(8)
    ranges = urg_noise(raycast(ROOM + PILLAR, URG_ANGLES), rng)
    valid = np.isfinite(ranges) & (ranges < 4.0)
    from_scan = extract(scan(ranges)).corners
    from_tuple = extract((URG_ANGLES, np.where(valid, ranges, 0.0), valid)).corners
    points = np.column_stack((ranges * np.cos(URG_ANGLES), ranges * np.sin(URG_ANGLES)))[valid]
    from_points = extract(points).corners
    for other in (from_tuple, from_points):
        np.testing.assert_allclose(other.features, from_scan.features, atol=1e-9)
        np.testing.assert_allclose(other.cov, from_scan.cov, rtol=1e-7, atol=1e-15)


def test_noise_models() -> None:
    config = SegmentationConfig()
    r = np.array([0.5, 0.99, 1.0, 2.5, 4.0])
    np.testing.assert_allclose(range_sigma(r, config, "urg04lx"),
                               [0.01, 0.01, 0.01, 0.025, 0.04])
    np.testing.assert_allclose(range_sigma(r, config, "sick"), 0.01)
    assert resolve_model(config, "sick") == "sick"
    assert resolve_model(config, None) == "urg04lx"
    assert resolve_model(SegmentationConfig(noise_model="sick"), "urg04lx") == "sick"
    assert range_limits(config, "urg04lx") == (0.02, 4.0)
    assert range_limits(config, "sick")[1] >= 50.0
    with pytest.raises(ValueError, match="unknown laser sensor"):
        resolve_model(config, "velodyne")


def test_ranges_outside_the_model_limits_are_not_points() -> None:
    angles = np.linspace(-1.0, 1.0, 9)
    ranges = np.array([0.01, 0.5, 3.9, 4.0, 4.5, np.nan, np.inf, 0.0, 1.0])
    found = extract((angles, ranges), SegmentationConfig(max_range_margin=0.0))
    np.testing.assert_array_equal(found.beams, [1, 2, 3, 8])
    assert found.skipped == 5
    # the SICK model reads far ranges, and the scan's own maximum still applies
    sick = extract(SimpleNamespace(angles=angles, ranges=ranges, valid=np.ones(9, bool),
                                   sensor="sick", max_range=4.2),
                   SegmentationConfig(max_range_margin=0.0))
    np.testing.assert_array_equal(sick.beams, [1, 2, 3, 8])
    assert extract((angles, ranges), SegmentationConfig(noise_model="sick")).beams.tolist() == \
        [1, 2, 3, 4, 8]


def test_returns_near_the_maximum_range_are_censored() -> None:
    angles = np.linspace(-1.0, 1.0, 5)
    ranges = np.array([3.0, 3.87, 3.89, 3.95, 2.0])
    # with sigma = 1 % of r, r + 3 sigma < 4 m means r < 4 / 1.03 = 3.883 m
    np.testing.assert_array_equal(extract((angles, ranges)).beams, [0, 1, 4])
    no_margin = SegmentationConfig(max_range_margin=0.0)
    np.testing.assert_array_equal(extract((angles, ranges), no_margin).beams, [0, 1, 2, 3, 4])


def test_chi2_quantile_of_the_line_test() -> None:
    from scipy.special import ndtri
    from scipy.stats import chi2

    from segmentation.lines import chi2_quantile

    dof = np.arange(1, 1001)
    for probability, tolerance in ((0.99, 0.01), (0.999, 0.02)):
        approx = chi2_quantile(dof, float(ndtri(probability)))
        exact = chi2.ppf(probability, dof)
        np.testing.assert_allclose(approx[2:], exact[2:], rtol=tolerance)
        np.testing.assert_allclose(approx[:2], exact[:2], rtol=0.031)


def test_config_validation_names_the_key() -> None:
    with pytest.raises(ValueError, match="segmentation.split_sigmas"):
        SegmentationConfig(split_sigmas=-1.0)
    with pytest.raises(ValueError, match="segmentation.noise_model"):
        SegmentationConfig(noise_model="lidar")
    with pytest.raises(ValueError, match="corner_min_angle"):
        SegmentationConfig(corner_min_angle=2.0, corner_max_angle=1.0)
    fields = dataclasses.fields(SegmentationConfig)
    assert set(SegmentationConfig.PAPER) <= {f.name for f in fields}
    for field in fields:
        assert field.metadata["doc"] and "unit" in field.metadata
    assert set(NOISE_MODELS) == {"auto", "urg04lx", "sick"}


# -------------------------------------------------------------------- property tests

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
odd_values = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -1.0, 4.0, 81.91, 1e300])


def _invariants(found, num_beams: int) -> None:
    assert len(found.points) + found.skipped == num_beams
    corners, segments = found.corners, found.segments
    assert corners.xy.shape == (len(corners), 2) and corners.cov.shape == (len(corners), 3, 3)
    for cov in corners.cov:
        np.testing.assert_allclose(cov, cov.T, atol=0)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.all((corners.phi > -np.pi) & (corners.phi <= np.pi))
    assert np.all((corners.angle > 0) & (corners.angle < 2 * np.pi))
    assert np.all((corners.angle < np.pi) == (corners.kind == CONCAVE))
    assert np.all(segments.fit_range[:, 0] < segments.fit_range[:, 1])
    assert np.all((segments.fit_range >= 0) & (segments.fit_range <= len(found.points)))
    assert np.all((corners.segments >= 0) & (corners.segments < max(len(segments), 1)))
    for cov in segments.cov:
        assert np.all(np.linalg.eigvalsh(cov) > 0)


@SETTINGS
@given(ranges=st.lists(st.one_of(st.floats(0.0, 6.0), odd_values), min_size=0, max_size=700),
       sensor=st.sampled_from(["urg04lx", "sick"]))
def test_arbitrary_ranges_never_crash(ranges: list[float], sensor: str) -> None:
    ranges_array = np.array(ranges, dtype=float)
    angles = np.linspace(-2.0, 2.0, len(ranges_array))
    found = extract(SimpleNamespace(angles=angles, ranges=ranges_array,
                                    valid=np.ones(len(ranges_array), bool), sensor=sensor))
    _invariants(found, len(ranges_array))


def test_empty_and_tiny_scans() -> None:
    for n in (0, 1, 2):
        found = extract((np.linspace(0.0, 0.01, n), np.full(n, 1.0)))
        assert len(found.segments) == 0 and len(found.corners) == 0
        _invariants(found, n)
    assert len(extract(np.zeros((0, 2))).corners) == 0


@SETTINGS
@given(distance=st.floats(0.3, 3.5), direction=st.floats(-np.pi, np.pi),
       seed=st.integers(0, 2**32 - 1), dropout=st.floats(0.0, 0.3), sensor=st.sampled_from(
           ["urg04lx", "sick"]))
def test_straight_wall_with_bad_beams_has_no_corner(distance: float, direction: float,
                                                     seed: int, dropout: float,
                                                     sensor: str) -> None:
    rng = np.random.default_rng(seed)
    normal = np.array([math.cos(direction), math.sin(direction)])
    foot = distance * normal
    along = np.array([-normal[1], normal[0]])
    wall = [tuple(foot - 20 * along), tuple(foot + 20 * along)]
    ranges = urg_noise(raycast([wall], URG_ANGLES), rng, sensor)
    bad = rng.random(len(ranges)) < dropout
    ranges[bad] = rng.choice([np.nan, np.inf, 0.0, 4.0, -2.0], size=int(bad.sum()))
    found = extract(SimpleNamespace(angles=URG_ANGLES, ranges=ranges,
                                    valid=np.ones(len(ranges), bool), sensor=sensor))
    _invariants(found, len(ranges))
    assert len(found.corners) == 0


@SETTINGS
@given(width=st.floats(2.0, 5.0), depth=st.floats(2.0, 5.0), fx=st.floats(0.2, 0.8),
       fy=st.floats(0.2, 0.8), heading=st.floats(-np.pi, np.pi),
       laser=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-np.pi, np.pi)),
       seed=st.integers(0, 2**32 - 1))
def test_laser_pose_moves_the_corners(width: float, depth: float, fx: float, fy: float,
                                      heading: float, laser: tuple, seed: int) -> None:
    """The same ranges with a laser pose give the corners of the identity pose moved by it,
    with covariances rotated; kind and angle do not change."""
    room = polygon((0, 0), (width, 0), (width, depth), (0, depth))
    ranges = urg_noise(raycast(room, URG_ANGLES, (fx * width, fy * depth, heading)),
                       np.random.default_rng(seed))
    base = extract(scan(ranges))
    moved = extract(scan(ranges), laser_pose=np.array(laser))
    assert len(moved.corners) == len(base.corners)
    x, y, theta = laser
    c, s = math.cos(theta), math.sin(theta)
    rotation = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(moved.corners.xy, base.corners.xy @ rotation.T + [x, y],
                               atol=1e-9)
    assert np.all(angle_error(moved.corners.phi, base.corners.phi + theta) < 1e-9)
    block = np.eye(3)
    block[:2, :2] = rotation
    np.testing.assert_allclose(moved.corners.cov, block @ base.corners.cov @ block.T,
                               rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(moved.corners.kind, base.corners.kind)
    np.testing.assert_allclose(moved.corners.angle, base.corners.angle)
    np.testing.assert_allclose(moved.points, base.points @ rotation.T + [x, y], atol=1e-9)
    # segment lines move with the frame too: their end points lie on them
    seg = moved.segments
    for ends in (seg.start, seg.end):
        offset = ends[:, 0] * np.cos(seg.alpha) + ends[:, 1] * np.sin(seg.alpha) - seg.rho
        np.testing.assert_allclose(offset, 0.0, atol=1e-9)
