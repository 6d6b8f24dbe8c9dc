"""The project's world files (``data/worlds/*.geojson``), built from a few dimensions.

The files are the reference; these builders document how they were drawn and regenerate
them (``python -m vorslam.sim.worlds data/worlds``). Units: metres.

``arched_corridor``, modelled on the paper's experiment: a 64 m × 3.2 m corridor whose walls
carry pairs of facing pilasters (0.6 m wide, 0.3 m deep, the piers of the arches) at a
2.4 m pitch, so look-alike corners (same kind and ``phi``) repeat every 2.4 m along each
wall: closer than the drift of a few metres of odometry, the ambiguity the paper's shape
check resolves. The two ends of one pilaster (0.6 m apart) differ in ``phi`` by 90°. Between
the pilasters the corridor is 2.6 m wide. Irregularities: a door recess on each wall, a
trapezoidal niche, a missing pilaster, and a side-corridor stub (2 m wide, 2.4 m deep, its
far corners within 4 m of the path). The path runs down the corridor on one lane and back
on the other for about 90 m (about 500 steps of 0.18 m).

``square_room``: 4 m × 4 m, one free-standing 0.4 m pillar, a closed 2.2 m square loop.

``loop``: corridors 2.75 m wide around a block inside a 24 m × 16 m rectangle; the block is
drawn as a closed thin wall (a ``LineString``); door recesses and pilasters make the four
sides different. The path is the corridor centreline, two laps, for loop closure.

Three worlds for the back-end study (look-alike structure and loops, driven for 500-900 steps
of 0.2 s):

``pilaster_gallery``: a 28 m × 4 m gallery whose walls carry rectangular pilasters (0.5 m
wide, 0.25 m deep) at a 2 m pitch, the south row staggered by half a pitch: look-alike
corners (same kind and ``phi``) one pitch apart along each wall. A missing pilaster, a bay
in the south wall and a door recess are the only differences. The path is a closed loop
down one lane and back on the other (about 55 m), two laps.

``office_loop``: a 30 m × 16 m office floor, a 2.4 m corridor ring around two blocks of
rooms split by a cross corridor; closed room doors (recesses) on both sides of the ring and
an open bay. The path is the ring's centreline (about 82 m), two laps: the second lap must
close the loop on the first.

``column_hall``: a 15 m × 12 m hall with a 4 × 3 grid of 0.4 m square columns at a 3 m
pitch (every column alike); an entrance recess and an alcove. The path meanders through
the four aisles between the rows (about 57 m) and comes back the same way.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import shapely
from shapely.geometry import LineString, Polygon, box, mapping
from shapely.geometry.base import BaseGeometry

WALL_THICKNESS = 0.3
"""Thickness of the outer walls drawn around a world's free space, m."""

# The back-end study worlds' dimensions (m), shared with their tests.
GALLERY_LENGTH, GALLERY_HALF_WIDTH = 28.0, 2.0
GALLERY_PITCH, GALLERY_PILASTER_WIDTH, GALLERY_PILASTER_DEPTH = 2.0, 0.5, 0.25
GALLERY_FIRST_NORTH, GALLERY_PILASTERS = 1.5, 13
GALLERY_MISSING_NORTH = frozenset({8})
OFFICE_WIDTH, OFFICE_HEIGHT, OFFICE_CORRIDOR, OFFICE_CROSS_WEST = 30.0, 16.0, 2.4, 13.8
HALL_WIDTH, HALL_HEIGHT, HALL_PITCH, HALL_COLUMN = 15.0, 12.0, 3.0, 0.4
HALL_COLUMNS_X, HALL_COLUMNS_Y = 4, 3

# Coordinates are written to 0.1 mm (the files stay readable; far below the sensor's noise).
_DIGITS = 4


def _feature(geometry: BaseGeometry, role: str, **properties) -> dict:
    return {"type": "Feature", "properties": {"role": role, **properties},
            "geometry": mapping(geometry)}


def _shell(free: BaseGeometry, thickness: float = WALL_THICKNESS) -> Polygon:
    """Walls of ``thickness`` around a free-space polygon: a polygon with a hole."""
    outline = free.buffer(thickness, join_style="mitre")
    return outline.difference(free)


def _round(geometry: BaseGeometry) -> BaseGeometry:
    return shapely.set_precision(geometry, 10.0 ** -_DIGITS)


def collection(name: str, description: str, features: list[dict]) -> dict:
    """A GeoJSON ``FeatureCollection`` of world features."""
    return {"type": "FeatureCollection", "name": name, "description": description,
            "features": features}


