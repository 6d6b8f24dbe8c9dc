"""The simulated URG-04LX: ray casting against analytic ranges, the noise model, the limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vorslam.sim.laser import LaserModel, cast_rays, near_edges, scan_ranges
from vorslam.sim.simulate import simulate
from vorslam.sim.world import load_world, world_from_geojson

ROOM = 4.0  # the square room's inner walls are x = 0, x = 4, y = 0, y = 4
PILLAR = (1.8, 1.8, 2.2, 2.2)

POSES = [  # laser poses (x, y, theta) inside the square room, clear of the pillar
    (0.9, 1.3, 0.4), (3.1, 3.1, -2.5), (0.5, 3.5, 1.0), (2.0, 0.7, np.pi / 2), (3.3, 2.0, np.pi),
]


def analytic_room_ranges(x: float, y: float, directions: np.ndarray) -> np.ndarray:
    """Distance along each direction to the four walls of the 4 m x 4 m room."""
    c, s = np.cos(directions), np.sin(directions)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (ROOM - x) / c, np.where(c < 0, -x / c, np.inf))
        ty = np.where(s > 0, (ROOM - y) / s, np.where(s < 0, -y / s, np.inf))
    return np.minimum(tx, ty)


def analytic_box_ranges(x: float, y: float, directions: np.ndarray, box) -> np.ndarray:
    """Slab-method distance to an axis-aligned box from outside it (inf if missed)."""
    x0, y0, x1, y1 = box
    c, s = np.cos(directions), np.sin(directions)
    with np.errstate(divide="ignore", invalid="ignore"):
        ax, bx = (x0 - x) / c, (x1 - x) / c
        ay, by = (y0 - y) / s, (y1 - y) / s
    near = np.maximum(np.minimum(ax, bx), np.minimum(ay, by))
    far = np.minimum(np.maximum(ax, bx), np.maximum(ay, by))
    return np.where((near <= far) & (near > 0), near, np.inf)


def room_only_world():
    shell = {"type": "Polygon", "coordinates": [
        [[-0.2, -0.2], [4.2, -0.2], [4.2, 4.2], [-0.2, 4.2], [-0.2, -0.2]],
        [[0, 0], [0, 4], [4, 4], [4, 0], [0, 0]]]}
    return world_from_geojson({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"role": "wall"}, "geometry": shell},
        {"type": "Feature", "properties": {"role": "path"},
         "geometry": {"type": "LineString", "coordinates": [[1, 1], [3, 1]]}}]})


def test_beam_layout_is_the_urg04lx():
    model = LaserModel()
    angles = model.angles
    assert len(angles) == 683
    assert angles[0] == pytest.approx(-341 * math.pi / 512, abs=1e-15)
    assert angles[341] == 0.0
    np.testing.assert_allclose(np.diff(angles), math.pi / 512, atol=1e-15)
    assert math.degrees(model.fov) == pytest.approx(239.765625)


@pytest.mark.parametrize("pose", POSES)
def test_ray_casting_matches_analytic_ranges_in_an_empty_room(pose):
    world = room_only_world()
    directions = pose[2] + LaserModel().angles
    expected = analytic_room_ranges(pose[0], pose[1], directions)
    ranges = cast_rays(world.edges, np.array(pose[:2]), directions)
    np.testing.assert_allclose(ranges, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("pose", POSES)
def test_ray_casting_matches_analytic_ranges_with_the_pillar(worlds_dir, pose):
    world = load_world(worlds_dir / "square_room.geojson")
    directions = pose[2] + LaserModel().angles
    expected = np.minimum(analytic_room_ranges(pose[0], pose[1], directions),
                          analytic_box_ranges(pose[0], pose[1], directions, PILLAR))
    assert np.isfinite(analytic_box_ranges(pose[0], pose[1], directions, PILLAR)).any()
    ranges = cast_rays(world.edges, np.array(pose[:2]), directions)
    np.testing.assert_allclose(ranges, expected, rtol=0, atol=1e-9)


def test_noise_free_scans_equal_analytic_ranges_within_the_sensor_limits(worlds_dir):
    world = load_world(worlds_dir / "square_room.geojson")
    run = simulate(world, None, steps=12, noise="none", range_noise=False, quantise=False)
    for pose, scan in zip(run.poses_true, run.scans, strict=True):
        directions = pose[2] + scan.angles
        expected = np.minimum(analytic_room_ranges(pose[0], pose[1], directions),
                              analytic_box_ranges(pose[0], pose[1], directions, PILLAR))
        inside = (expected >= 0.02) & (expected < 4.0)
        np.testing.assert_array_equal(scan.valid, inside)
        np.testing.assert_allclose(scan.ranges[inside], expected[inside], rtol=0, atol=1e-9)
        assert np.all(scan.ranges[~inside] == 0.0)


def test_pruning_edges_changes_no_range_the_sensor_can_report(worlds_dir):
    world = load_world(worlds_dir / "arched_corridor.geojson")
    model = LaserModel()
    for pose in ([5.0, -0.35, 0.3], [29.6, 0.35, 2.0], [50.0, -0.35, -1.5]):
        pruned = scan_ranges(world.edges, np.array(pose), model)
        full = cast_rays(world.edges, np.array(pose[:2]), pose[2] + model.angles)
        reportable = full < model.max_range * 1.1
        np.testing.assert_array_equal(pruned[reportable], full[reportable])
        assert len(near_edges(world.edges, np.array(pose[:2]), 4.5)) < len(world.edges) / 4


def test_near_edges_keeps_exactly_the_edges_within_the_radius():
    rng = np.random.default_rng(3)
    edges = rng.uniform(-10, 10, size=(400, 2, 2))
    point = np.array([0.5, -0.5])
    kept = near_edges(edges, point, 4.0)
    # Reference: dense sampling of every edge.
    s = np.linspace(0, 1, 2001)[None, :, None]
    samples = edges[:, :1, :] + s * (edges[:, 1:, :] - edges[:, :1, :])
    distance = np.min(np.hypot(*(samples - point).transpose(2, 0, 1)), axis=1)
    clear = np.abs(distance - 4.0) > 0.02  # away from the sampling resolution
    expected = {tuple(e.ravel()) for e, d, c in zip(edges, distance, clear, strict=True)
                if c and d <= 4.0}
    got = {tuple(e.ravel()) for e in kept}
    assert expected <= got
    assert not ({tuple(e.ravel()) for e, d, c in zip(edges, distance, clear, strict=True)
                 if c and d > 4.0} & got)


@pytest.mark.parametrize("true_range, sigma", [(0.3, 0.010), (0.8, 0.010), (1.5, 0.015),
                                               (3.5, 0.035)])
def test_range_noise_has_the_model_standard_deviation(true_range, sigma):
    model = LaserModel()
    rng = np.random.default_rng(11)
    count = 20000
    ranges, valid = model.measure(np.full(count, true_range), rng, quantise=True)
    assert valid.all()
    error = ranges - true_range
    assert abs(error.std() / sigma - 1.0) < 0.10
    assert abs(error.mean()) < 4 * sigma / math.sqrt(count)


def test_ranges_are_quantised_to_millimetres():
    model = LaserModel()
    ranges, valid = model.measure(np.linspace(0.1, 3.9, 1000), np.random.default_rng(1))
    # Each range is the double nearest to a whole number of millimetres, so it prints short.
    millimetres = np.round(ranges[valid] * 1000.0)
    np.testing.assert_array_equal(ranges[valid], millimetres / 1000.0)
    assert all(len(repr(float(r))) <= 5 for r in ranges[valid])  # "3.141", not 3.14100000002


def test_out_of_range_and_missed_beams_are_no_return():
    model = LaserModel()
    true = np.array([np.inf, 0.01, 0.0199, 0.02, 1.0, 3.999, 4.0, 4.5])
    ranges, valid = model.measure(true, None, quantise=False)
    np.testing.assert_array_equal(valid, [False, False, False, True, True, True, False, False])
    np.testing.assert_array_equal(ranges[~valid], 0.0)
    np.testing.assert_array_equal(ranges[valid], true[valid])


def test_laser_model_rejects_bad_parameters():
    from vorslam.errors import ConfigError

    with pytest.raises(ConfigError, match="laser.num_beams"):
        LaserModel(num_beams=1)
    with pytest.raises(ValueError, match="max_range"):
        LaserModel(min_range=5.0)


def test_laser_pose_on_the_robot_moves_the_origin_of_the_rays(worlds_dir):
    world = load_world(worlds_dir / "square_room.geojson")
    offset = (0.2, 0.05, 0.1)
    run = simulate(world, None, steps=3, noise="none", range_noise=False, quantise=False,
                   laser_pose=offset)
    pose = run.poses_true[1]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    x = pose[0] + c * offset[0] - s * offset[1]
    y = pose[1] + s * offset[0] + c * offset[1]
    directions = pose[2] + offset[2] + run.scans[1].angles
    expected = np.minimum(analytic_room_ranges(x, y, directions),
                          analytic_box_ranges(x, y, directions, PILLAR))
    valid = run.scans[1].valid
    np.testing.assert_allclose(run.scans[1].ranges[valid], expected[valid], atol=1e-9)
    np.testing.assert_allclose(run.scans[1].laser_pose, offset)
