"""The paper's Fig. 7 from a run directory (``vorslam plot --vsvb``)."""

from __future__ import annotations

import numpy as np

from vorslam.cli.main import main
from vorslam.plot.vsvb import per_step_maximum
from vorslam.sim import load_world, simulate, write_simulation


def test_per_step_maximum_ignores_missing_scores() -> None:
    steps = np.array([0, 0, 1, 2, 2, 2])
    values = np.array([1.0, 3.0, np.nan, 0.5, 2.0, np.nan])
    s, m = per_step_maximum(steps, values)
    assert s.tolist() == [0, 2] and m.tolist() == [3.0, 2.0]


def test_plot_vsvb_writes_both_figures(tmp_path, worlds_dir, monkeypatch, capsys) -> None:
    monkeypatch.setenv("MPLBACKEND", "Agg")
    sim_dir = tmp_path / "sim"
    write_simulation(simulate(load_world(worlds_dir / "square_room.geojson"), 2, steps=30),
                     sim_dir)
    run_dir = tmp_path / "run"
    assert main(["run", str(sim_dir / "log.clf"), "-o", str(run_dir), "--method", "nn",
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["plot", str(run_dir), "--truth", str(sim_dir), "--vsvb",
                 "-o", str(tmp_path / "fig.png")]) == 0
    written = capsys.readouterr().out.split()
    assert str(tmp_path / "fig_vsvb.png") in written
    assert (tmp_path / "fig_vsvb.png").stat().st_size > 10_000


def test_vsvb_marks_nn_wrong_outcomes_and_keeps_the_legend_off_the_axes() -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from vorslam.plot.vsvb import vsvb_figure

    rng = np.random.default_rng(0)
    steps = np.repeat(np.arange(100), 3)
    vs = rng.uniform(0, 5, len(steps))
    vb = rng.uniform(0, 4, len(steps))
    icp = np.where(rng.uniform(size=len(steps)) < 0.3, rng.uniform(0, 0.6, len(steps)), np.nan)
    outcomes = {"accepted": [10], "deferred": [20, 21], "caught": [30, 31, 32]}
    fig = vsvb_figure(steps, vs, vb, icp, {"vs_max": 5.8, "vb_max": 5.1,
                                           "icp_outlier_max": 0.65}, [10, 20, 21, 30, 31, 32],
                      outcomes=outcomes)
    FigureCanvasAgg(fig)
    fig.canvas.draw()
    ax, twin = fig.axes
    legend = fig.legends[0]
    texts = [t.get_text() for t in legend.get_texts()]
    # Each outcome is drawn at its steps and counted in the legend.
    for name, marked in outcomes.items():
        assert any(t.startswith(f"NN wrong, {name}") and t.endswith(f": {len(marked)} steps")
                   for t in texts), texts
        line = next(ln for ln in ax.get_lines() if ln.get_label().startswith(f"NN wrong, {name}"))
        assert line.get_xdata().tolist() == marked
    # The ICP threshold says which axis it is read on, and the legend covers no axes.
    assert "ICP outlier threshold 0.65 (right axis)" in texts
    renderer = fig.canvas.get_renderer()
    box = legend.get_window_extent(renderer)
    for axes in (ax, twin):
        assert not box.overlaps(axes.get_window_extent(renderer))
