"""Loop closure inside the SLAM pipeline (docs/method.md step 10) on the loop world's two laps.

With laser odometry as the prediction (as on real logs) the odometry drifts by metres
over the two laps; the loop closer must close the second lap against the first, and the
factor graph's final answer (``trajectory.tum``) must be closer to the truth than the
online estimate (``trajectory_online.tum``) and the odometry. The paper's configuration
has no loops.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from vorslam.config import preset, with_overrides
from vorslam.evaluate.trajectory import absolute_trajectory_error, align_se2
from vorslam.geometry import compose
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
def test_run_writes_the_final_trajectory_and_its_map(loop_run, worlds_dir):
    sim, result = loop_run
    smoothed = read_tum(result.out_dir / "trajectory.tum")
    filtered = read_tum(result.out_dir / "trajectory_online.tum")
    assert list(smoothed.timestamps) == list(filtered.timestamps)
    assert len(smoothed.poses) == len(sim.scans)
    assert not (result.out_dir / "trajectory_smoothed.tum").exists()
    summary = json.loads((result.out_dir / "summary.json").read_text())
    assert summary["map_source"] == "final"
    backend = summary["backend"]
    assert backend["kind"] == "graph" and backend["nodes"] == len(sim.scans)
    assert backend["factors"]["motion"] == len(sim.scans) - 1
    assert backend["factors"]["loop"] == backend["loops_added"] >= 5
    assert summary["loops"]["events"] == result.slam.registrations["loops"]["events"] >= 5
    # map.pgm is drawn at the final poses: more of its occupied cells lie on the true
    # walls than of the same scans drawn at the online poses.
    world = load_world(worlds_dir / "loop.geojson")
    config = result.slam.config
    log = result.out_dir.parent / "sim" / "log.clf"
    indices = result.slam.scan_indices
    # Each trajectory in the world's frame by its best SE(2) fit (as the ATE is taken): the
    # first scans' heading error turns the whole map, online and final alike.
    aligned = [compose(align_se2(t.poses, sim.poses_true), t.poses) for t in (smoothed, filtered)]
    map_smoothed = _grid_from_poses(open_log(log), indices, aligned[0], config).grid()
    map_filtered = _grid_from_poses(open_log(log), indices, aligned[1], config).grid()
    on_smoothed = occupied_on_walls(map_smoothed, world)
    on_filtered = occupied_on_walls(map_filtered, world)
    assert on_smoothed > on_filtered + 0.1, (on_smoothed, on_filtered)
    assert (result.out_dir / "map.pgm").is_file()


@pytest.mark.slow
def test_final_trajectory_closes_the_loop(loop_run):
    sim, result = loop_run
    slam = result.slam
    stats = slam.registrations["loops"]
    assert stats["events"] >= 5, stats
    stamps, final = slam.final_trajectory()
    assert len(stamps) == len(sim.scans) == len(final)
    assert stamps == [str(scan.stamp) for scan in sim.scans]
    online = read_tum(result.out_dir / "trajectory_online.tum").poses
    odometry = np.array([scan.odometry for scan in sim.scans])
    ate_online = absolute_trajectory_error(online, sim.poses_true).rmse
    ate_odometry = absolute_trajectory_error(odometry, sim.poses_true).rmse
    ate_final = absolute_trajectory_error(final, sim.poses_true).rmse
    assert ate_final < ate_online and ate_final < 0.3 * ate_odometry, (
        ate_final, ate_online, ate_odometry)
    assert ate_final < 0.2, ate_final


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
    assert slam.final_trajectory() is None and slam.back_end is None
    assert slam.registrations["loops"]["attempted"] == 0
