"""World files (docs/method.md section 5): walls, the path the robot drives, and their validation.

A world is a GeoJSON ``FeatureCollection`` in metres (a local plane, not longitude and
latitude). Every feature has ``properties.role``:

- ``"wall"``: a ``Polygon`` or ``MultiPolygon`` is a solid obstacle (holes allowed); a
  ``LineString`` or ``MultiLineString`` is a thin wall, treated as :data:`THIN_WALL_THICKNESS`
  (5 cm) thick: buffered by 2.5 cm on each side with *square* caps and mitred joins, so two
  thin walls drawn to meet at a point join without a notch (a free end therefore reaches
  2.5 cm beyond its last point, and shows two convex corners 5 cm apart);
- ``"path"``: exactly one ``LineString`` of waypoints, with optional ``properties.speed``
  (m per step, default 0.18) and ``properties.laps`` (default 1). A path whose first and last
  points coincide is *closed*: every lap drives the whole loop back to the first waypoint.
  An *open* path is driven to its end on lap 1, back to its start on lap 2, and so on
  (back and forth, turning on the spot at each end).

All walls are merged (shapely ``unary_union``); the laser sees the boundary of the merged
walls, so overlapping or touching polygons need no care in the file.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, shape
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient
from shapely.validation import explain_validity

from vorslam.errors import WorldFormatError

THIN_WALL_THICKNESS = 0.05
"""Thickness of a ``LineString`` wall, m."""

DEFAULT_SPEED = 0.18
"""Distance driven per step when the path does not say, m."""

DEFAULT_LAPS = 1

ROLES = ("wall", "path")
WALL_TYPES = ("Polygon", "MultiPolygon", "LineString", "MultiLineString")

# Coordinates closer than this are one point (m); far below any wall or sensor scale.
_SAME_POINT = 1e-9


@dataclass(frozen=True, eq=False)
class World:
    """A loaded, validated world.

    Attributes:
        source: the file it was read from (or a label for in-memory worlds).
        name: the file's stem (or the collection's ``name`` member).
        walls: the merged walls, a shapely ``Polygon`` or ``MultiPolygon`` (world frame, m).
        edges: ``(E, 2, 2)`` float64 wall edges ``[[x0, y0], [x1, y1]]`` of the merged walls'
            boundary, world frame, m (what the laser can hit).
        path: ``(P, 2)`` float64 waypoints of the path, world frame, m.
        speed: distance driven per step, m.
        laps: laps driven when the number of steps is not given.
        closed: True if the path's first and last points coincide.
    """

    source: str
    name: str
    walls: BaseGeometry
    edges: np.ndarray
    path: np.ndarray
    speed: float = DEFAULT_SPEED
    laps: int = DEFAULT_LAPS
    closed: bool = False
    _corners: Any = field(default=None, repr=False)

    @property
    def path_length(self) -> float:
        """Length of one pass along the path, m."""
        return float(np.sum(np.hypot(*np.diff(self.path, axis=0).T)))

    @property
    def corners(self):  # -> vorslam.sim.corners.TrueCorners
        """The true corners of the world (computed on first use, see :func:`true_corners`)."""
        if self._corners is None:
            from vorslam.sim.corners import true_corners

            object.__setattr__(self, "_corners", true_corners(self))
        return self._corners


def load_world(path: str | Path) -> World:
    """Read and validate a world file; raises :class:`WorldFormatError` naming file and reason."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise WorldFormatError(str(path), f"cannot read: {error.strerror or error}") from error
    except UnicodeDecodeError as error:
        raise WorldFormatError(str(path), f"not UTF-8 text: {error}") from error
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise WorldFormatError(
            str(path), f"not valid JSON (line {error.lineno}, column {error.colno}: {error.msg})"
        ) from error
    return world_from_geojson(document, source=str(path), name=path.stem)


