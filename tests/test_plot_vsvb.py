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
