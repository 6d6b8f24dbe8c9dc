"""Driving the path and the odometry noise model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from vorslam.errors import ConfigError
from vorslam.geometry import relative, wrap_angle
from vorslam.sim.motion import (
    MAX_TURN,
    NOISE_PROFILES,
    OdometryNoise,
    noisy_odometry,
    odometry_noise,
    true_poses,
)
from vorslam.sim.simulate import simulate
from vorslam.sim.world import load_world

EPS = 1e-9


def check_motion(poses: np.ndarray, path: np.ndarray, speed: float, max_turn: float = MAX_TURN):
    """Invariants of every trajectory: on the path, <= speed per step, <= max_turn per step,
    and driving forwards (the heading within max_turn of the direction of motion)."""
    step = np.diff(poses, axis=0)
    distance = np.hypot(step[:, 0], step[:, 1])
    turn = np.abs(wrap_angle(step[:, 2]))
    assert np.all(distance <= speed + EPS)
    assert np.all(turn <= max_turn + EPS)
    on_path = shapely.distance(LineString(path), shapely.points(poses[:, :2]))
    assert np.all(on_path < 1e-9)
    moving = distance > 1e-6
    direction = np.arctan2(step[moving, 1], step[moving, 0])
    assert np.all(np.abs(wrap_angle(poses[1:][moving, 2] - direction)) <= max_turn + EPS)


def test_square_loop_one_lap(worlds_dir):
    world = load_world(worlds_dir / "square_room.geojson")
    poses = true_poses(world.path, world.speed, world.closed, world.laps)
    check_motion(poses, world.path, world.speed)
    np.testing.assert_allclose(poses[0], [0.9, 0.9, 0.0])
    np.testing.assert_allclose(poses[-1][:2], world.path[-1], atol=1e-12)
    driven = np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T))
    assert driven == pytest.approx(world.path_length, abs=1e-9)
    # Three 90° corners on the way (the start is already heading along the first side):
    # each is 5 steps of 15° on the spot plus 15° while driving off.
    on_the_spot = np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T) < 1e-12)
    assert on_the_spot == 3 * 5
    full_steps = math.floor(2.2 / 0.18)
    assert len(poses) == 1 + 4 * (full_steps + 1) + 15


def test_steps_override_laps_and_keep_driving(worlds_dir):
    world = load_world(worlds_dir / "square_room.geojson")
    one_lap = true_poses(world.path, world.speed, world.closed, 1)
    poses = true_poses(world.path, world.speed, world.closed, 1, steps=3 * len(one_lap))
    assert len(poses) == 3 * len(one_lap)
    check_motion(poses, world.path, world.speed)
    np.testing.assert_allclose(poses[: len(one_lap)], one_lap)
    driven = np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T))
    assert driven > 2.5 * world.path_length


def test_two_laps_of_a_closed_path_end_at_the_start(worlds_dir):
    world = load_world(worlds_dir / "loop.geojson")
    poses = true_poses(world.path, world.speed, world.closed, world.laps)
    check_motion(poses, world.path, world.speed)
    assert world.laps == 2
    np.testing.assert_allclose(poses[-1][:2], world.path[0], atol=1e-12)
    driven = np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T))
    assert driven == pytest.approx(2 * world.path_length, abs=1e-9)


def test_an_open_path_is_driven_back_and_forth():
    path = np.array([[0.0, 0.0], [1.0, 0.0]])
    poses = true_poses(path, 0.3, closed=False, laps=3)
    check_motion(poses, path, 0.3)
    np.testing.assert_allclose(poses[-1], [1.0, 0.0, 0.0], atol=1e-12)
    # Two U-turns on the spot at the ends: 12 steps of 15° each.
    on_the_spot = np.hypot(*np.diff(poses[:, :2], axis=0).T) < 1e-12
    assert on_the_spot.sum() == 2 * 11
    driven = np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T))
    assert driven == pytest.approx(3.0)


def test_gentle_bends_are_driven_through(worlds_dir):
    bend = math.radians(10.0)
    path = np.array([[0, 0], [1, 0], [1 + math.cos(bend), math.sin(bend)]])
    poses = true_poses(path, 0.18, closed=False, laps=1)
    check_motion(poses, path, 0.18)
    assert np.all(np.hypot(*np.diff(poses[:, :2], axis=0).T)[:-1] > 0.17)


def test_noise_profiles_and_custom_noise():
    assert NOISE_PROFILES["default"].sigmas == pytest.approx([0.01, 0.01, math.radians(1)])
    assert NOISE_PROFILES["paper"].sigmas == pytest.approx([0.01, 0.01, math.radians(4)])
    assert odometry_noise("none").is_zero
    custom = odometry_noise("0.02,0.005,2")
    assert custom.sigmas == pytest.approx([0.02, 0.005, math.radians(2)])
    for bad in ("loud", "1,2", "a,b,c", "-1,0,0", "nan,0,0"):
        with pytest.raises(ConfigError, match="odometry-noise"):
            odometry_noise(bad)


def test_without_noise_odometry_equals_the_truth(worlds_dir):
    world = load_world(worlds_dir / "loop.geojson")
    run = simulate(world, 5, steps=150, noise="none", range_noise=False)
    np.testing.assert_allclose(run.poses_odometry, run.poses_true, rtol=0, atol=1e-9)
    for scan, pose in zip(run.scans, run.poses_odometry, strict=True):
        np.testing.assert_array_equal(scan.odometry, pose)


def test_odometry_increment_errors_have_the_configured_std_in_the_increment_frame(worlds_dir):
    # Unequal sx and sy: noise added in the world frame instead would mix them as the
    # heading turns around the loop, and both stds would come out near their mean.
    world = load_world(worlds_dir / "loop.geojson")
    poses = true_poses(world.path, world.speed, world.closed, 1, steps=4000)
    assert np.ptp(np.unwrap(poses[:, 2])) > 4 * np.pi
    noise = OdometryNoise("test", 0.02, 0.004, math.radians(2.0))
    odometry = noisy_odometry(poses, noise, np.random.default_rng(42))
    truth = relative(poses[:-1], poses[1:])
    measured = relative(odometry[:-1], odometry[1:])
    error = measured - truth
    error[:, 2] = wrap_angle(error[:, 2])
    np.testing.assert_allclose(error.std(axis=0) / noise.sigmas, 1.0, atol=0.10)
    assert abs(np.corrcoef(error[:, 0], error[:, 1])[0, 1]) < 0.1
    np.testing.assert_array_equal(odometry[0], poses[0])


def test_odometry_noise_needs_a_generator():
    poses = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    with pytest.raises(ValueError, match="random generator"):
        noisy_odometry(poses, NOISE_PROFILES["default"], None)


def test_slip_episodes_scale_the_forward_motion() -> None:
    """Profile 'slip': runs of steps whose forward odometry is (1 + s) x the truth, with
    s of the configured spread, about slip_rate episodes per step; the rest as 'paper'."""
    from vorslam.sim.motion import NOISE_PROFILES, slip_factors

    noise = NOISE_PROFILES["slip"]
    factors = slip_factors(200_000, noise, np.random.default_rng(3))
    in_slip = factors != 0
    starts = np.flatnonzero(in_slip[1:] & ~in_slip[:-1]) + 1
    episodes = len(starts)
    expected = 200_000 / (1 / noise.slip_rate + noise.slip_steps)
    assert abs(episodes / expected - 1) < 0.1
    assert abs(in_slip.sum() / episodes / noise.slip_steps - 1) < 0.1
    per_episode = factors[starts]
    assert abs(per_episode.std() / noise.slip_scale - 1) < 0.1
    assert NOISE_PROFILES["slip"].sigmas.tolist() == NOISE_PROFILES["paper"].sigmas.tolist()