def world_from_geojson(document: Any, source: str = "<memory>", name: str | None = None) -> World:
    """Build and validate a :class:`World` from a parsed GeoJSON ``FeatureCollection``.

    ``source`` names the world in error messages (the file path for :func:`load_world`).
    """

    def fail(reason: str) -> WorldFormatError:
        return WorldFormatError(source, reason)

    if not isinstance(document, dict) or document.get("type") != "FeatureCollection":
        raise fail("expected a GeoJSON object with \"type\": \"FeatureCollection\"")
    features = document.get("features")
    if not isinstance(features, list):
        raise fail("the FeatureCollection has no \"features\" list")

    walls: list[BaseGeometry] = []
    paths: list[tuple[int, dict, LineString]] = []
    for index, feature in enumerate(features):
        where = f"feature {index}"
        if not isinstance(feature, dict) or feature.get("type") != "Feature":
            raise fail(f"{where}: expected a GeoJSON Feature")
        properties = feature.get("properties") or {}
        if not isinstance(properties, dict):
            raise fail(f"{where}: \"properties\" must be an object")
        role = properties.get("role")
        if role is None:
            raise fail(f"{where}: no properties.role (expected one of {', '.join(ROLES)})")
        if role not in ROLES:
            raise fail(f"{where}: unknown role {role!r} (expected one of {', '.join(ROLES)})")
        geometry = _geometry(feature.get("geometry"), where, fail)
        if role == "wall":
            if geometry.geom_type not in WALL_TYPES:
                raise fail(f"{where}: a wall must be one of {', '.join(WALL_TYPES)}, "
                           f"got {geometry.geom_type}")
            walls.append(_solid(geometry))
        else:
            if geometry.geom_type != "LineString":
                raise fail(f"{where}: the path must be a LineString, got {geometry.geom_type}")
            paths.append((index, properties, geometry))

    if not paths:
        raise fail("no feature with role \"path\" (the robot needs one path to drive)")
    if len(paths) > 1:
        indices = ", ".join(str(i) for i, _, _ in paths)
        raise fail(f"{len(paths)} features with role \"path\" (features {indices}); "
                   "expected exactly one")
    if not walls:
        raise fail("no feature with role \"wall\" (the laser would see nothing)")

    path_index, path_properties, path_line = paths[0]
    waypoints = _waypoints(path_line, f"feature {path_index} (path)", fail)
    speed = _speed(path_properties.get("speed", DEFAULT_SPEED), path_index, fail)
    laps = _laps(path_properties.get("laps", DEFAULT_LAPS), path_index, fail)

    merged = shapely.unary_union(walls)
    if merged.geom_type not in ("Polygon", "MultiPolygon"):
        # unary_union of areas is always areal; an empty result means degenerate walls.
        raise fail("the walls enclose no area")
    route = LineString(waypoints)
    if merged.intersects(route):
        hit = merged.intersection(route)
        x, y = hit.representative_point().coords[0]
        raise fail(f"feature {path_index} (path) runs into a wall near ({x:.3f}, {y:.3f})")

    closed = bool(np.hypot(*(waypoints[-1] - waypoints[0])) <= _SAME_POINT)
    if closed:
        waypoints[-1] = waypoints[0]
    label = name if name is not None else str(document.get("name") or source)
    return World(
        source=source, name=label, walls=merged, edges=wall_edges(merged), path=waypoints,
        speed=speed, laps=laps, closed=closed,
    )


def wall_edges(walls: BaseGeometry) -> np.ndarray:
    """The ``(E, 2, 2)`` boundary edges of areal ``walls`` (exteriors and holes), m.

    Zero-length edges are dropped; collinear edges are kept (the ray caster does not mind).
    """
    polygons = list(walls.geoms) if isinstance(walls, MultiPolygon) else [walls]
    chunks = []
    for polygon in polygons:
        for ring in (polygon.exterior, *polygon.interiors):
            coords = np.asarray(ring.coords, dtype=float)
            segments = np.stack((coords[:-1], coords[1:]), axis=1)
            lengths = np.hypot(*(segments[:, 1] - segments[:, 0]).T)
            chunks.append(segments[lengths > _SAME_POINT])
    if not chunks:
        return np.zeros((0, 2, 2))
    return np.concatenate(chunks, axis=0)