def arched_corridor() -> dict:
    """The arched corridor world (see the module docstring)."""
    length, half_width = 64.0, 1.6
    pitch, pilaster_width, pilaster_depth = 2.4, 0.6, 0.3
    first_pilaster, pilasters_per_wall = 1.7, 26
    corridor = box(0.0, -half_width, length, half_width)
    door_north = box(9.9, half_width - 0.01, 10.9, half_width + 0.25)
    door_south = box(38.7, -half_width - 0.3, 39.7, -half_width + 0.01)
    niche_north = Polygon([(28.9, half_width - 0.01), (30.3, half_width - 0.01),
                           (29.9, half_width + 0.4), (29.3, half_width + 0.4)])
    side_left, side_right, side_depth = 49.0, 51.0, 2.4
    side_corridor = box(side_left, -half_width - side_depth, side_right, -half_width + 0.01)
    free = shapely.unary_union([corridor, door_north, door_south, niche_north, side_corridor])
    features = [_feature(_round(_shell(free)), "wall", name="corridor walls")]

    missing_north = {17}  # one pilaster left out: the surroundings differ there
    for k in range(pilasters_per_wall):
        x0 = first_pilaster + k * pitch
        x1 = x0 + pilaster_width
        # Each pilaster reaches 0.1 m into its wall, so the merge leaves no sliver.
        if k not in missing_north:
            north = box(x0, half_width - pilaster_depth, x1, half_width + 0.1)
            features.append(_feature(_round(north), "wall", name=f"pilaster N{k}"))
        if not (x1 > side_left - 0.5 and x0 < side_right + 0.5):
            south = box(x0, -half_width - 0.1, x1, -half_width + pilaster_depth)
            features.append(_feature(_round(south), "wall", name=f"pilaster S{k}"))
    lane = 0.35
    path = LineString([(0.6, -lane), (62.8, -lane), (62.8, lane), (35.0, lane)])
    features.append(_feature(path, "path", speed=0.18, laps=1))
    return collection(
        "arched_corridor",
        "64 m x 3.2 m corridor, facing pilasters (0.6 m wide, 0.3 m deep) every 2.4 m on "
        "both walls; door recesses, a niche, a missing pilaster, a side-corridor stub. Path: "
        "down the corridor and back about half way (about 90 m).",
        features,
    )


def square_room() -> dict:
    """The square room world (see the module docstring)."""
    room = box(0.0, 0.0, 4.0, 4.0)
    features = [
        _feature(_round(_shell(room, 0.2)), "wall", name="room walls"),
        _feature(box(1.8, 1.8, 2.2, 2.2), "wall", name="pillar"),
        _feature(LineString([(0.9, 0.9), (3.1, 0.9), (3.1, 3.1), (0.9, 3.1), (0.9, 0.9)]),
                 "path", speed=0.18, laps=1),
    ]
    return collection("square_room", "4 m x 4 m room with a free-standing 0.4 m pillar; "
                      "a closed 2.2 m square loop around it.", features)


def loop() -> dict:
    """The loop world (see the module docstring)."""
    width, height, corridor = 24.0, 16.0, 2.75
    outer = shapely.unary_union([
        box(0.0, 0.0, width, height),
        box(8.0, -0.3, 9.0, 0.01),             # door recess, south wall
        box(15.0, height - 0.01, 16.2, height + 0.3),  # door recess, north wall
        box(width - 0.01, 6.0, width + 0.35, 7.2),     # door recess, east wall
    ])
    # The block is a closed thin wall whose outer face leaves corridors exactly 2.75 m wide.
    half_thin = 0.025
    a, b = corridor + half_thin, width - corridor - half_thin
    c, d = corridor + half_thin, height - corridor - half_thin
    block = LineString([(a, c), (b, c), (b, d), (a, d), (a, c)])
    features = [
        _feature(_round(_shell(outer)), "wall", name="outer walls"),
        _feature(block, "wall", name="block (thin wall)"),
    ]
    pilasters = {
        "block south A": box(7.0, corridor - 0.25, 7.4, corridor + 0.05),
        "block south B": box(14.0, corridor - 0.25, 14.5, corridor + 0.05),
        "block west": box(corridor - 0.3, 8.0, corridor + 0.05, 8.6),
        "outer north A": box(5.0, height - 0.3, 5.5, height + 0.1),
        "outer north B": box(19.0, height - 0.3, 19.4, height + 0.1),
        "outer east": box(width - 0.3, 11.0, width + 0.1, 11.5),
    }
    for name, polygon in pilasters.items():
        features.append(_feature(polygon, "wall", name=f"pilaster {name}"))
    m = corridor / 2.0
    path = LineString([(m, m), (width - m, m), (width - m, height - m), (m, height - m), (m, m)])
    features.append(_feature(path, "path", speed=0.18, laps=2))
    return collection("loop", "Corridors 2.75 m wide around a block (a closed thin wall) in a "
                      "24 m x 16 m rectangle, with doors and pilasters; two laps on the "
                      "centreline.", features)


