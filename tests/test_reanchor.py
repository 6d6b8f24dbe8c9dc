"""Re-anchoring the EKF from the factor graph (``backend.reanchor``): moving the robot to
the graph's estimate must not move it away from the features it is about to see again,
or they are not found and get mapped twice (duplicate features, lower recall)."""

from __future__ import annotations

import pytest

from vorslam.cli.eval import evaluate_run_truth
from vorslam.cli.main import main
from vorslam.sim import load_world, simulate, write_simulation


@pytest.fixture(scope="module")
def corridor_sim(tmp_path_factory, worlds_dir):
    # 500 steps: the graph's and the filter's estimates part by centimetres only after
    # the first few hundred steps, when duplicates from re-anchoring start.
    out = tmp_path_factory.mktemp("corridor")
    write_simulation(simulate(load_world(worlds_dir / "arched_corridor.geojson"), 1,
                              steps=500), out)
    return out


def association(sim_dir, out, *settings: str):
    """The association accuracy of an ``nn`` run with loops off and ``settings``."""
    args = ["run", str(sim_dir / "log.clf"), "-o", str(out), "--method", "nn", "--quiet",
            "--set", "loops.enabled=false"]
    for setting in settings:
        args += ["--set", setting]
    assert main(args) == 0
    return evaluate_run_truth(out, sim_dir).association


@pytest.mark.slow
def test_graph_back_end_maps_no_more_duplicates_than_the_filter(corridor_sim,
                                                                tmp_path) -> None:
    """With the graph back end and step re-anchoring, the true corners mapped twice are
    as few as with the EKF alone, and recall is not lower (seed 1: 7 duplicates with the
    filter; 68 when only the observed features followed the graph)."""
    filter_alone = association(corridor_sim, tmp_path / "ekf", "backend.kind=ekf")
    graph = association(corridor_sim, tmp_path / "graph")
    assert graph.duplicate_features <= filter_alone.duplicate_features + 3
    assert graph.recall >= filter_alone.recall - 0.01
    assert graph.wrong <= filter_alone.wrong + 2
