"""The examples a new user copies run headless (small inputs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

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