def pilaster_gallery() -> dict:
    """The pilaster gallery world (see the module docstring)."""
    length, half_width = GALLERY_LENGTH, GALLERY_HALF_WIDTH
    pitch, width, depth = GALLERY_PITCH, GALLERY_PILASTER_WIDTH, GALLERY_PILASTER_DEPTH
    hall = box(0.0, -half_width, length, half_width)
    # A bay in the south wall between two pilasters and a door recess at the north-east end:
    # the few places that are not one pitch away from a look-alike.
    bay = box(13.15, -half_width - 0.8, 14.35, -half_width + 0.01)
    door = box(26.4, half_width - 0.01, 27.4, half_width + 0.2)
    free = shapely.unary_union([hall, bay, door])
    features = [_feature(_round(_shell(free)), "wall", name="gallery walls")]
    for k in range(GALLERY_PILASTERS):
        x0 = GALLERY_FIRST_NORTH + k * pitch
        if k not in GALLERY_MISSING_NORTH:
            north = box(x0, half_width - depth, x0 + width, half_width + 0.1)
            features.append(_feature(_round(north), "wall", name=f"pilaster N{k}"))
        # The south row is staggered by half a pitch: a corner every pitch on each wall,
        # and every half pitch along the gallery.
        x0 = GALLERY_FIRST_NORTH + (k + 0.5) * pitch
        south = box(x0, -half_width - 0.1, x0 + width, -half_width + depth)
        features.append(_feature(_round(south), "wall", name=f"pilaster S{k}"))
    lane, end = 0.7, 1.0
    path = LineString([(end, -lane), (length - end, -lane), (length - end, lane),
                       (end, lane), (end, -lane)])
    features.append(_feature(path, "path", speed=0.18, laps=2))
    return collection(
        "pilaster_gallery",
        f"{length:g} m x {2 * half_width:g} m gallery, rectangular pilasters ({width:g} m wide, "
        f"{depth:g} m deep) every {pitch:g} m on both walls, the south row staggered by half "
        "a pitch; a missing pilaster, a bay and a door recess. Path: a closed loop down one "
        "lane and back on the other (about 55 m), two laps.",
        features,
    )


def office_loop() -> dict:
    """The office loop world (see the module docstring)."""
    width, height, corridor = OFFICE_WIDTH, OFFICE_HEIGHT, OFFICE_CORRIDOR
    recess = 0.2
    outer_doors = [  # door recesses of the offices along the outer walls (x or y range)
        box(4.0, -recess, 5.0, 0.01), box(11.5, -recess, 12.5, 0.01),
        box(21.0, -recess, 22.0, 0.01),
        *(box(x, height - 0.01, x + 1.0, height + recess) for x in (7.0, 16.8, 19.5, 23.0)),
        box(width - 0.01, 9.0, width + recess, 10.0),
        box(width - 0.01, 12.0, width + recess, 13.0),
        *(box(-recess, y, 0.01, y + 1.0) for y in (3.0, 5.5, 10.0)),
    ]
    outer = shapely.unary_union([box(0.0, 0.0, width, height), *outer_doors])
    features = [_feature(_round(_shell(outer)), "wall", name="outer walls")]
    # Two blocks of rooms, split by a cross corridor: the ring is one loop of the floor,
    # the cross corridor a second, shorter one (never driven, only looked into).
    a, b = corridor, height - corridor
    cross_west, cross_east = OFFICE_CROSS_WEST, OFFICE_CROSS_WEST + corridor
    blocks = {
        "west": box(corridor, a, cross_west, b),
        "east": box(cross_east, a, width - corridor, b),
    }
    # Room doors in the block faces (recessed, closed) and one open bay (a kitchenette).
    cut = {
        "west": [box(5.5, a - 0.01, 6.5, a + recess), box(9.0, a - 0.01, 10.0, a + recess),
                 box(4.0, b - recess, 5.0, b + 0.01), box(10.5, b - recess, 11.5, b + 0.01),
                 box(corridor - 0.01, 7.5, corridor + recess, 8.5)],
        "east": [box(19.0, a - 0.01, 20.0, a + recess),
                 box(24.5, a - 0.01, 25.5, a + recess),
                 box(21.0, b - 1.6, 24.0, b + 0.01),
                 box(width - corridor - recess, 5.0, width - corridor + 0.01, 6.0)],
    }
    for name, block in blocks.items():
        rooms = block.difference(shapely.unary_union(cut[name]))
        features.append(_feature(_round(rooms), "wall", name=f"{name} block of rooms"))
    m = corridor / 2.0
    path = LineString([(m, m), (width - m, m), (width - m, height - m), (m, height - m),
                       (m, m)])
    features.append(_feature(path, "path", speed=0.22, laps=2))
    return collection(
        "office_loop",
        f"Office floor {width:g} m x {height:g} m: a {corridor:g} m corridor ring around two "
        "blocks of rooms split by a cross corridor; door recesses on both sides, an open bay. "
        "Path: the ring's centreline (about 82 m), two laps.",
        features,
    )