def is_free(world: World, points_world: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: True where ``(N, 2)`` world points lie outside every wall."""
    points_world = np.asarray(points_world, dtype=float).reshape(-1, 2)
    inside = shapely.covers(world.walls, shapely.points(points_world))
    return ~np.asarray(inside, dtype=bool)


def _geometry(raw: Any, where: str, fail) -> BaseGeometry:
    if not isinstance(raw, dict) or "type" not in raw:
        raise fail(f"{where}: no GeoJSON geometry")
    try:
        geometry = shape(raw)
    except Exception as error:  # shapely raises several types for malformed coordinates
        raise fail(f"{where}: invalid {raw.get('type')} geometry: {error}") from error
    if geometry.is_empty:
        raise fail(f"{where}: empty {geometry.geom_type} geometry")
    coords = shapely.get_coordinates(geometry)
    if not np.all(np.isfinite(coords)):
        raise fail(f"{where}: non-finite coordinates in the {geometry.geom_type}")
    if not geometry.is_valid:
        raise fail(f"{where}: invalid {geometry.geom_type} geometry: {explain_validity(geometry)}")
    return geometry


def _solid(geometry: BaseGeometry) -> BaseGeometry:
    """The area a wall occupies: polygons as they are, lines buffered to a thin wall."""
    if geometry.geom_type in ("LineString", "MultiLineString"):
        return geometry.buffer(
            THIN_WALL_THICKNESS / 2.0, cap_style="square", join_style="mitre", mitre_limit=10.0
        )
    return geometry


def _waypoints(line: LineString, where: str, fail) -> np.ndarray:
    coords = np.asarray(line.coords, dtype=float)[:, :2]
    # Repeated waypoints carry no direction; drop them (the closing point of a loop stays).
    keep = np.ones(len(coords), dtype=bool)
    keep[1:] = np.hypot(*np.diff(coords, axis=0).T) > _SAME_POINT
    coords = coords[keep]
    if len(coords) < 2:
        raise fail(f"{where}: needs at least two distinct waypoints")
    return coords


def _speed(value: Any, index: int, fail) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value <= 0:
        raise fail(f"feature {index} (path): properties.speed must be a positive number "
                   f"(m per step), got {value!r}")
    return float(value)


def _laps(value: Any, index: int, fail) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise fail(f"feature {index} (path): properties.laps must be a positive integer, "
                   f"got {value!r}")
    return int(value)


def polygon_rings(region: BaseGeometry) -> list[np.ndarray]:
    """Every boundary ring of a polygonal region as ``(M, 2)`` vertices without the closing
    repeat, oriented so the region lies on the left of the direction of travel."""
    polygons = list(region.geoms) if isinstance(region, MultiPolygon) else [region]
    rings = []
    for polygon in polygons:
        oriented = orient(polygon, sign=1.0)
        for ring in (oriented.exterior, *oriented.interiors):
            rings.append(np.asarray(ring.coords, dtype=float)[:-1, :2])
    return rings


def free_region(world: World, margin: float = 10.0) -> tuple[Polygon, Polygon]:
    """The free-space region the path lies in, and the artificial frame around the world.

    The region is the complement of the walls inside their bounding box grown by ``margin``
    (m); of its connected components, the one containing the path's first point (a polygon,
    possibly with holes). The frame is that grown bounding box: where the region's boundary
    runs along it, the world is open and there is no wall.
    """
    xmin, ymin, xmax, ymax = world.walls.union(LineString(world.path)).bounds
    frame = shapely.box(xmin - margin, ymin - margin, xmax + margin, ymax + margin)
    free = frame.difference(world.walls)
    start = Point(world.path[0])
    components = list(free.geoms) if isinstance(free, MultiPolygon) else [free]
    for component in components:
        if component.covers(start):
            return component, frame
    raise WorldFormatError(world.source, "the path's first point is not in free space")
