"""The Voronoi partition figure: cells, features, local maps, trajectory, ground truth.

Figures are made with :class:`matplotlib.figure.Figure` directly (no ``pyplot``), so
drawing needs no display and leaves no global state behind.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from vorslam.io.runs import RunMaps, SimTruth
from vorslam.mapping import map_bounds
from vorslam.voronoi import cell_polygons

CELL_COLOURS = "tab20"
FORMATS = (".png", ".svg", ".pdf")


def _colour_of(fid: int, cmap) -> tuple:
    # neighbouring ids are usually neighbouring features: stride through the palette so
    # adjacent cells rarely share a colour
    return cmap((fid * 7) % cmap.N)


def draw_partition(
    ax: Axes,
    features_world: np.ndarray,
    ids: Sequence[int],
    *,
    cells: Mapping[int, np.ndarray] | None = None,
    local_points_world: Mapping[int, np.ndarray] | None = None,
    trajectory: np.ndarray | None = None,
    truth_trajectory: np.ndarray | None = None,
    truth_corners: np.ndarray | None = None,
    kinds: Sequence[str] | None = None,
    show_ids: bool = True,
    arrow_length: float = 0.3,
) -> None:
    """Draw the partition on ``ax`` (world frame, m, equal aspect).

    Args:
        ax: the axes to draw on.
        features_world: ``(n, 3)`` features ``(x, y, phi)``.
        ids: ``(n,)`` their ids.
        cells: feature id -> ``(K, 2)`` cell outline; computed from the features (clipped
            to the extent of everything drawn) when None.
        local_points_world: feature id -> ``(N, 2)`` local-map points in the world frame,
            drawn in the colour of their cell.
        trajectory: ``(T, >=2)`` estimated robot positions.
        truth_trajectory: ``(T, >=2)`` true robot positions.
        truth_corners: ``(m, >=2)`` true corner positions.
        kinds: ``n`` feature kinds (``concave`` drawn as circles, ``convex`` as diamonds).
        show_ids: write each feature's id beside it.
        arrow_length: length of the ``phi`` arrows, m.
    """
    import matplotlib

    features = np.asarray(features_world, dtype=float).reshape(-1, 3)
    id_list = [int(i) for i in ids]
    cmap = matplotlib.colormaps[CELL_COLOURS]
    local = dict(local_points_world or {})

    if cells is None:
        extent = map_bounds(features, *local.values(),
                            *(p for p in (trajectory, truth_trajectory, truth_corners)
                              if p is not None), margin=1.0)
        cells = dict(zip(id_list, cell_polygons(features, extent), strict=True))

    outlines = [np.vstack([c, c[:1]]) for c in cells.values() if len(c) >= 3]
    if outlines:
        ax.add_collection(LineCollection(outlines, colors="0.55", linewidths=0.6, zorder=1,
                                         label="Voronoi cells"))

    drawn_points = False
    for fid, points in local.items():
        if len(points):
            ax.scatter(points[:, 0], points[:, 1], s=1.5, color=_colour_of(fid, cmap),
                       linewidths=0, zorder=2, rasterized=True, gid=f"local_map_f{fid}",
                       label=None if drawn_points else "local maps")
            drawn_points = True

    if truth_trajectory is not None and len(truth_trajectory):
        ax.plot(truth_trajectory[:, 0], truth_trajectory[:, 1], "--", color="0.2", lw=1.0,
                zorder=3, label="true trajectory")
    if trajectory is not None and len(trajectory):
        ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="tab:red", lw=1.2, zorder=4,
                label="estimated trajectory")
    if truth_corners is not None and len(truth_corners):
        ax.plot(truth_corners[:, 0], truth_corners[:, 1], "x", color="0.15", ms=4, mew=0.8,
                zorder=5, label="true corners")

    if len(features):
        kind_list = list(kinds) if kinds is not None else [""] * len(features)
        for kind, marker, label in (("concave", "o", "concave features"),
                                    ("convex", "D", "convex features"),
                                    ("", "s", "features")):
            mask = np.array([k == kind for k in kind_list], dtype=bool)
            if mask.any():
                ax.scatter(features[mask, 0], features[mask, 1], s=16, marker=marker,
                           facecolors=[_colour_of(i, cmap) for i, m in zip(id_list, mask,
                                                                           strict=True) if m],
                           edgecolors="black", linewidths=0.6, zorder=6, label=label)
        ax.quiver(features[:, 0], features[:, 1], arrow_length * np.cos(features[:, 2]),
                  arrow_length * np.sin(features[:, 2]), angles="xy", scale_units="xy",
                  scale=1.0, width=0.003, color="black", zorder=7)
        if show_ids:
            for fid, f in zip(id_list, features, strict=True):
                ax.annotate(str(fid), (f[0], f[1]), xytext=(3, 3), textcoords="offset points",
                            fontsize=5, zorder=8)

    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def partition_figure(run: RunMaps, truth: SimTruth | None = None, *, show_ids: bool = True,
                     title: str | None = None) -> Figure:
    """The partition figure of a run directory read with :func:`vorslam.io.runs.read_run_maps`
    (with the ground truth of its simulation when given)."""
    local_world = run.local_points_world()
    extent = map_bounds(run.features.features_world, run.trajectory, *local_world.values(),
                        margin=1.0)
    width = float(np.clip((extent[2] - extent[0]) / 4.0, 6.0, 24.0))
    height = float(np.clip(width * (extent[3] - extent[1]) / (extent[2] - extent[0]) + 1.2,
                           3.0, 18.0))
    fig = Figure(figsize=(width, height), layout="constrained")
    ax = fig.add_subplot()
    draw_partition(
        ax, run.features.features_world, run.features.ids.tolist(), cells=run.cells,
        local_points_world=local_world, trajectory=run.trajectory,
        truth_trajectory=truth.poses if truth is not None else None,
        truth_corners=(truth.corners.features_world
                       if truth is not None and truth.corners is not None else None),
        kinds=run.features.kinds, show_ids=show_ids)
    points = sum(len(p) for p in local_world.values())
    ax.set_title(title or f"Voronoi partition: {len(run.features.ids)} features, "
                          f"{points} local-map points")
    handles, labels = ax.get_legend_handles_labels()
    # below the axes: over a long corridor a legend inside would hide features
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 6),
               fontsize=7, markerscale=1.5, frameon=False)
    return fig


def output_paths(target: str | Path) -> list[Path]:
    """The files a figure is saved to: ``target`` itself when its suffix is a known format
    (``.png``, ``.svg``, ``.pdf``), else ``target.png`` and ``target.svg``."""
    target = Path(target)
    if target.suffix.lower() in FORMATS:
        return [target]
    return [target.with_name(target.name + ".png"), target.with_name(target.name + ".svg")]


def save_figure(fig: Figure, paths: Iterable[Path], dpi: int = 200) -> list[Path]:
    """Save ``fig`` to every path (format by suffix); returns the paths written."""
    written = []
    for path in paths:
        fig.savefig(path, dpi=dpi)
        written.append(Path(path))
    return written
