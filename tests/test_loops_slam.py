"""Loop closure inside the SLAM pipeline (docs/method.md step 10) on the loop world's two laps.

With laser odometry as the prediction (as on real logs) the filtered trajectory drifts
by about a metre over the first lap; the loop closer's pose graph must close the second
lap against the first and its smoothed trajectory (``trajectory_smoothed.tum``) must be
far closer to the truth than the filtered one. The paper's configuration has no loops.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from vorslam.config import preset, with_overrides
from vorslam.evaluate.trajectory import absolute_trajectory_error
from vorslam.io.logs import open_log
from vorslam.io.tum import read_tum
from vorslam.pipeline import SLAM
from vorslam.runner import _grid_from_poses, run_log
from vorslam.sim import load_world, simulate
from vorslam.sim.simulate import write_simulation


@pytest.fixture(scope="module")
def loop_run(worlds_dir, tmp_path_factory):
    """The loop world's two laps through ``run_log`` (the files of ``vorslam run``)."""
    sim = simulate(load_world(worlds_dir / "loop.geojson"), np.random.default_rng(7),
                   noise="paper")
    folder = tmp_path_factory.mktemp("loop_run")
    paths = write_simulation(sim, folder / "sim")
    config = with_overrides(preset("default"), {"pipeline.method": "nn",
                                                "pipeline.predict_source": "scanmatch"})
    result = run_log(paths["log"], folder / "run", config)
    return sim, result


@pytest.fixture(scope="module")
def loop_slam(loop_run):
    sim, result = loop_run
    poses = read_tum(result.out_dir / "trajectory.tum").poses
    return sim, result.slam, poses


def occupied_on_walls(grid, world, tolerance: float = 0.1) -> float:
    """The fraction of a grid's occupied cells whose centre is within ``tolerance`` (m) of
    the world's true walls."""
    rows, cols = np.nonzero(grid.image == 0)
    height = grid.image.shape[0]
    x = grid.origin[0] + (cols + 0.5) * grid.resolution
    y = grid.origin[1] + (height - rows - 0.5) * grid.resolution
    distance = shapely.distance(world.walls.boundary, shapely.points(x, y))
    return float(np.mean(distance < tolerance))


@pytest.mark.slow
def test_run_writes_the_smoothed_trajectory_and_its_map(loop_run, worlds_dir):
    sim, result = loop_run
    smoothed = read_tum(result.out_dir / "trajectory_smoothed.tum")
    filtered = read_tum(result.out_dir / "trajectory.tum")
    assert list(smoothed.timestamps) == list(filtered.timestamps)
    assert len(smoothed.poses) == len(sim.scans)
    summary = json.loads((result.out_dir / "summary.json").read_text())
    assert summary["map_source"] == "smoothed"
    assert summary["loops"]["events"] == result.slam.registrations["loops"]["events"] >= 5
    # map.pgm is drawn at the smoothed poses: more of its occupied cells lie on the true
    # walls than of the same scans drawn at the filtered poses.
    world = load_world(worlds_dir / "loop.geojson")
    config = result.slam.config
    log = result.out_dir.parent / "sim" / "log.clf"
    indices = result.slam.scan_indices
    map_smoothed = _grid_from_poses(open_log(log), indices, smoothed.poses, config).grid()
    map_filtered = _grid_from_poses(open_log(log), indices, filtered.poses, config).grid()
    on_smoothed = occupied_on_walls(map_smoothed, world)
    on_filtered = occupied_on_walls(map_filtered, world)
    assert on_smoothed > on_filtered + 0.1, (on_smoothed, on_filtered)
    pgm = (result.out_dir / "map.pgm").read_bytes()
    assert pgm.endswith(map_smoothed.image.tobytes())


@pytest.mark.slow
def test_smoothed_trajectory_closes_the_loop(loop_slam):
    sim, slam, filtered = loop_slam
    stats = slam.registrations["loops"]
    assert stats["events"] >= 5, stats
    stamps, smoothed = slam.smoothed_trajectory()
    assert len(stamps) == len(sim.scans) == len(smoothed)
    assert stamps == [str(scan.stamp) for scan in sim.scans]
    before = absolute_trajectory_error(filtered, sim.poses_true).rmse
    after = absolute_trajectory_error(smoothed, sim.poses_true).rmse
    assert after < 0.3 * before, (before, after)
    assert after < 0.2, after


@pytest.mark.slow
def test_loops_reach_the_filter_and_keep_it_consistent(loop_slam):
    _, slam, _ = loop_slam
    stats = slam.registrations["loops"]
    assert stats["applied_to_filter"] + stats["inconsistent_with_filter"] \
        + slam.counters.get("loops_without_anchor", 0) == stats["events"]
    assert stats["applied_to_filter"] >= 1
    covariance = slam.ekf.P
    np.testing.assert_allclose(covariance, covariance.T, atol=1e-12)
    assert np.linalg.eigvalsh(covariance).min() > -1e-9


def test_paper_configuration_has_no_loop_closer(worlds_dir):
    slam = SLAM(preset("paper"), simulated=True)
    assert slam.loops is None
    sim = simulate(load_world(worlds_dir / "loop.geojson"), np.random.default_rng(3),
                   noise="default", steps=20)
    for scan in sim.scans:
        slam.step(scan)
    slam.finish()
    assert slam.smoothed_trajectory() is None
    assert slam.registrations["loops"]["attempted"] == 0