def column_hall() -> dict:
    """The column hall world (see the module docstring)."""
    width, height, pitch, side = HALL_WIDTH, HALL_HEIGHT, HALL_PITCH, HALL_COLUMN
    hall = shapely.unary_union([
        box(0.0, 0.0, width, height),
        box(6.5, -0.3, 8.0, 0.01),                    # entrance recess, south wall
        box(width - 0.01, 8.0, width + 1.0, 10.0),    # alcove, east wall
    ])
    features = [_feature(_round(_shell(hall)), "wall", name="hall walls")]
    for i in range(1, HALL_COLUMNS_X + 1):
        for j in range(1, HALL_COLUMNS_Y + 1):
            x, y = i * pitch, j * pitch
            column = box(x - side / 2, y - side / 2, x + side / 2, y + side / 2)
            features.append(_feature(_round(column), "wall", name=f"column {i},{j}"))
    # A serpentine through the aisles between the rows of columns, then back (open path).
    m = pitch / 2.0
    waypoints = []
    for row in range(HALL_COLUMNS_Y + 1):
        y = m + row * pitch
        ends = [m, width - m] if row % 2 == 0 else [width - m, m]
        waypoints += [(ends[0], y), (ends[1], y)]
    features.append(_feature(LineString(waypoints), "path", speed=0.18, laps=2))
    return collection(
        "column_hall",
        f"{width:g} m x {height:g} m hall with a {HALL_COLUMNS_X} x {HALL_COLUMNS_Y} grid of "
        f"{side:g} m square columns at a {pitch:g} m pitch; an entrance recess and an alcove. "
        "Path: a serpentine through the aisles (about 57 m) and back.",
        features,
    )


BUILDERS = {"arched_corridor": arched_corridor, "square_room": square_room, "loop": loop,
            "pilaster_gallery": pilaster_gallery, "office_loop": office_loop,
            "column_hall": column_hall}


def data_worlds_dir() -> Path:
    """The ``data/worlds`` folder of the source tree (may be absent in an installed package)."""
    return Path(__file__).resolve().parents[2] / "data" / "worlds"


def standard_world(name: str):  # -> vorslam.sim.world.World
    """One of the project's worlds by name: its file in ``data/worlds`` when present (the
    reference), else built in memory by the same builder."""
    from vorslam.sim.world import load_world, world_from_geojson

    if name not in BUILDERS:
        raise KeyError(f"unknown world {name!r}; worlds: {', '.join(BUILDERS)}")
    path = data_worlds_dir() / f"{name}.geojson"
    if path.is_file():
        return load_world(path)
    return world_from_geojson(BUILDERS[name](), source=f"<built-in {name}>", name=name)


def write_world(document: dict, path: str | Path) -> None:
    """Write a world ``FeatureCollection`` as GeoJSON (one feature per line)."""
    features = document["features"]
    head = {k: v for k, v in document.items() if k != "features"}
    lines = [json.dumps(head)[:-1] + ', "features": [']
    lines += [json.dumps(f) + ("," if i < len(features) - 1 else "")
              for i, f in enumerate(features)]
    lines.append("]}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    """Regenerate the world files into the folder given (default ``data/worlds``)."""
    argv = sys.argv[1:] if argv is None else argv
    out_dir = Path(argv[0] if argv else "data/worlds")
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, build in BUILDERS.items():
        write_world(build(), out_dir / f"{name}.geojson")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
