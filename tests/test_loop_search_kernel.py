"""The compiled correlative search against its array-code reference: bit-identical peaks,
scores and node counts on random targets, sources and windows (seeded), with and without
clipped lookups; numpy's pairwise summation order reproduced exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vorslam.geometry import inverse_transform_points
from vorslam.loops._search_kernel import pairwise_sum
from vorslam.loops.search import (
    LikelihoodField,
    SearchWindow,
    correlative_search,
    correlative_search_reference,
)


@pytest.mark.parametrize("n", [1, 7, 8, 9, 31, 127, 128, 129, 150, 257, 1000])
def test_pairwise_sum_is_numpys_row_sum(n: int) -> None:
    rng = np.random.default_rng(n)
    rows = rng.random((20, n)) * rng.exponential(1.0, (20, n))
    expected = rows.sum(axis=1)
    got = np.array([pairwise_sum(row, 0, n) for row in rows])
    np.testing.assert_array_equal(got, expected)


def random_case(rng: np.random.Generator) -> tuple[np.ndarray, LikelihoodField, SearchWindow,
                                                   dict]:
    """A cluttered room of walls and blobs, a noisy partial view of it from a random pose,
    and a window around a perturbed guess."""
    walls = []
    for _ in range(rng.integers(3, 8)):
        start = rng.uniform(-5.0, 5.0, 2)
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        t = np.linspace(0.0, rng.uniform(1.0, 6.0), 120)[:, None]
        walls.append(start + t * direction)
    walls.append(rng.uniform(-5.0, 5.0, (rng.integers(10, 80), 2)))
    target = np.vstack(walls)
    true_pose = np.array([*rng.uniform(-1.0, 1.0, 2), rng.uniform(-0.5, 0.5)])
    source = inverse_transform_points(true_pose, target)
    source = source[rng.random(len(source)) < 0.6][: rng.integers(40, 200)]
    source = source + rng.normal(0.0, 0.02, source.shape)
    guess = true_pose + np.array([*rng.normal(0.0, 0.3, 2), rng.normal(0.0, 0.05)])
    half = np.array([rng.uniform(0.2, 1.5), rng.uniform(0.2, 1.5),
                     math.radians(rng.uniform(0.0, 10.0))])
    window = SearchWindow(guess, half)
    levels = int(rng.integers(1, 4))
    if rng.random() < 0.5:  # the closer's way: a field grown over the region searched
        region = (source.min(axis=0) + guess[:2] - 8.0, source.max(axis=0) + guess[:2] + 8.0)
        field = LikelihoodField(target, 0.05, 0.07, 4, levels, region=region)
    else:  # tight to the target: lookups must be clipped
        field = LikelihoodField(target, 0.05, 0.07, int(rng.integers(2, 5)), levels)
    kwargs = dict(exclusion_xy=float(rng.uniform(0.2, 0.8)),
                  exclusion_theta=math.radians(float(rng.uniform(3.0, 15.0))),
                  ratio_of_interest=float(rng.uniform(0.2, 0.9)),
                  min_score=float(rng.choice([0.0, 0.1, 0.3, 0.6])),
                  max_peaks=int(rng.integers(1, 5)), batch=int(rng.choice([1, 7, 32])))
    return source, field, window, kwargs


@pytest.mark.parametrize("seed", range(12))
def test_compiled_search_equals_the_reference(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    source, field, window, kwargs = random_case(rng)
    step = math.radians(float(rng.choice([0.5, 1.0, 2.0])))
    expected = correlative_search_reference(source, field, window, step, **kwargs)
    got = correlative_search(source, field, window, step, **kwargs)
    np.testing.assert_array_equal(got.scores, expected.scores)
    np.testing.assert_array_equal(got.poses, expected.poses)
    assert got.nodes == expected.nodes and got.headings == expected.headings


def test_compiled_search_finds_several_peaks_like_the_reference() -> None:
    """A periodic corridor: competitors exist, so the exclusion test is exercised."""
    wall = np.column_stack([np.linspace(-10.0, 10.0, 800), np.zeros(800)])
    pilasters = [np.column_stack([np.full(20, x), np.linspace(0.0, 0.4, 20)])
                 for x in np.arange(-9.6, 10.0, 2.4)]
    target = np.vstack([wall] + pilasters)
    visible = target[np.abs(target[:, 0]) < 4.0][::3]
    field = LikelihoodField(target, 0.05, 0.07, 4, 3)
    window = SearchWindow(np.array([0.1, 0.0, 0.0]), np.array([3.0, 0.3, 0.05]))
    expected = correlative_search_reference(visible, field, window, math.radians(1.0),
                                            ratio_of_interest=0.5, max_peaks=4)
    got = correlative_search(visible, field, window, math.radians(1.0),
                             ratio_of_interest=0.5, max_peaks=4)
    assert len(expected.scores) >= 3
    np.testing.assert_array_equal(got.scores, expected.scores)
    np.testing.assert_array_equal(got.poses, expected.poses)
    assert got.nodes == expected.nodes
