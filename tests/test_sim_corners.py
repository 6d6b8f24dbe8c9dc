"""True corners: hand-made worlds with known corners, and invariants on the shipped worlds."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from scipy.spatial import cKDTree

from vorslam.geometry import compose, transform_points, wrap_angle
from vorslam.sim.corners import MIN_TURN, ring_corners, simplify_ring, true_corners
from vorslam.sim.simulate import simulate
from vorslam.sim.world import is_free, load_world, world_from_geojson
from vorslam.sim.worlds import BUILDERS

PI = np.pi


def box(x0, y0, x1, y1) -> dict:
    return {"type": "Polygon",
            "coordinates": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]}


def wall(geometry: dict) -> dict:
    return {"type": "Feature", "properties": {"role": "wall"}, "geometry": geometry}


def path(*points) -> dict:
    return {"type": "Feature", "properties": {"role": "path"},
            "geometry": {"type": "LineString", "coordinates": [list(p) for p in points]}}


def world_of(*features):
    return world_from_geojson({"type": "FeatureCollection", "features": list(features)})


def room_shell(width: float, height: float, thickness: float = 0.2) -> dict:
    t = thickness
    return {"type": "Polygon", "coordinates": [
        [[-t, -t], [width + t, -t], [width + t, height + t], [-t, height + t], [-t, -t]],
        [[0, 0], [0, height], [width, height], [width, 0], [0, 0]]]}


def assert_corners(found, expected):
    """``expected``: list of (x, y, phi, kind, angle); order free, all must match exactly."""
    assert len(found) == len(expected)
    for x, y, phi, kind, angle in expected:
        distance = np.hypot(found.xy[:, 0] - x, found.xy[:, 1] - y)
        i = int(np.argmin(distance))
        assert distance[i] < 1e-9, (x, y)
        assert found.kind[i] == kind, (x, y)
        assert found.angle[i] == pytest.approx(angle, abs=1e-9), (x, y)
        assert abs(wrap_angle(found.phi[i] - phi)) < 1e-9, (x, y, found.phi[i], phi)


def test_room_with_a_pillar_touching_a_wall():
    # A 6 m x 4 m room; a 1 m x 1 m pillar stands on the south wall (reaching into it).
    world = world_of(wall(room_shell(6.0, 4.0)), wall(box(2.0, -0.1, 3.0, 1.0)),
                     path((0.5, 2.0), (5.5, 2.0)))
    found = true_corners(world)
    half = PI / 2
    assert_corners(found, [
        (0, 0, PI / 4, "concave", half), (6, 0, 3 * PI / 4, "concave", half),
        (6, 4, -3 * PI / 4, "concave", half), (0, 4, -PI / 4, "concave", half),
        # where the pillar meets the wall: concave; its free vertices: convex
        (2, 0, 3 * PI / 4, "concave", half), (3, 0, PI / 4, "concave", half),
        (2, 1, 3 * PI / 4, "convex", 3 * half), (3, 1, PI / 4, "convex", 3 * half),
    ])
    # The pillar's buried vertices (y = -0.1) are not corners; ids are sorted by x then y.
    np.testing.assert_array_equal(found.ids, np.arange(8))
    assert np.all(np.diff(found.xy[:, 0]) >= 0)


def test_open_world_has_no_corners_on_the_artificial_frame():
    world = world_of(wall(box(0.0, 0.0, 1.0, 1.0)), path((-2.0, -2.0), (3.0, -2.0)))
    three_halves = 1.5 * PI
    assert_corners(true_corners(world), [
        (0, 0, -3 * PI / 4, "convex", three_halves), (1, 0, -PI / 4, "convex", three_halves),
        (1, 1, PI / 4, "convex", three_halves), (0, 1, 3 * PI / 4, "convex", three_halves),
    ])


def test_split_walls_and_redundant_vertices_give_no_false_corners():
    t = 0.2
    north = {"type": "Polygon", "coordinates": [[
        [-t, 4.0], [2.0, 4.0], [2.0 + 1e-7, 4.0 + 1e-9], [3.0, 4.0], [6 + t, 4.0],
        [6 + t, 4 + t], [-t, 4 + t], [-t, 4.0]]]}
    world = world_of(
        wall(box(-t, -t, 3.0, 0.0)), wall(box(3.0, -t, 6 + t, 0.0)),  # south wall in two
        wall(north), wall(box(-t, -t, 0.0, 4 + t)), wall(box(6.0, -t, 6 + t, 4 + t)),
        path((1.0, 1.0), (5.0, 1.0)))
    found = true_corners(world)
    assert len(found) == 4
    assert set(map(tuple, np.round(found.xy, 9))) == {(0, 0), (6, 0), (6, 4), (0, 4)}


def test_the_corners_of_the_region_the_path_is_in_only():
    # A closed box inside the room is not reachable: its inside has no corners to offer,
    # but its outside is the room's hole (4 convex corners).
    hollow = {"type": "Polygon", "coordinates": [
        [[2, 1], [4, 1], [4, 3], [2, 3], [2, 1]], [[2.5, 1.5], [2.5, 2.5], [3.5, 2.5],
                                                   [3.5, 1.5], [2.5, 1.5]]]}
    world = world_of(wall(room_shell(6.0, 4.0)), wall(hollow), path((0.5, 0.5), (5.5, 0.5)))
    found = true_corners(world)
    assert len(found) == 8
    assert np.sum(found.kind == "convex") == 4
    assert not np.any((found.xy[:, 0] > 2.4) & (found.xy[:, 0] < 3.6))


@pytest.mark.parametrize("turn_deg, is_corner", [(5.0, False), (9.9, False), (10.1, True),
                                                 (30.0, True)])
def test_minimum_turn_of_ten_degrees(turn_deg, is_corner):
    # A counter-clockwise room whose south wall bends left by turn_deg at (4, 0).
    bend = np.radians(turn_deg)
    ring = np.array([[0, 0], [4, 0], [8, 4 * np.tan(bend)], [8, 4], [0, 4]], dtype=float)
    xy, phi, angle = ring_corners(ring, MIN_TURN)
    at_bend = np.hypot(xy[:, 0] - 4, xy[:, 1]) < 1e-12
    assert bool(np.any(at_bend)) == is_corner
    if is_corner:
        assert angle[at_bend][0] == pytest.approx(PI - bend)
        # The bisector of the 180° - turn opening is perpendicular-ish: pi/2 + turn/2.
        assert phi[at_bend][0] == pytest.approx(PI / 2 + bend / 2)


def test_simplify_ring_drops_collinear_and_duplicate_vertices_only():
    ring = np.array([[0, 0], [1, 0], [2, 0], [2, 0 + 1e-8], [2, 1], [0, 1]], dtype=float)
    np.testing.assert_allclose(simplify_ring(ring), [[0, 0], [2, 0], [2, 1], [0, 1]], atol=1e-7)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_corner_invariants_on_the_shipped_worlds(worlds_dir, name):
    world = load_world(worlds_dir / f"{name}.geojson")
    corners = world.corners
    assert np.all((corners.angle > 0) & (corners.angle < 2 * PI))
    assert np.all((corners.phi > -PI) & (corners.phi <= PI))
    np.testing.assert_array_equal(corners.kind == "concave", corners.angle < PI)
    # phi points into free space, its opposite into the wall; corners are on the walls.
    direction = np.column_stack((np.cos(corners.phi), np.sin(corners.phi)))
    assert np.all(is_free(world, corners.xy + 0.01 * direction))
    assert not np.any(is_free(world, corners.xy - 0.01 * direction))
    distance = shapely.distance(world.walls.boundary, shapely.points(corners.xy))
    assert np.all(distance < 1e-9)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_every_true_corner_is_seen_from_the_path(worlds_dir, name):
    """Each corner gets a laser return within 3 cm in some scan (noise-free run)."""
    world = load_world(worlds_dir / f"{name}.geojson")
    run = simulate(world, None, noise="none", range_noise=False)
    seen = np.zeros(len(world.corners), dtype=bool)
    tree = cKDTree(world.corners.xy)
    for k, scan in enumerate(run.scans):
        points_world = transform_points(compose(run.poses_true[k], scan.laser_pose),
                                        scan.points_laser())
        distance, index = tree.query(points_world, distance_upper_bound=0.03)
        seen[index[np.isfinite(distance)]] = True
    assert np.all(seen), world.corners.xy[~seen]
