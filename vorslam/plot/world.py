"""Figures of worlds and simulated runs: walls, path, true corners, one scan's rays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import PathPatch
from matplotlib.path import Path as MplPath

from vorslam.geometry import compose, transform_points
from vorslam.plot.style import KIND_COLOURS, kind_marker

WALL_COLOUR = "0.55"


def _ring_path(rings: list[np.ndarray]) -> MplPath:
    vertices, codes = [], []
    for ring in rings:
        vertices.append(ring)
        codes.append([MplPath.MOVETO] + [MplPath.LINETO] * (len(ring) - 2) + [MplPath.CLOSEPOLY])
    return MplPath(np.concatenate(vertices), np.concatenate(codes))


def draw_walls(ax, walls, colour: str = WALL_COLOUR) -> None:
    """Fill shapely wall polygons (holes left empty) on a matplotlib axes (world frame, m)."""
    from shapely.geometry import MultiPolygon
    from shapely.geometry.polygon import orient

    polygons = list(walls.geoms) if isinstance(walls, MultiPolygon) else [walls]
    for polygon in polygons:
        # Exterior counter-clockwise, holes clockwise: filled right under any fill rule.
        polygon = orient(polygon, sign=1.0)
        rings = [np.asarray(polygon.exterior.coords)]
        rings += [np.asarray(r.coords) for r in polygon.interiors]
        ax.add_patch(PathPatch(_ring_path(rings), facecolor=colour, edgecolor="0.3",
                               linewidth=0.4, zorder=1))


def draw_corners(ax, corners, arrow_length: float = 0.35, size: float = 14.0) -> None:
    """Markers at true corners coloured by kind, with short arrows along ``phi``."""
    for kind, colour in KIND_COLOURS.items():
        mask = np.asarray(corners.kind) == kind
        if not np.any(mask):
            continue
        xy = corners.xy[mask]
        ax.scatter(xy[:, 0], xy[:, 1], s=size, color=colour, marker=kind_marker(kind),
                   zorder=4, label=f"true corners, {kind} ({int(mask.sum())})")
        ax.quiver(xy[:, 0], xy[:, 1], np.cos(corners.phi[mask]), np.sin(corners.phi[mask]),
                  color=colour, angles="xy", scale_units="xy", scale=1.0 / arrow_length,
                  width=0.002, zorder=4)


def draw_world(ax, world, corners: bool = True) -> None:
    """The world: walls filled, the path dashed, and (optionally) the true corners."""
    draw_walls(ax, world.walls)
    ax.plot(world.path[:, 0], world.path[:, 1], ":", color="0.2", linewidth=0.8,
            label="path waypoints", zorder=2)
    if corners:
        draw_corners(ax, world.corners)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_scan(ax, simulation, index: int, max_rays: int = 180) -> None:
    """Scan ``index`` drawn from the true robot pose: rays (every few beams) and hit points."""
    scan = simulation.scans[index]
    laser_world = compose(simulation.poses_true[index], scan.laser_pose)
    points_world = transform_points(laser_world, scan.points_laser())
    step = max(1, len(points_world) // max_rays)
    origin = np.broadcast_to(laser_world[:2], points_world[::step].shape)
    rays = np.stack((origin, points_world[::step]), axis=1)
    ax.add_collection(LineCollection(rays, colors="tab:orange", linewidths=0.4, alpha=0.6,
                                     zorder=3))
    ax.scatter(points_world[:, 0], points_world[:, 1], s=1.5, color="tab:orange", zorder=5,
               label=f"scan {index} ({len(points_world)} returns)")
    ax.plot(*laser_world[:2], marker="o", color="k", markersize=4, zorder=6)


def simulation_figure(simulation, scan_index: int = 100, zoom: float = 6.0) -> Figure:
    """A figure of a simulated run: the whole world with true and odometry paths and true
    corners (top), and a close-up of scan ``scan_index`` with its rays (bottom).

    ``zoom`` is the half width (m) of the close-up. Returns the matplotlib figure.
    """
    world = simulation.world
    index = min(max(scan_index, 0), len(simulation) - 1)
    xmin, ymin, xmax, ymax = world.walls.bounds
    aspect = (ymax - ymin) / max(xmax - xmin, 1e-9)
    width = 14.0
    top_height = max(2.5, min(8.0, width * aspect * 1.6))
    # A bare Figure (no pyplot): no global state, no GUI backend, works headless.
    figure = Figure(figsize=(width, top_height + 6.0))
    overview, closeup = figure.subplots(2, 1, gridspec_kw={"height_ratios": [top_height, 6.0]})
    for ax in (overview, closeup):
        draw_world(ax, world)
        ax.plot(simulation.poses_true[:, 0], simulation.poses_true[:, 1], "-", color="tab:green",
                linewidth=1.0, label="true path", zorder=3)
        ax.plot(simulation.poses_odometry[:, 0], simulation.poses_odometry[:, 1], "-",
                color="tab:purple", linewidth=0.8, label="odometry", zorder=3)
    draw_scan(closeup, simulation, index)
    centre = simulation.poses_true[index, :2]
    closeup.set_xlim(centre[0] - zoom, centre[0] + zoom)
    closeup.set_ylim(centre[1] - zoom / 2.0, centre[1] + zoom / 2.0)
    overview.set_title(f"{world.name}: {len(simulation)} scans, {len(world.corners)} true "
                       f"corners, odometry noise '{simulation.noise.name}'")
    closeup.set_title(f"scan {index} from the true pose")
    for ax in (overview, closeup):
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)
    figure.tight_layout()
    return figure


def save_simulation_figure(simulation, path: str | Path, scan_index: int = 100,
                           dpi: int = 120) -> Path:
    """Draw :func:`simulation_figure` and save it (PNG, or any format matplotlib writes)."""
    figure = simulation_figure(simulation, scan_index)
    path = Path(path)
    figure.savefig(path, dpi=dpi)
    return path
