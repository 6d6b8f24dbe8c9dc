"""World files: validation errors name the file and the reason; thin walls; the shipped worlds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vorslam.errors import WorldFormatError
from vorslam.sim.laser import cast_rays
from vorslam.sim.world import THIN_WALL_THICKNESS, load_world, world_from_geojson
from vorslam.sim.worlds import BUILDERS

ROOM_WALLS = {
    "type": "Polygon",
    "coordinates": [[[-0.2, -0.2], [4.2, -0.2], [4.2, 4.2], [-0.2, 4.2], [-0.2, -0.2]],
                    [[0, 0], [0, 4], [4, 4], [4, 0], [0, 0]]],
}
PATH = {"type": "LineString", "coordinates": [[1, 1], [3, 1], [3, 3]]}


def feature(geometry: dict, role: str | None, **properties) -> dict:
    props = dict(properties)
    if role is not None:
        props["role"] = role
    return {"type": "Feature", "properties": props, "geometry": geometry}


def collection(*features: dict) -> dict:
    return {"type": "FeatureCollection", "features": list(features)}


def write(tmp_path, document, name="world.geojson"):
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    return path


def expect_error(tmp_path, document, reason_part: str) -> WorldFormatError:
    path = write(tmp_path, document)
    with pytest.raises(WorldFormatError) as info:
        load_world(path)
    error = info.value
    assert error.path == str(path)
    assert str(error).startswith(str(path) + ": ")
    assert reason_part in error.reason, error.reason
    return error


def test_a_valid_world_loads(tmp_path):
    world = load_world(write(tmp_path, collection(feature(ROOM_WALLS, "wall"),
                                                  feature(PATH, "path", speed=0.2, laps=3))))
    assert world.speed == 0.2 and world.laps == 3 and not world.closed
    np.testing.assert_array_equal(world.path, [[1, 1], [3, 1], [3, 3]])
    # The room's walls: the outer square and the inner square, 4 edges each.
    assert world.edges.shape == (8, 2, 2)
    assert world.name == "world"


def test_defaults_for_speed_and_laps(tmp_path):
    world = load_world(write(tmp_path, collection(feature(ROOM_WALLS, "wall"),
                                                  feature(PATH, "path"))))
    assert world.speed == 0.18 and world.laps == 1


def test_closed_path_is_recognised():
    loop = {"type": "LineString", "coordinates": [[1, 1], [3, 1], [3, 3], [1, 1]]}
    world = world_from_geojson(collection(feature(ROOM_WALLS, "wall"), feature(loop, "path")))
    assert world.closed


@pytest.mark.parametrize("document, reason", [
    (collection(feature(ROOM_WALLS, "wall")), 'no feature with role "path"'),
    (collection(feature(ROOM_WALLS, "wall"), feature(PATH, "path"), feature(PATH, "path")),
     '2 features with role "path" (features 1, 2)'),
    (collection(feature(PATH, "path")), 'no feature with role "wall"'),
    (collection(feature(ROOM_WALLS, "wall"), feature(PATH, "door")),
     "feature 1: unknown role 'door'"),
    (collection(feature(ROOM_WALLS, None), feature(PATH, "path")), "feature 0: no properties.role"),
    (collection(feature({"type": "Polygon", "coordinates": [[[0, 0], [1, 1], [1, 0], [0, 1],
                                                             [0, 0]]]}, "wall"),
                feature(PATH, "path")),
     "feature 0: invalid Polygon geometry: Self-intersection"),
    (collection(feature({"type": "Point", "coordinates": [0, 0]}, "wall"), feature(PATH, "path")),
     "feature 0: a wall must be one of"),
    (collection(feature(ROOM_WALLS, "wall"), feature(ROOM_WALLS, "path")),
     "feature 1: the path must be a LineString, got Polygon"),
    (collection(feature(ROOM_WALLS, "wall"),
                feature({"type": "LineString", "coordinates": [[1, 1], [1, 1]]}, "path")),
     "feature 1: invalid LineString geometry"),
    (collection(feature(ROOM_WALLS, "wall"),
                feature({"type": "LineString", "coordinates": [[1, 1], [1, 1 + 1e-12]]}, "path")),
     "needs at least two distinct waypoints"),
    (collection(feature(ROOM_WALLS, "wall"), feature(PATH, "path", speed=0)),
     "properties.speed must be a positive number"),
    (collection(feature(ROOM_WALLS, "wall"), feature(PATH, "path", laps=1.5)),
     "properties.laps must be a positive integer"),
    (collection(feature(ROOM_WALLS, "wall"), feature(PATH, "path", laps=0)),
     "properties.laps must be a positive integer"),
    (collection(feature(ROOM_WALLS, "wall"),
                feature({"type": "LineString", "coordinates": [[1, 1], [1, 5]]}, "path")),
     "feature 1 (path) runs into a wall near"),
    (collection(feature({"type": "Polygon", "coordinates": [[[1.5, 0.5], [2.5, 0.5], [2.5, 1.5],
                                                             [1.5, 1.5], [1.5, 0.5]]]}, "wall"),
                feature(PATH, "path")),
     "runs into a wall"),
    (collection(feature({"type": "Polygon", "coordinates": [[[0, 0], [1]]]}, "wall"),
                feature(PATH, "path")),
     "feature 0: invalid Polygon geometry"),
    ({"type": "Feature", "features": []}, '"type": "FeatureCollection"'),
    ({"type": "FeatureCollection"}, 'no "features" list'),
    ('{"type": "FeatureCollection", "features": [', "not valid JSON (line 1"),
])
def test_validation_errors_name_the_file_and_the_reason(tmp_path, document, reason):
    expect_error(tmp_path, document, reason)


def test_a_missing_file_is_a_world_error(tmp_path):
    path = tmp_path / "absent.geojson"
    with pytest.raises(WorldFormatError) as info:
        load_world(path)
    assert info.value.path == str(path) and "cannot read" in info.value.reason


def test_path_start_inside_a_closed_room_with_the_path_outside(tmp_path):
    # A path that touches a wall only at its end still runs into it.
    touching = {"type": "LineString", "coordinates": [[1, 1], [4, 1]]}
    expect_error(tmp_path, collection(feature(ROOM_WALLS, "wall"), feature(touching, "path")),
                 "runs into a wall near (4.000, 1.000)")


def test_thin_wall_is_five_centimetres_thick_with_square_caps():
    thin = {"type": "LineString", "coordinates": [[0, -2], [0, 2]]}
    path = {"type": "LineString", "coordinates": [[-1, 0], [-1, 1]]}
    world = world_from_geojson(collection(feature(thin, "wall"), feature(path, "path")))
    half = THIN_WALL_THICKNESS / 2
    assert world.walls.area == pytest.approx(THIN_WALL_THICKNESS * (4 + THIN_WALL_THICKNESS))
    # Head on from both sides, and end on along the wall (the square cap reaches 2.5 cm out).
    ranges = cast_rays(world.edges, np.array([-1.0, 0.0]), np.array([0.0]))
    assert ranges[0] == pytest.approx(1.0 - half, abs=1e-12)
    ranges = cast_rays(world.edges, np.array([1.5, 0.3]), np.array([np.pi]))
    assert ranges[0] == pytest.approx(1.5 - half, abs=1e-12)
    ranges = cast_rays(world.edges, np.array([0.0, -3.0]), np.array([np.pi / 2]))
    assert ranges[0] == pytest.approx(1.0 - half, abs=1e-12)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_world_files_load_and_match_their_builders(worlds_dir, name):
    path = worlds_dir / f"{name}.geojson"
    world = load_world(path)
    assert len(world.corners) > 0 and len(world.edges) > 0
    # The files are what the builders in vorslam.sim.worlds draw (regenerate with
    # `python -m vorslam.sim.worlds data/worlds` after changing a builder).
    assert json.loads(path.read_text()) == json.loads(json.dumps(BUILDERS[name]()))


def test_arched_corridor_dimensions(worlds_dir):
    world = load_world(worlds_dir / "arched_corridor.geojson")
    region_bounds = world.walls.bounds
    assert region_bounds[2] - region_bounds[0] >= 60.0
    # Width between the walls and between facing pilasters, probed across the corridor at
    # x = 5.0 (between pilasters) and x = 4.4 (through a pair of pilasters).
    for x, width in ((5.0, 3.2), (4.4, 2.6)):
        up = cast_rays(world.edges, np.array([x, 0.0]), np.array([np.pi / 2]))[0]
        down = cast_rays(world.edges, np.array([x, 0.0]), np.array([-np.pi / 2]))[0]
        assert up + down == pytest.approx(width, abs=1e-9)
    assert 80.0 <= world.path_length <= 100.0
