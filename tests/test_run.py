"""``vorslam run`` and ``vorslam eval`` end to end on simulated logs: files, formats, truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vorslam.cli.eval import evaluate_run_truth
from vorslam.cli.main import main
from vorslam.config import Config, with_overrides
from vorslam.evaluate.association import label_observations
from vorslam.io.results import ASSOCIATION_COLUMNS, read_csv_columns
from vorslam.io.tum import read_tum
from vorslam.pipeline import SLAM
from vorslam.runner import run_log
from vorslam.sim import load_world, simulate, write_simulation

RUN_FILES = ("trajectory.tum", "pose_covariance.csv", "features.csv", "associations.csv",
             "config.toml", "summary.json", "local_maps.npz", "cells.geojson", "map.pgm",
             "map.yaml")


@pytest.fixture(scope="module")
def room_sim(tmp_path_factory, worlds_dir):
    out = tmp_path_factory.mktemp("room")
    sim = simulate(load_world(worlds_dir / "square_room.geojson"), 3)
    write_simulation(sim, out)
    return out, sim


@pytest.mark.parametrize("method", ["nn", "jcbb"])
def test_run_writes_every_file_in_the_contract_formats(room_sim, tmp_path, method) -> None:
    sim_dir, sim = room_sim
    out = tmp_path / method
    assert main(["run", str(sim_dir / "log.clf"), "-o", str(out), "--method", method,
                 "--quiet"]) == 0
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    trajectory = read_tum(out / "trajectory.tum")
    assert len(trajectory) == len(sim)
    truth = read_tum(sim_dir / "groundtruth.tum")
    assert trajectory.stamps == truth.stamps  # the log's timestamps, verbatim
    header = (out / "associations.csv").read_text().splitlines()[0].split(",")
    assert tuple(header[:11]) == ASSOCIATION_COLUMNS
    cols = read_csv_columns(out / "associations.csv")
    assert set(cols["decision"]) <= {"matched", "new", "rejected"}
    features = read_csv_columns(out / "features.csv")
    assert set(features["kind"]) <= {"concave", "convex"}
    new_ids = {int(c) for c, d in zip(cols["chosen"], cols["decision"], strict=True)
               if d == "new"}
    assert new_ids == {int(i) for i in features["id"]}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == method and summary["scans"] == len(sim)
    assert not summary["interrupted"]
    assert summary["icp"] == {"attempted": 0, "succeeded": 0, "failures": {}}
    assert summary["real_time_factor"] > 0
    npz = np.load(out / "local_maps.npz")
    assert set(npz.files) == {f"f{i}" for i in new_ids}


def test_eval_against_truth(room_sim, tmp_path, capsys) -> None:
    sim_dir, _ = room_sim
    out = tmp_path / "run"
    assert main(["run", str(sim_dir / "log.clf"), "-o", str(out), "--method", "nn",
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", str(out), "--truth", str(sim_dir)]) == 0
    text = capsys.readouterr().out
    assert "ATE" in text and "precision" in text
    report = json.loads((out / "eval.json").read_text())
    ate = report["truth"]["trajectory"]["ate_rmse_m"]
    assert 0 <= ate < 0.2, "a small room with good odometry is mapped within 20 cm"
    assert report["truth"]["association"]["precision"] > 0.95


def test_stop_after_keeps_log_indices(room_sim, tmp_path) -> None:
    sim_dir, _ = room_sim
    out = tmp_path / "short"
    assert main(["run", str(sim_dir / "log.clf"), "-o", str(out), "--stop-after", "10",
                 "--method", "nn", "--quiet"]) == 0
    assert len(read_tum(out / "trajectory.tum")) == 10
    steps = {int(s) for s in read_csv_columns(out / "associations.csv")["step"]}
    assert steps <= set(range(10))


def test_oracle_association_is_exact(room_sim, tmp_path) -> None:
    """With the oracle every accepted association is right: this checks the evaluation's
    labelling and the pipeline's bookkeeping against each other."""
    sim_dir, sim = room_sim
    corners = sim.corners

    def oracle(step, xy):
        return label_observations(np.full(len(xy), step), xy, sim.poses_true, corners.xy,
                                  corners.ids)

    config = with_overrides(Config(), {"pipeline.method": "oracle"})
    run_log(sim_dir / "log.clf", tmp_path / "oracle", config, oracle=oracle)
    result = evaluate_run_truth(tmp_path / "oracle", sim_dir).association
    assert result.wrong == 0 and result.duplicate_features == 0
    assert result.recall == 1.0


def test_method_oracle_needs_truth() -> None:
    with pytest.raises(ValueError, match="oracle"):
        SLAM(with_overrides(Config(), {"pipeline.method": "oracle"}))


def test_eval_errors_name_the_missing_file(tmp_path, capsys) -> None:
    (tmp_path / "run").mkdir()
    assert main(["eval", str(tmp_path / "run"), "--truth", str(tmp_path)]) == 1
    assert "trajectory.tum" in capsys.readouterr().err
