"""The Voronoi partition figure: cells, features, local maps, trajectory, ground truth.

A long map (a corridor) is cut along its long axis into panels of one scale, so features
a pilaster apart stay apart on the page. Feature ids are written only where they do not
run into each other (``ids="legible"``, the default), for every feature (``"all"``) or not
at all (``"none"``). Arrows along each feature's bisector are sized to the map.

Figures are made with :class:`matplotlib.figure.Figure` directly (no ``pyplot``), so
drawing needs no display and leaves no global state behind.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from vorslam.io.runs import RunMaps, SimTruth
from vorslam.mapping import map_bounds
from vorslam.plot.style import kind_colour, kind_marker
from vorslam.voronoi import cell_polygons

CELL_COLOURS = "tab20"
FORMATS = (".png", ".svg", ".pdf")
ID_MODES = ("legible", "all", "none")
ID_FONT_SIZE = 5.0  # pt
PANEL_ASPECT = 3.0  # a panel's long side at most this many times its short side
MAX_PANELS = 6
PANEL_OVERLAP = 1.0  # m shown twice, at the end of one panel and the start of the next
ARROW_OF_EXTENT = 0.02  # arrow length: this share of the panel's long side
ARROW_WIDTH = 0.08  # shaft width as a share of the arrow's length (heads scale with it)

Extent = tuple[float, float, float, float]


def _colour_of(fid: int, cmap) -> tuple:
    # neighbouring ids are usually neighbouring features: stride through the palette so
    # adjacent cells rarely share a colour
    return cmap((fid * 7) % cmap.N)


def bisector_arrow_length(view: Extent) -> float:
    """Length (m) of the bisector arrows drawn in ``view`` ``(xmin, ymin, xmax, ymax)``: a
    fixed share of the view's long side, so that an arrow takes the same room on the page
    in a room and in a campus-sized map."""
    return ARROW_OF_EXTENT * max(view[2] - view[0], view[3] - view[1])


def panel_views(extent: Extent, aspect: float = PANEL_ASPECT,
                max_panels: int = MAX_PANELS) -> list[Extent]:
    """The views ``(xmin, ymin, xmax, ymax)`` a map of ``extent`` is drawn in: one when it
    is compact, else consecutive slices along its long axis, each at most ``aspect`` times
    longer than wide (with at most ``max_panels`` panels) and overlapping by 1 m."""
    x0, y0, x1, y1 = extent
    width, height = x1 - x0, y1 - y0
    along_x = width >= height
    long_side, short_side = (width, height) if along_x else (height, width)
    count = min(max_panels, max(1, math.ceil(long_side / (aspect * max(short_side, 1e-9)))))
    if count == 1:
        return [extent]
    step = long_side / count
    length = min(long_side, step + PANEL_OVERLAP)  # every panel the same length: one scale
    views = []
    for k in range(count):
        start = float(np.clip(k * step - PANEL_OVERLAP / 2, 0.0, long_side - length))
        stop = start + length
        if along_x:
            views.append((x0 + start, y0, x0 + stop, y1))
        else:
            views.append((x0, y0 + start, x1, y0 + stop))
    return views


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
    arrow_length: float | None = None,
    view: Extent | None = None,
    segments: Sequence | None = None,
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
        trajectory: ``(T, >=2)`` estimated robot positions (the run's final trajectory).
        truth_trajectory: ``(T, >=2)`` true robot positions.
        truth_corners: ``(m, >=2)`` true corner positions.
        kinds: ``n`` feature kinds (concave and convex drawn in the colours and markers
            every figure uses, :mod:`vorslam.plot.style`).
        show_ids: write every feature's id beside it (for legible ids only, use
            :func:`draw_feature_ids` after the layout is done, as :func:`partition_figure`
            does).
        arrow_length: length of the ``phi`` arrows, m (default:
            :func:`bisector_arrow_length` of the view).
        view: ``(xmin, ymin, xmax, ymax)`` shown (default: everything drawn).
        segments: the map segments (:class:`vorslam.io.results.SegmentRow`, scan indices
            = rows of ``trajectory``, counted back from its end when the run covered only
            the last scans); with two or more, each segment's trajectory is drawn in its
            own colour, its end marked ✕ and the scan where it was joined ○.
    """
    import matplotlib

    features = np.asarray(features_world, dtype=float).reshape(-1, 3)
    id_list = [int(i) for i in ids]
    cmap = matplotlib.colormaps[CELL_COLOURS]
    local = dict(local_points_world or {})
    extent = map_bounds(features, *local.values(),
                        *(p for p in (trajectory, truth_trajectory, truth_corners)
                          if p is not None), margin=1.0)
    view = extent if view is None else view

    if cells is None:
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
                       label=None if drawn_points else "local maps (colour of their cell)")
            drawn_points = True

    if truth_trajectory is not None and len(truth_trajectory):
        ax.plot(truth_trajectory[:, 0], truth_trajectory[:, 1], "--", color="0.2", lw=1.0,
                zorder=3, label="true trajectory")
    if trajectory is not None and len(trajectory):
        if segments is not None and len(segments) > 1:
            draw_segments(ax, trajectory, segments)
        else:
            ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="tab:green", lw=1.2,
                    zorder=4, label="estimated trajectory (final)")
    if truth_corners is not None and len(truth_corners):
        ax.plot(truth_corners[:, 0], truth_corners[:, 1], "x", color="0.15", ms=4, mew=0.8,
                zorder=5, label="true corners")

    if len(features):
        kind_list = list(kinds) if kinds is not None else [""] * len(features)
        for kind, label in (("concave", "concave features"), ("convex", "convex features"),
                            ("", "features")):
            mask = np.array([k == kind for k in kind_list], dtype=bool)
            if mask.any():
                ax.scatter(features[mask, 0], features[mask, 1], s=16, marker=kind_marker(kind),
                           color=kind_colour(kind), edgecolors="black", linewidths=0.5,
                           zorder=6, label=label)
        length = (arrow_length if arrow_length is not None
                  else bisector_arrow_length(view))
        ax.quiver(features[:, 0], features[:, 1], length * np.cos(features[:, 2]),
                  length * np.sin(features[:, 2]), angles="xy", scale_units="xy", scale=1.0,
                  units="xy", width=ARROW_WIDTH * length, headwidth=3.0, headlength=3.5,
                  headaxislength=3.0, color="black", zorder=7, gid="bisectors")
        if show_ids:
            draw_feature_ids(ax, features, id_list, mode="all")

    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(view[0], view[2])
    ax.set_ylim(view[1], view[3])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_segments(ax: Axes, trajectory: np.ndarray, segments: Sequence) -> None:
    """The trajectory ``(T, >=2)`` (world frame, m) one colour per map segment, each
    segment's last pose marked ✕ (labelled with how it ended) and the pose where it was
    joined ○ (labelled with what joined it)."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    count = len(trajectory)
    # A run continued on a saved map (--map) writes only its own scans: count from the end.
    offset = max(0, max(int(s.last_scan) for s in segments) + 1 - count)
    for k, segment in enumerate(segments):
        first = max(int(segment.first_scan) - offset, 0)
        last = min(int(segment.last_scan) - offset, count - 1)
        if last < first:
            continue
        colour = cmap(k % 10)
        part = trajectory[first:last + 1]
        ax.plot(part[:, 0], part[:, 1], "-", color=colour, lw=1.2, zorder=4,
                gid=f"segment_{segment.segment}",
                label=f"segment {segment.segment}: scans {segment.first_scan}–"
                      f"{segment.last_scan}")
        ax.plot(part[-1, 0], part[-1, 1], "x", color=colour, ms=7, mew=1.6, zorder=8,
                gid=f"segment_{segment.segment}_end",
                label=f"segment {segment.segment} ended ({segment.ended})")
        joined = int(segment.joined_at) - offset
        if segment.joined_by != "not_joined" and 0 <= joined < count:
            ax.plot(trajectory[joined, 0], trajectory[joined, 1], "o", mfc="none",
                    color=colour, ms=8, mew=1.4, zorder=8,
                    gid=f"segment_{segment.segment}_joined",
                    label=f"segment {segment.segment} joined by {segment.joined_by} at "
                          f"scan {segment.joined_at}")


def draw_feature_ids(ax: Axes, features_world: np.ndarray, ids: Sequence[int],
                     mode: str = "legible", fontsize: float = ID_FONT_SIZE,
                     renderer=None) -> list:
    """Write feature ids beside the features ``(n, >=2)`` that lie inside the axes' view,
    on the wall side of each corner (away from its arrow into free space).

    ``mode="all"`` writes every one; ``"legible"`` writes an id only where its text keeps
    clear of every id already written (in id order), judged in the figure's layout as it
    is now (so call it after the layout is done; ``renderer``: one of the figure laid out,
    made here when None); ``"none"`` writes nothing. Returns the text artists written.
    """
    if mode not in ID_MODES:
        raise ValueError(f"ids: expected one of {', '.join(ID_MODES)}, got {mode!r}")
    if mode == "none" or len(ids) == 0:
        return []
    features = np.asarray(features_world, dtype=float).reshape(len(ids), -1)
    (x0, x1), (y0, y1) = sorted(ax.get_xlim()), sorted(ax.get_ylim())
    legible = mode == "legible"
    if legible and renderer is None:
        renderer = _renderer(ax.figure)
    anchors = ax.transData.transform(features[:, :2]) if legible else None
    pixels_per_point = ax.figure.dpi / 72.0
    sizes: dict[int, tuple[float, float]] = {}
    placed = _Boxes()
    texts = []
    for order in np.argsort(np.asarray(ids), kind="stable"):
        x, y = features[order, 0], features[order, 1]
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            continue
        if features.shape[1] >= 3:
            dx, dy = -math.cos(features[order, 2]), -math.sin(features[order, 2])
        else:
            dx, dy = 0.7, 0.7
        ha = "left" if dx > 0.3 else "right" if dx < -0.3 else "center"
        va = "bottom" if dy > 0.3 else "top" if dy < -0.3 else "center"
        label = str(ids[order])
        style = {"fontsize": fontsize, "ha": ha, "va": va, "zorder": 8}
        if legible:
            # The box the label will take, from the size of the widest label of its length
            # (measured once): laying out every label to measure it is most of the cost.
            if len(label) not in sizes:
                probe = ax.annotate("8" * len(label), (x, y), **style)
                extent = probe.get_window_extent(renderer)
                probe.remove()
                sizes[len(label)] = (extent.width, extent.height)
            width, height = sizes[len(label)]
            left = anchors[order, 0] + 4 * dx * pixels_per_point
            bottom = anchors[order, 1] + 4 * dy * pixels_per_point
            left -= {"left": 0.0, "right": width, "center": width / 2}[ha]
            bottom -= {"bottom": 0.0, "top": height, "center": height / 2}[va]
            if not placed.add(left, bottom, left + width, bottom + height):
                continue
        text = ax.annotate(label, (x, y), xytext=(4 * dx, 4 * dy), textcoords="offset points",
                           annotation_clip=True, gid=f"id_{ids[order]}", **style)
        # Labels never move the layout (it was measured before they were written).
        text.set_in_layout(False)
        texts.append(text)
    return texts


class _Boxes:
    """Boxes (display pixels) kept in a grid of buckets, so that testing a new box against
    those placed costs as many tests as boxes nearby, not as boxes placed."""

    BUCKET = 32.0  # px, about two labels
    PAD = 1.0  # px kept clear between two labels

    def __init__(self) -> None:
        self._buckets: dict[tuple[int, int], list[tuple[float, float, float, float]]] = {}

    def add(self, x0: float, y0: float, x1: float, y1: float) -> bool:
        """Place the box unless it comes within ``PAD`` of a placed one; True if placed."""
        keys = [(i, j) for i in range(int(math.floor((x0 - self.PAD) / self.BUCKET)),
                                      int(math.floor((x1 + self.PAD) / self.BUCKET)) + 1)
                for j in range(int(math.floor((y0 - self.PAD) / self.BUCKET)),
                               int(math.floor((y1 + self.PAD) / self.BUCKET)) + 1)]
        for key in keys:
            for a0, b0, a1, b1 in self._buckets.get(key, ()):
                if (x0 < a1 + self.PAD and a0 < x1 + self.PAD and y0 < b1 + self.PAD
                        and b0 < y1 + self.PAD):
                    return False
        for key in keys:
            self._buckets.setdefault(key, []).append((x0, y0, x1, y1))
        return True


def _renderer(fig: Figure):
    """A renderer of ``fig`` laid out as it will be saved (constrained layout done)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    fig.draw_without_rendering()
    return canvas.get_renderer()


