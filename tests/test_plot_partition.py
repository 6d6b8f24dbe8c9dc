"""Properties of the figures a user looks at: a long map in panels of one scale, feature
ids that never run into each other, bisector arrows sized to the map, and concave/convex
drawn alike in every figure."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from matplotlib.collections import PathCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.quiver import Quiver

from vorslam.io.runs import FeatureTable, RunMaps
from vorslam.plot.partition import (
    ARROW_OF_EXTENT,
    ARROW_WIDTH,
    PANEL_ASPECT,
    _renderer,
    partition_figure,
)
from vorslam.plot.style import KIND_COLOURS


def make_run(features: np.ndarray, kinds: list[str] | None = None,
             trajectory: np.ndarray | None = None, cells: dict | None = None) -> RunMaps:
    n = len(features)
    table = FeatureTable(np.arange(n, dtype=np.int64) + 100, features,
                         kinds or ["concave"] * n, np.full(n, 1.57), np.full((n, 3), 0.01))
    if trajectory is None:
        trajectory = features[:, :2].mean(axis=0)[None, :].repeat(2, axis=0)
    return RunMaps(table, np.c_[trajectory, np.zeros(len(trajectory))], {}, cells, ())


def corridor(length: float = 45.0, pitch: float = 0.15) -> RunMaps:
    """Two walls 3 m apart, a corner every ``pitch`` m on each (a look-alike corridor)."""
    x = np.arange(0.0, length, pitch)
    features = np.concatenate([np.c_[x, np.full_like(x, 1.5), np.full_like(x, -np.pi / 2)],
                               np.c_[x, np.full_like(x, -1.5), np.full_like(x, np.pi / 2)]])
    trajectory = np.c_[np.linspace(0.0, length, 50), np.zeros(50)]
    # no cell outlines (an empty cells.geojson): the diagram is not what these tests look at
    return make_run(features, trajectory=trajectory, cells={})


def panels(fig: Figure) -> list:
    return [ax for ax in fig.axes if ax.get_xlabel()]


def id_labels(ax) -> list:
    return [t for t in ax.texts if (t.get_gid() or "").startswith("id_")]


def in_view(ax, xy: np.ndarray) -> np.ndarray:
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    return (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)


def test_a_long_map_is_cut_into_panels_of_one_scale() -> None:
    run = corridor()
    fig = partition_figure(run, ids="none")
    axes = panels(fig)
    assert len(axes) > 1
    spans = [(np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim())) for ax in axes]
    for width, height in spans:
        assert width <= PANEL_ASPECT * height + 1.0 + 1e-9  # 1 m of overlap
        assert width == pytest.approx(spans[0][0]) and height == pytest.approx(spans[0][1])
    # together the panels show every feature
    xy = run.features.features_world[:, :2]
    seen = np.zeros(len(xy), dtype=bool)
    for ax in axes:
        seen |= in_view(ax, xy)
    assert seen.all()
    # a compact map stays one panel
    room = make_run(np.array([[0.0, 0.0, 0.8], [4.0, 0.0, 2.4], [4.0, 4.0, -2.4],
                              [0.0, 4.0, -0.8]]))
    assert len(panels(partition_figure(room))) == 1


def test_ids_are_written_only_where_they_do_not_run_into_each_other() -> None:
    run = corridor(length=24.0, pitch=0.06)
    xy = run.features.features_world[:, :2]
    fig = partition_figure(run)  # ids="legible"
    renderer = _renderer(fig)
    written = omitted = 0
    for ax in panels(fig):
        boxes = [t.get_window_extent(renderer) for t in id_labels(ax)]
        assert boxes, "a panel without any id"
        for a, b in itertools.combinations(boxes, 2):
            assert not a.overlaps(b), "two ids run into each other"
        written += len(boxes)
        omitted += int(in_view(ax, xy).sum()) - len(boxes)
    # 6 cm apart at this scale is closer than an id is wide: some ids must go, not all
    assert omitted > 0 and written > 0.2 * (written + omitted)
    # --ids: every feature of every panel is labelled
    fig = partition_figure(run, ids="all")
    for ax in panels(fig):
        labelled = sorted(int(t.get_gid()[3:]) for t in id_labels(ax))
        assert labelled == sorted(run.features.ids[in_view(ax, xy)].tolist())
    assert not any(id_labels(ax) for ax in panels(partition_figure(run, ids="none")))


def test_a_map_without_features_still_draws() -> None:
    run = make_run(np.zeros((0, 3)), trajectory=np.c_[np.linspace(0.0, 3.0, 5), np.zeros(5)])
    (ax,) = panels(partition_figure(run))
    assert not id_labels(ax) and ax.get_lines()  # the trajectory, no ids


def test_ids_of_features_far_apart_are_all_written() -> None:
    room = make_run(np.array([[0.0, 0.0, 0.8], [4.0, 0.0, 2.4], [4.0, 4.0, -2.4],
                              [0.0, 4.0, -0.8], [2.0, 2.0, 0.0]]))
    (ax,) = panels(partition_figure(room))
    assert len(id_labels(ax)) == 5


def arrow_lengths(fig: Figure) -> np.ndarray:
    quivers = [c for ax in panels(fig) for c in ax.collections if isinstance(c, Quiver)]
    assert quivers
    return np.concatenate([np.hypot(q.U, q.V) for q in quivers])


def test_bisector_arrows_scale_with_the_map() -> None:
    layout = np.array([[0.0, 0.0, 0.8], [6.0, 0.0, 2.4], [6.0, 5.0, -2.4], [0.0, 5.0, -0.8],
                       [3.0, 2.5, 1.0]])
    for scale in (1.0, 20.0):  # a room, and a 120 m map (the arrows must not stay room-sized)
        features = layout.copy()
        features[:, :2] *= scale
        fig = partition_figure(make_run(features), ids="none")
        (ax,) = panels(fig)
        view = max(np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()))
        np.testing.assert_allclose(arrow_lengths(fig) / view, ARROW_OF_EXTENT, rtol=1e-9)
        # and the heads follow: the shaft is drawn in metres, a share of the arrow
        (quiver,) = [c for c in ax.collections if isinstance(c, Quiver)]
        assert quiver.units == "xy"
        assert quiver.width == pytest.approx(ARROW_WIDTH * ARROW_OF_EXTENT * view)
    # every panel of a long map has arrows of one length, a small share of the panel
    fig = partition_figure(corridor(), ids="none")
    views = [max(np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim())) for ax in panels(fig)]
    np.testing.assert_allclose(arrow_lengths(fig), ARROW_OF_EXTENT * views[0], rtol=1e-9)
    assert ARROW_OF_EXTENT <= 0.05


def facecolour_of(ax, word: str) -> tuple:
    for c in ax.collections:
        if isinstance(c, PathCollection) and word in (c.get_label() or ""):
            return tuple(np.round(c.get_facecolor()[0], 6))
    raise AssertionError(f"no {word} markers drawn")


def test_concave_and_convex_look_the_same_in_every_figure(worlds_dir) -> None:
    import segmentation
    from vorslam.plot.scan import scan_figure
    from vorslam.plot.world import draw_corners
    from vorslam.sim import load_world, simulate

    expected = {kind: tuple(np.round(to_rgba(colour), 6)) for kind, colour in
                KIND_COLOURS.items()}
    assert expected["concave"] != expected["convex"]
    # the world figure's true corners
    world = load_world(worlds_dir / "square_room.geojson")
    ax = Figure().add_subplot()
    draw_corners(ax, world.corners)
    # one scan of the square room (room corners and the pillar's): the scan figure
    sim = simulate(world, 2, steps=5)
    extraction = segmentation.extract(sim.scans[0])
    assert {"concave", "convex"} <= set(extraction.corners.kind)
    scan_ax = scan_figure(extraction).axes[0]
    # the partition figure's features
    run = make_run(np.array([[0.0, 0.0, 0.8], [4.0, 0.0, 2.4], [2.0, 2.0, 0.0]]),
                   kinds=["concave", "concave", "convex"])
    (part_ax,) = panels(partition_figure(run, ids="none"))
    for kind in ("concave", "convex"):
        for axes in (ax, scan_ax, part_ax):
            assert facecolour_of(axes, kind) == expected[kind], (kind, axes)


def test_the_process_log_example_figure_says_what_it_shows() -> None:
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "process_log.py"
    spec = importlib.util.spec_from_file_location("process_log_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    table = {"ids": np.array([3, 4]), "features": np.array([[0.0, 0.0, 0.8], [2.0, 0.0, 2.4]]),
             "kind": np.array(["concave", "convex"])}
    poses = np.c_[np.linspace(0, 2, 10), np.ones(10), np.zeros(10)]
    fig = module.map_figure("intel.clf", "nn", poses, table, np.array([[0.0, 1.0]]))
    (ax,) = fig.axes
    assert "intel.clf" in ax.get_title() and "10 scans" in ax.get_title()
    assert "[m]" in ax.get_xlabel() and "[m]" in ax.get_ylabel()
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("concave" in t for t in labels) and any("convex" in t for t in labels)
    for kind in ("concave", "convex"):
        assert facecolour_of(ax, kind) == tuple(np.round(to_rgba(KIND_COLOURS[kind]), 6))
