"""The example plans expand as their comments say, and the NEES summariser agrees with
``vorslam eval`` on the runs of a small version of its plan."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from vorslam.batch.execute import run_in_process
from vorslam.batch.plan import load_plan

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_plans_expand(tmp_path) -> None:
    nees = load_plan(EXAMPLES / "nees_montecarlo.toml", tmp_path / "nees")
    assert len(nees.jobs) == 100 and len(nees.sims) == 50
    seeds = sorted({job.sim.seed for job in nees.jobs})
    assert seeds == list(range(1000, 1050))
    by_variant = {job.variant: dict(job.overrides) for job in nees.jobs}
    assert by_variant["q-sim"]["ekf.q_xy"] == 0.01
    assert by_variant["q-sim"]["ekf.q_theta"] == pytest.approx(np.deg2rad(1.0))
    assert by_variant["q-small"]["ekf.q_xy"] == pytest.approx(0.3 * 0.01)
    assert by_variant["q-small"]["ekf.q_theta"] == pytest.approx(0.3 * np.deg2rad(1.0))
    assert {v["pipeline.method"] for v in by_variant.values()} == {"oracle"}
    sweep = load_plan(EXAMPLES / "sweep_shape_thresholds.toml", tmp_path / "sweep")
    assert len(sweep.jobs) == 81 and len(sweep.sims) == 3
    assert sweep.grid_keys == ["shape.vs_max", "shape.vb_max", "shape.icp_outlier_max"]


@pytest.mark.slow
def test_nees_summariser_matches_the_evaluation(tmp_path, capsys) -> None:
    text = (EXAMPLES / "nees_montecarlo.toml").read_text()
    text = text.replace("seeds = {start = 1000, count = 50}",
                        "seeds = [1000, 1001, 1002]\nsteps = 20")
    plan_path = tmp_path / "nees.toml"
    plan_path.write_text(text)
    out = tmp_path / "out"
    result = run_in_process(load_plan(plan_path, out))
    assert result.count("ok") == 6
    script = load_script("nees_montecarlo")
    for row in result.rows:
        nees = script.job_nees(out / row["job_id"])
        evaluation = json.loads((out / row["job_id"] / "eval.json").read_text())
        assert np.nanmean(nees) == pytest.approx(evaluation["truth"]["consistency"]["nees_mean"],
                                                 rel=1e-12)
    summary = script.summarise(out)
    assert set(summary) == {"q-sim", "q-small"}
    assert summary["q-sim"]["runs"] == 3 and summary["q-sim"]["steps"] == 19
    # Q too small makes the filter over-confident: a larger average NEES.
    assert summary["q-small"]["mean_nees"] > summary["q-sim"]["mean_nees"]
    assert script.main([str(out)]) == 0
    printed = capsys.readouterr().out
    assert "q-sim: 3 runs" in printed and "inside the 95 % band" in printed
