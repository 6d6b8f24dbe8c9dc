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


BUILDERS = {"arched_corridor": arched_corridor, "square_room": square_room, "loop": loop}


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
