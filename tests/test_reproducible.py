"""Same input and configuration, same output: two ``vorslam run`` processes on one short
simulated log write byte-identical trajectory, association and feature files.

The two runs are separate processes with different ``PYTHONHASHSEED`` values, so an
iteration over a set or a dict keyed by strings, an unseeded generator or a clock that
leaks into a result shows up as a difference here.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vorslam.sim import load_world, simulate, write_simulation

REPO = Path(__file__).resolve().parents[1]
BYTE_IDENTICAL = ("trajectory.tum", "trajectory_online.tum", "associations.csv", "features.csv",
                  "pose_covariance.csv", "cells.geojson", "map.pgm", "map.yaml", "config.toml")
STEPS = 50


@pytest.fixture(scope="module")
def corridor_log(tmp_path_factory, worlds_dir) -> Path:
    """50 scans of the arched corridor (look-alike pilasters: shape checks and local maps
    are exercised from the first steps)."""
    out = tmp_path_factory.mktemp("corridor")
    write_simulation(simulate(load_world(worlds_dir / "arched_corridor.geojson"), 5,
                              steps=STEPS), out)
    return out / "log.clf"


def _run(log: Path, out: Path, hash_seed: str, *extra: str) -> None:
    env = {**os.environ, "PYTHONHASHSEED": hash_seed, "MPLBACKEND": "Agg",
           "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH"))
                                         if p)}
    done = subprocess.run([sys.executable, "-m", "vorslam", "run", str(log), "-o", str(out),
                           "--quiet", *extra], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("extra", [
    (),                                                  # wheel odometry, shape checks
    pytest.param(("--set", "pipeline.predict_source=scanmatch"),  # laser odometry (kiss-icp)
                 marks=pytest.mark.slow),
], ids=["odometry", "laser-odometry"])
def test_two_runs_write_identical_files(corridor_log, tmp_path, extra) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    _run(corridor_log, first, "1", *extra)
    _run(corridor_log, second, "2", *extra)
    for name in BYTE_IDENTICAL:
        a, b = (first / name).read_bytes(), (second / name).read_bytes()
        assert a == b, f"{name} differs between two runs of the same log and configuration"
    # The runs did something worth comparing: features were made and matched.
    rows = (first / "associations.csv").read_text().splitlines()[1:]
    assert sum(",matched," in row for row in rows) > 100
    assert len((first / "trajectory.tum").read_text().splitlines()) == STEPS
    # local_maps.npz is a zip archive (member timestamps): compare its arrays exactly.
    with np.load(first / "local_maps.npz") as maps_a, np.load(second / "local_maps.npz") as maps_b:
        assert sorted(maps_a.files) == sorted(maps_b.files) and maps_a.files
        for key in maps_a.files:
            np.testing.assert_array_equal(maps_a[key], maps_b[key])
