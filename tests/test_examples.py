"""The examples a new user copies run headless (small inputs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data" / "samples" / "square_room"


def run_example(name: str, *args: str, cwd: Path) -> str:
    env = dict(os.environ, MPLBACKEND="Agg", OPENBLAS_NUM_THREADS="1")
    done = subprocess.run([sys.executable, str(REPO / "examples" / name), *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


@pytest.mark.slow
def test_process_log_and_plot_the_map(tmp_path) -> None:
    out = run_example("process_log.py", str(SAMPLE / "log.clf"), "--out", "map.png",
                      "--method", "nn", cwd=tmp_path)
    assert "features" in out and (tmp_path / "map.png").stat().st_size > 10_000


@pytest.mark.slow
def test_plot_a_partition(tmp_path) -> None:
    from vorslam.cli.main import main

    assert main(["run", str(SAMPLE / "log.clf"), "-o", str(tmp_path / "run"), "--method",
                 "nn", "--quiet"]) == 0
    run_example("plot_partition.py", str(tmp_path / "run"), "--truth", str(SAMPLE), "--out",
                "p.png", cwd=tmp_path)
    assert (tmp_path / "p.png").stat().st_size > 10_000


@pytest.mark.slow
def test_association_experiment_on_a_custom_world(tmp_path) -> None:
    out = run_example("custom_world_association.py", "--seeds", "1", "--steps", "40",
                      cwd=tmp_path)
    rows = [line for line in out.splitlines() if line.startswith("| ") and "method" not in line]
    assert {row.split("|")[1].strip() for row in rows} == {"nn", "jcbb", "vorslam"}



@pytest.mark.slow
def test_backend_study_scores_odometry_online_and_final(tmp_path) -> None:
    import csv

    from vorslam.evaluate.trajectory import absolute_trajectory_error
    from vorslam.io.tum import read_tum
    from vorslam.sim import load_world, simulate

    # A world that cannot be loaded fails its own simulation, not the study.
    (tmp_path / "broken.geojson").write_text("{not json", encoding="utf-8")
    args = ["--seeds", "1", "--steps", "60", "--methods", "nn", "vorslam", "--jobs", "2",
            "--out", "study"]
    env = dict(os.environ, MPLBACKEND="Agg", OPENBLAS_NUM_THREADS="1")
    done = subprocess.run([sys.executable, str(REPO / "examples" / "backend_study.py"),
                           "--worlds", "square_room", "broken.geojson", *args], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 1, done.stderr[-2000:]
    out = done.stdout
    assert "- simulate broken-default-s1-n60: WorldFormatError" in out
    assert "- broken-default-s1-n60-default-nn: no simulation" in out
    rows = [line for line in out.splitlines() if line.startswith("| square_room")]
    assert [row.split("|")[4].strip() for row in rows] == ["nn", "vorslam"]
    assert (tmp_path / "study" / "table.md").read_text().strip() == out.strip()
    with open(tmp_path / "study" / "runs.csv", encoding="utf-8") as handle:
        runs = list(csv.DictReader(handle))
    assert len(runs) == 2
    # The errors are those of the files, computed here without the script: the seeded
    # simulation's odometry, and the run's final trajectory, against the truth.
    sim = simulate(load_world(REPO / "data" / "worlds" / "square_room.geojson"), 1, steps=60,
                   noise="default")
    odometry = absolute_trajectory_error(sim.poses_odometry, sim.poses_true).rmse
    for run in runs:
        assert int(run["poses"]) == 60
        assert float(run["odometry_m"]) == pytest.approx(odometry, abs=1e-5)
        final = read_tum(tmp_path / "study" / "runs" / run["run"] / run["final_file"]).poses
        assert float(run["final_m"]) == pytest.approx(
            absolute_trajectory_error(final, sim.poses_true).rmse, rel=1e-9)
        assert 0 < float(run["online_m"]) < 1.0
    # A finished run is not redone: the second invocation only remakes the table.
    scores = sorted((tmp_path / "study" / "runs").glob("*/score.json"))
    stamps = [path.stat().st_mtime_ns for path in scores]
    again = run_example("backend_study.py", "--worlds", "square_room", *args, cwd=tmp_path)
    assert [line for line in again.splitlines() if line.startswith("| square_room")] == rows
    assert [path.stat().st_mtime_ns for path in scores] == stamps


@pytest.fixture(scope="module")
def backend_study():
    """``examples/backend_study.py`` as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("backend_study",
                                                  REPO / "examples" / "backend_study.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up while defined
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.mark.parametrize(("files", "online", "final"), [
    (("trajectory.tum",), "trajectory.tum", "trajectory.tum"),  # EKF only, no loops closed
    (("trajectory.tum", "trajectory_smoothed.tum"), "trajectory.tum",
     "trajectory_smoothed.tum"),  # before the graph back end: the pose graph's answer
    (("trajectory.tum", "trajectory_online.tum"), "trajectory_online.tum",
     "trajectory.tum"),  # the graph back end's contract
])
def test_backend_study_reads_the_online_and_final_files_of_either_contract(
        tmp_path, backend_study, files, online, final) -> None:
    for name in files:
        (tmp_path / name).write_text("", encoding="utf-8")
    assert backend_study.trajectory_files(tmp_path) == (online, final)


@pytest.mark.slow
def test_two_sessions_are_scored_against_one_run(tmp_path) -> None:
    from vorslam.geometry import relative
    from vorslam.io.tum import read_tum

    truth = read_tum(SAMPLE / "groundtruth.tum")
    pairs = [(k, k + 1) for k in range(len(truth.stamps) - 1)]
    delta = relative(truth.poses[[a for a, _ in pairs]], truth.poses[[b for _, b in pairs]])
    with open(tmp_path / "sample.relations", "w", encoding="ascii") as out:
        for (a, b), d in zip(pairs, delta, strict=True):
            out.write(f"{truth.stamps[a]} {truth.stamps[b]} {float(d[0])!r} {float(d[1])!r} "
                      f"0 0 0 {float(d[2])!r}\n")
    out = run_example("two_sessions.py", str(SAMPLE / "log.clf"), "--relations",
                      str(tmp_path / "sample.relations"), "--split", "30", "--out", "work",
                      cwd=tmp_path)
    rows = {line.split("|")[1].strip(): line.split("|")[2:4] for line in out.splitlines()
            if line.startswith("| ") and "trajectory |" not in line}
    # the one run and the two sessions' re-solved trajectory each cover every relation;
    # their errors are the scores of the files the runs wrote
    from vorslam.evaluate.run import evaluate_relations
    from vorslam.io.runs import read_relations

    relations = read_relations(tmp_path / "sample.relations")
    for label, path in (("one run, trajectory.tum", "one_run/trajectory.tum"),
                        ("two sessions, trajectory_sessions.tum",
                         "second/trajectory_sessions.tum")):
        used, error = rows[label]
        assert int(used) == len(pairs)
        run = read_tum(tmp_path / "work" / path)
        expected = evaluate_relations(np.array([float(s) for s in run.stamps]), run.poses,
                                      relations).translational.mean()
        assert float(error.split("±")[0]) == pytest.approx(expected, abs=5e-5)


def test_the_full_length_benchmark_rows_stand_beside_the_published_ones() -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("benchmark_real",
                                                  REPO / "examples" / "benchmark_real.py")
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)

    def row(log: str, seed: int, mean: float, deg: float, method: str = "vorslam") -> dict:
        return {"log": log, "seed": seed, "method": method, "real_time_factor_cpu": 10.0,
                "peak_memory_mb": 400.0 + seed,
                "final": {"error_m": mean, "error_std_m": 0.01, "error_deg": deg,
                          "error_deg_std": 0.5},
                "online": {"error_m": 0.1}}

    rows = [row("intel-full", 0, 0.0201, 0.34), row("csail-full-perturbed", 1, 0.03, 0.6),
            row("csail-full-perturbed", 2, 0.05, 0.8),
            row("csail-full", 0, 0.0317, 0.52, "vorslam-dataset")]
    lines = benchmark.published_table(rows).splitlines()
    intel = next(line for line in lines if line.startswith("| intel-full |"))
    cells = [c.strip() for c in intel.split("|")[1:-1]]
    # ours (one run: mean ± std over the relations), then Hess et al.'s Table II
    assert cells[:7] == ["intel-full", "1", "0.0201 ± 0.0100", "0.34 ± 0.50", "0.1000",
                         "10.0", "400"]
    assert cells[7:] == ["0.0229 ± 0.0239", "0.45 ± 1.34", "0.031", "0.070", "15"]
    copies = next(line for line in lines if line.startswith("| csail-full-perturbed |"))
    cells = [c.strip() for c in copies.split("|")[1:-1]]
    # two seeds: the mean of their means and the range; compared with CSAIL's published row
    assert cells[1:4] == ["2", "0.0400 (0.0300–0.0500)", "0.70 (0.60–0.80)"]
    assert cells[6] == "402" and cells[7] == "0.0319 ± 0.0363"
    # a run with the log's data/configs file says so, beside the same published row
    dataset = next(line for line in lines if line.startswith("| csail-full, "))
    cells = [c.strip() for c in dataset.split("|")[1:-1]]
    assert cells[0] == "csail-full, mit-csail.toml" and cells[2] == "0.0317 ± 0.0100"
    assert cells[7:9] == ["0.0319 ± 0.0363", "0.37 ± 0.37"]
