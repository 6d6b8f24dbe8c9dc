"""The back-end study worlds (``pilaster_gallery``, ``office_loop``, ``column_hall``): they
load, the robot drives in free space well clear of every wall, a run at the path's laps
lasts 500-900 steps, and the true corners have the structure each world is meant to test
(look-alike corners one pitch apart, a loop the robot must close, a grid of alike columns).

The dimensions below are the worlds' specification, written out here on purpose rather
than imported from the builders: the test checks the files against what they claim to be.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Polygon

from segmentation import SegmentationConfig, extract
from vorslam.geometry import compose, wrap_angle
from vorslam.sim.motion import true_poses
from vorslam.sim.simulate import simulate
from vorslam.sim.world import free_region, is_free, load_world

WORLDS = ("pilaster_gallery", "office_loop", "column_hall")
CLEARANCE = 0.5   # m, the least distance from the driven poses to any wall
SAME_PHI = np.deg2rad(1.0)


def look_alike_distance(corners, among: np.ndarray | None = None) -> np.ndarray:
    """Distance from each true corner (of ``among``, a ``(K,)`` mask; default all) to the
    nearest other one of ``among`` of the same kind and ``phi`` (within 1°), m (inf when it
    has none); ``(M,)`` for the M corners of ``among``."""
    among = np.ones(len(corners), dtype=bool) if among is None else np.asarray(among)
    out = np.full(len(corners), np.inf)
    for i in np.flatnonzero(among):
        alike = among & (corners.kind == corners.kind[i]) & (
            np.abs(wrap_angle(corners.phi - corners.phi[i])) < SAME_PHI)
        alike[i] = False
        if alike.any():
            out[i] = np.hypot(*(corners.xy[alike] - corners.xy[i]).T).min()
    return out[among]


@pytest.fixture(scope="module", params=WORLDS)
def world(request, worlds_dir):
    return load_world(worlds_dir / f"{request.param}.geojson")


def test_driven_poses_are_in_free_space_clear_of_the_walls(world) -> None:
    poses = true_poses(world.path, world.speed, world.closed, world.laps)
    assert np.all(is_free(world, poses[:, :2]))
    # The straight step between two poses, not only the poses, stays clear.
    driven = LineString(poses[:, :2])
    assert world.walls.distance(driven) >= CLEARANCE
    region, _ = free_region(world)
    assert region.covers(driven)


def test_a_run_at_the_paths_laps_lasts_500_to_900_steps(world) -> None:
    poses = true_poses(world.path, world.speed, world.closed, world.laps)
    assert 500 <= len(poses) <= 900, len(poses)
    # Consecutive poses are at most one step apart: no jump through a wall.
    assert np.max(np.hypot(*np.diff(poses[:, :2], axis=0).T)) <= world.speed + 1e-9


def test_corners_are_extracted_where_the_true_corners_are(world) -> None:
    """The first 60 noise-free scans: the extractor finds true corners, and nearly only
    (a detection is of a true corner within 0.15 m, the association ground truth's
    radius, docs/method.md section 5)."""
    sim = simulate(world, None, steps=60, noise="none", range_noise=False)
    tree = cKDTree(world.corners.xy)
    found, detections, far = set(), 0, 0
    for k, scan in enumerate(sim.scans):
        corners = extract(scan, SegmentationConfig()).corners
        if not len(corners):
            continue
        xy_world = compose(sim.poses_true[k], corners.features)[:, :2]
        distance, index = tree.query(xy_world)
        detections += len(corners)
        far += int(np.sum(distance > 0.15))
        found.update(index[distance <= 0.15].tolist())
    assert detections >= 30 and far <= 0.02 * detections, (detections, far)
    assert len(found) >= 6, sorted(found)


# ------------------------------------------------------------------------- the gallery

GALLERY_HALF_WIDTH, PILASTER_DEPTH, PILASTER_WIDTH, PITCH = 2.0, 0.25, 0.5, 2.0


def test_gallery_pilaster_corners_repeat_at_the_pitch(worlds_dir) -> None:
    world = load_world(worlds_dir / "pilaster_gallery.geojson")
    corners = world.corners
    face = GALLERY_HALF_WIDTH - PILASTER_DEPTH
    gaps = {}
    for side in (1.0, -1.0):
        on_face = np.flatnonzero(np.abs(corners.xy[:, 1] - side * face) < 1e-6)
        # Both ends of every pilaster face are convex, and differ in phi by 90 degrees.
        assert np.all(corners.kind[on_face] == "convex")
        for phi in np.unique(np.round(corners.phi[on_face], 6)):
            row = np.sort(corners.xy[on_face][np.isclose(corners.phi[on_face], phi), 0])
            gaps[side, phi] = np.diff(row)
        phis = sorted({p for s, p in gaps if s == side})
        assert len(phis) == 2
        assert abs(wrap_angle(phis[1] - phis[0])) == pytest.approx(np.pi / 2, abs=1e-5)
    for (side, _), gap in gaps.items():
        if side < 0:  # the south row: 13 pilasters, none missing
            assert len(gap) == 12
            np.testing.assert_allclose(gap, PITCH, atol=1e-9)
        else:  # the north row: 13 places, one pilaster left out
            assert len(gap) == 11
            assert np.sum(np.isclose(gap, 2 * PITCH)) == 1
            assert np.sum(np.isclose(gap, PITCH)) == 10
    # The south row is staggered by half a pitch against the north row.
    north = np.sort(corners.xy[np.abs(corners.xy[:, 1] - face) < 1e-6, 0])
    south = np.sort(corners.xy[np.abs(corners.xy[:, 1] + face) < 1e-6, 0])
    assert south[0] - north[0] == pytest.approx(PITCH / 2, abs=1e-9)
    # Among the pilasters, every corner's nearest look-alike is exactly one pitch away
    # (the missing pilaster leaves a look-alike on its other side); counting every corner,
    # a door jamb or the bay's edge may be nearer, never farther.
    on_faces = np.abs(np.abs(corners.xy[:, 1]) - face) < 1e-6
    assert on_faces.sum() == 2 * 25
    np.testing.assert_allclose(look_alike_distance(corners, on_faces), PITCH, atol=1e-9)
    assert np.all(look_alike_distance(corners)[on_faces] <= PITCH + 1e-9)


def test_gallery_path_is_a_closed_loop_of_two_lanes(worlds_dir) -> None:
    world = load_world(worlds_dir / "pilaster_gallery.geojson")
    assert world.closed and world.laps == 2
    assert 40.0 <= world.path_length <= 60.0


# --------------------------------------------------------------------- the office loop

def test_office_ring_goes_around_the_blocks_and_must_close_a_loop(worlds_dir) -> None:
    world = load_world(worlds_dir / "office_loop.geojson")
    assert world.closed and world.laps == 2
    assert 80.0 <= world.path_length <= 120.0
    region, _ = free_region(world)
    blocks = [Polygon(ring) for ring in region.interiors]
    assert len(blocks) == 2  # two blocks of rooms, split by the cross corridor
    lap = Polygon(world.path)
    assert all(lap.contains(block) for block in blocks)
    # The corridor is 2.4 m wide all round: the path keeps 1.2 m from both sides.
    assert world.walls.distance(LineString(world.path)) == pytest.approx(1.2, abs=1e-6)
    # The cross corridor joins the two sides of the ring (a straight line across it).
    gap = blocks[0].distance(blocks[1])
    assert gap == pytest.approx(2.4, abs=1e-6)


def test_office_doors_are_recesses_and_the_floor_is_not_symmetric(worlds_dir) -> None:
    world = load_world(worlds_dir / "office_loop.geojson")
    corners = world.corners
    concave = corners.xy[corners.kind == "concave"]
    convex = corners.xy[corners.kind == "convex"]
    # Each door is a 1 m recess: its two back corners (concave) 1 m apart, its two jambs
    # (convex) 0.2 m in front of them.
    tree = cKDTree(convex)
    pairs = cKDTree(concave).query_pairs(1.0 + 1e-6)
    doors = [(i, j) for i, j in pairs
             if np.isclose(np.hypot(*(concave[i] - concave[j])), 1.0)]
    assert len(doors) >= 20
    for i, j in doors:
        near = tree.query_ball_point((concave[i] + concave[j]) / 2, 0.55)
        assert len(near) == 2
    # Turned by 180 degrees about the floor's centre, the corners do not fall on corners:
    # the two halves of the loop look different, so a loop closure can be told apart.
    xmin, ymin, xmax, ymax = shapely.bounds(world.walls)
    centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    turned = 2 * centre - corners.xy
    distance, _ = cKDTree(corners.xy).query(turned)
    assert np.mean(distance < 0.05) < 0.5


# --------------------------------------------------------------------- the column hall

COLUMN_SIDE, COLUMN_PITCH = 0.4, 3.0


def test_column_hall_has_a_regular_grid_of_alike_columns(worlds_dir) -> None:
    world = load_world(worlds_dir / "column_hall.geojson")
    region, _ = free_region(world)
    columns = [Polygon(ring) for ring in region.interiors]
    assert len(columns) == 12
    centres = np.array([c.centroid.coords[0] for c in columns])
    for column in columns:
        assert column.area == pytest.approx(COLUMN_SIDE**2, abs=1e-9)
        assert column.minimum_rotated_rectangle.area == pytest.approx(column.area, abs=1e-9)
    xs, ys = np.unique(np.round(centres[:, 0], 6)), np.unique(np.round(centres[:, 1], 6))
    assert len(xs) == 4 and len(ys) == 3
    np.testing.assert_allclose(np.diff(xs), COLUMN_PITCH, atol=1e-9)
    np.testing.assert_allclose(np.diff(ys), COLUMN_PITCH, atol=1e-9)
    # The 48 column corners are convex, and each has a look-alike one pitch away.
    corners = world.corners
    on_column = np.array([any(c.exterior.distance(shapely.Point(p)) < 1e-9 for c in columns)
                          for p in corners.xy])
    assert on_column.sum() == 48 and np.all(corners.kind[on_column] == "convex")
    np.testing.assert_allclose(look_alike_distance(corners)[on_column], COLUMN_PITCH,
                               atol=1e-9)


def test_column_hall_path_meanders_between_the_rows_and_comes_back(worlds_dir) -> None:
    world = load_world(worlds_dir / "column_hall.geojson")
    assert not world.closed and world.laps == 2
    poses = true_poses(world.path, world.speed, world.closed, world.laps)
    np.testing.assert_allclose(poses[-1, :2], poses[0, :2], atol=1e-9)
    region, _ = free_region(world)
    route = LineString(world.path)
    # Every column is passed on both sides: on the aisle below and the aisle above it.
    for ring in region.interiors:
        column = Polygon(ring)
        x, y = column.centroid.coords[0]
        for side in (-1.0, 1.0):
            aisle = LineString([(x - 0.1, y + side * COLUMN_PITCH / 2),
                                (x + 0.1, y + side * COLUMN_PITCH / 2)])
            assert route.distance(aisle) < 1e-9