def partition_figure(run: RunMaps, truth: SimTruth | None = None, *, ids: str = "legible",
                     show_ids: bool | None = None, title: str | None = None,
                     width: float = 14.0) -> Figure:
    """The partition figure of a run directory read with :func:`vorslam.io.runs.read_run_maps`
    (with the ground truth of its simulation when given).

    The view is the run's own extent (features, final trajectory, local maps); a long map
    is cut into panels (:func:`panel_views`) of one scale, ``width`` inches wide. ``ids``
    is ``legible`` / ``all`` / ``none`` (:func:`draw_feature_ids`); ``show_ids=False`` is
    ``ids="none"``.
    """
    if show_ids is not None and not show_ids:
        ids = "none"
    if ids not in ID_MODES:
        raise ValueError(f"ids: expected one of {', '.join(ID_MODES)}, got {ids!r}")
    local_world = run.local_points_world()
    features = run.features.features_world
    extent = map_bounds(features, run.trajectory, *local_world.values(), margin=1.0)
    views = panel_views(extent)
    along_x = (extent[2] - extent[0]) >= (extent[3] - extent[1])
    spans = [(v[2] - v[0], v[3] - v[1]) for v in views]
    if len(views) == 1:
        fig_width = float(np.clip(spans[0][0] / 4.0, 6.0, 24.0))
        scale = fig_width / spans[0][0]
        size = (fig_width, float(np.clip(scale * spans[0][1] + 1.2, 3.0, 18.0)))
        rows, cols = 1, 1
    elif along_x:
        scale = width / max(s[0] for s in spans)
        size = (width, float(min(scale * spans[0][1] * len(views) + 1.6, 40.0)))
        rows, cols = len(views), 1
    else:
        scale = width / sum(s[0] for s in spans)
        size = (width, float(min(scale * max(s[1] for s in spans) + 1.6, 40.0)))
        rows, cols = 1, len(views)
    cells = run.cells
    if cells is None:  # once for every panel: the diagram of a long map is costly
        cells = dict(zip(run.features.ids.tolist(), cell_polygons(features, extent),
                         strict=True))
    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, view in zip(axes, views, strict=True):
        draw_partition(
            ax, features, run.features.ids.tolist(), cells=cells,
            local_points_world=local_world, trajectory=run.trajectory,
            truth_trajectory=truth.poses if truth is not None else None,
            truth_corners=(truth.corners.features_world
                           if truth is not None and truth.corners is not None else None),
            kinds=run.features.kinds, show_ids=False,
            arrow_length=bisector_arrow_length(views[0]),
            view=view, segments=run.segments)
    points = sum(len(p) for p in local_world.values())
    fig.suptitle(title or f"Voronoi partition: {len(run.features.ids)} features, "
                          f"{points} local-map points"
                          + (f" (the map cut into {len(views)} panels)" if len(views) > 1
                             else ""))
    handles, labels = axes[0].get_legend_handles_labels()
    # below the axes: over a long corridor a legend inside would hide features
    # as many columns as the figure's width holds (about 2 inches per entry)
    fig.legend(handles, labels, loc="outside lower center",
               ncols=max(1, min(len(labels), int(size[0] / 2.0))), fontsize=7, markerscale=1.5,
               frameon=False)
    if ids != "none":
        renderer = _renderer(fig) if ids == "legible" else None
        for ax in axes:
            draw_feature_ids(ax, features, run.features.ids.tolist(), mode=ids,
                             renderer=renderer)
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
