"""Environment visibility (VS / VB, paper eqs. 18-21) against analytic results."""

from __future__ import annotations

import numpy as np
import pytest

from vorslam.association.shape import (
    _fill_gaps,
    bin_centres,
    compare_profiles,
    front_half_plane,
    observation_span,
    visibility_profile,
)

B = 1024
WIDTH = 2 * np.pi / B


def arc(radius: float, start: float, stop: float, n: int = 4000) -> np.ndarray:
    theta = np.linspace(start, stop, n)
    return np.column_stack((radius * np.cos(theta), radius * np.sin(theta)))


def wall(x: float, y0: float, y1: float, spacing: float) -> np.ndarray:
    y = np.arange(y0, y1 + 1e-9, spacing)
    return np.column_stack((np.full(len(y), x), y))


def test_identical_sets_score_zero() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-3, 3, size=(500, 2))
    a = visibility_profile(points)
    v = compare_profiles(a, visibility_profile(points.copy()))
    assert v.vs == 0.0 and v.vb == 0.0 and v.both > 0


@pytest.mark.parametrize(("r1", "r2", "start", "stop"),
                         [(1.0, 1.5, -1.0, 1.0), (2.0, 0.8, 0.5, 2.5), (3.0, 3.2, -3.0, 3.0)])
def test_vs_is_the_area_between_two_concentric_arcs(r1, r2, start, stop) -> None:
    a = visibility_profile(arc(r1, start, stop))
    b = visibility_profile(arc(r2, start, stop))
    v = compare_profiles(a, b)
    expected = 0.5 * abs(r1**2 - r2**2) * (stop - start)
    # The arcs' ends fall inside bins: at most one bin of disagreement at each end.
    assert v.vs == pytest.approx(expected, abs=0.5 * abs(r1**2 - r2**2) * 2 * WIDTH)
    assert v.vb <= 2 * WIDTH


def test_vb_is_the_angle_of_a_missing_piece() -> None:
    full = arc(2.0, -1.5, 1.5)
    theta = np.arctan2(full[:, 1], full[:, 0])
    missing = (theta > 0.2) & (theta < 0.9)  # a 0.7 rad piece the map does not have
    map_side = visibility_profile(full[~missing], gap=0.0)
    observation = visibility_profile(full, gap=0.0)
    v = compare_profiles(map_side, observation)
    assert v.vb == pytest.approx(0.7, abs=2 * WIDTH)
    assert v.vs == pytest.approx(0.0, abs=1e-12)
    # Outside the observation's span nothing counts: the map may see more.
    wider_map = visibility_profile(arc(2.0, -3.0, 3.0), gap=0.0)
    assert compare_profiles(wider_map, observation).vb == pytest.approx(0.0, abs=2 * WIDTH)


def test_gap_filling_bridges_a_sparse_wall_but_not_a_door() -> None:
    sparse = wall(2.0, -1.0, 1.0, spacing=0.15)  # a wall seen with 15 cm between returns
    profile = visibility_profile(sparse, gap=0.4)
    centres = bin_centres(B)
    inside = np.abs(centres) < np.arctan2(0.95, 2.0)
    assert profile.covered[inside].all(), "a sparse wall is one contour"
    unfilled = visibility_profile(sparse, gap=0.0)
    assert not unfilled.covered[inside].all()
    # The filled ranges lie on the wall: r = 2 / cos(theta).
    filled = profile.ranges[inside]
    assert np.allclose(filled, 2.0 / np.cos(centres[inside]), atol=0.02)
    # A 0.9 m door between two wall pieces stays open.
    door = np.vstack((wall(2.0, -1.0, -0.45, 0.02), wall(2.0, 0.45, 1.0, 0.02)))
    with_door = visibility_profile(door, gap=0.4)
    opening = np.abs(np.tan(centres) * 2.0) < 0.4
    assert not with_door.covered[opening & (np.abs(centres) < 0.5)].any()


def test_points_near_the_corner_are_ignored() -> None:
    near = arc(0.1, -1, 1)
    assert not visibility_profile(near, r_min=0.15).covered.any()
    assert visibility_profile(near, r_min=0.05).covered.any()


def test_observation_span_wraps_around_pi() -> None:
    points = arc(2.0, 2.5, 2 * np.pi - 2.5)  # behind the frame: crosses ±π
    profile = visibility_profile(points, gap=0.0)
    span = observation_span(profile)
    assert span.sum() == pytest.approx((2 * np.pi - 5.0) / WIDTH, abs=3)
    assert span[0] and span[-1] and not span[B // 2]


def test_front_half_plane() -> None:
    mask = front_half_plane(B)
    assert mask.sum() == B // 2 and mask[B // 2] and not mask[0]


def _fill_gaps_reference(ranges: np.ndarray, gap: float) -> np.ndarray:
    """Run by run in plain Python: an empty run between two covered bins whose points are
    closer than ``gap`` is filled by linear interpolation over the bins (circularly)."""
    bins = len(ranges)
    covered = [i for i in range(bins) if np.isfinite(ranges[i])]
    out = ranges.copy()
    if len(covered) < 2 or len(covered) == bins:
        return out
    for n, left in enumerate(covered):
        right = covered[(n + 1) % len(covered)]
        span = (right - left) % bins
        if span <= 1:
            continue
        a, b = ranges[left], ranges[right]
        chord2 = a * a + b * b - 2.0 * a * b * np.cos(span * 2.0 * np.pi / bins)
        if chord2 < gap * gap:
            for step in range(1, span):
                out[(left + step) % bins] = a + step / span * (b - a)
    return out


@pytest.mark.parametrize("seed", range(6))
def test_gap_filling_matches_a_run_by_run_reference(seed: int) -> None:
    """Random profiles (smooth walls with holes of every size, some wrapping around ±π):
    the vectorised filling equals the run-by-run reference, and it did fill some runs."""
    rng = np.random.default_rng(seed)
    bins = int(rng.choice([64, 360, 1024]))
    ranges = 2.0 + 0.5 * np.sin(np.linspace(0.0, rng.uniform(1.0, 12.0), bins))
    holes = rng.random(bins) < rng.uniform(0.2, 0.8)
    ranges[holes] = np.inf
    ranges[rng.integers(bins):][: rng.integers(1, bins // 4)] = np.inf  # a wide opening
    got = _fill_gaps(ranges, 0.4)
    np.testing.assert_allclose(got, _fill_gaps_reference(ranges, 0.4), rtol=0, atol=1e-12)
    assert np.isfinite(got).sum() > np.isfinite(ranges).sum()
