"""Local maps built by the SLAM pipeline on the arched corridor, against the true walls."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from vorslam.config import Config, with_overrides
from vorslam.evaluate.association import label_observations
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate
from vorslam.voronoi import nearest_feature


def run(sim, method: str, **overrides) -> SLAM:
    corners = sim.corners

    def oracle(step, xy):
        return label_observations(np.full(len(xy), step), xy, sim.poses_true, corners.xy,
                                  corners.ids)

    config = with_overrides(Config(), {"pipeline.method": method, **overrides})
    slam = SLAM(config, simulated=True, oracle=oracle)
    for scan in sim.scans:
        slam.step(scan)
    slam.finish()
    return slam


def own_cell_fraction(slam: SLAM) -> tuple[float, np.ndarray, np.ndarray]:
    """Share of local-map points (weighted by count) lying in their own feature's cell;
    also the voxel means ``(V, 2)`` (world frame) and their counts ``(V,)``."""
    features, ids = slam.ekf.features(), slam.ekf.ids
    points, owners = slam.local_maps.all_world_points(features, ids)
    counts = np.concatenate([slam.local_maps.counts(int(i)) for i in ids
                             if int(i) in slam.local_maps])
    cell_owner = ids[nearest_feature(points, features[:, :2])]
    return float(np.sum(counts[cell_owner == owners]) / counts.sum()), points, counts


@pytest.fixture(scope="module")
def corridor(worlds_dir):
    return load_world(worlds_dir / "arched_corridor.geojson")


@pytest.mark.slow
def test_oracle_and_true_poses_give_maps_on_the_walls(corridor) -> None:
    # Odometry without noise and a filter that knows it: the robot poses are the true ones,
    # so what is tested is the local maps (partition, frames, voxel means, cells).
    sim = simulate(corridor, 5, noise="none")
    slam = run(sim, "oracle", **{"ekf.motion_model": "constant", "ekf.q_xy": 1e-5,
                                 "ekf.q_theta": 1e-6})
    fraction, points, counts = own_cell_fraction(slam)
    assert fraction >= 0.99
    distance = shapely.distance(corridor.walls.boundary, shapely.points(points))
    assert len(points) > 5000
    # The mean over the laser points the maps hold: each point is represented by its
    # voxel's mean. (Per voxel, unweighted, the sparse voxels of single far returns
    # dominate: one return at 3-4 m is off by the sensor's 3-4 cm whatever the map does.)
    mean_distance = float(np.sum(distance * counts) / counts.sum())
    assert mean_distance < 0.02, f"mean distance to the walls {mean_distance:.4f} m"


@pytest.mark.slow
def test_nn_with_estimated_poses_keeps_points_in_their_cells(corridor) -> None:
    sim = simulate(corridor, 6, noise="default")
    slam = run(sim, "nn")
    fraction, _, _ = own_cell_fraction(slam)
    assert fraction >= 0.99


def test_retracted_associations_take_their_points_out_of_the_local_maps(corridor) -> None:
    """The final solve retracts corner factors (seed 1, 300 steps: 7); the points those
    associations added leave the local maps: the maps then hold what was integrated less
    what was taken out, and most of the kept points are found (a transfer may have merged
    some into another voxel)."""
    sim = simulate(corridor, 1, steps=300)
    slam = run(sim, "nn", **{"loops.enabled": False})
    stats = slam.local_maps.stats
    assert len(slam.retracted_associations()) > 0
    assert stats["retracted"] > 0
    assert stats["retracted"] >= 0.75 * (stats["retracted"] + stats["retracted_not_found"])
    assert slam.local_maps.total_count() == (stats["integrated"] - stats["retracted"]
                                             - stats["dropped_on_remove"])
    assert slam.local_maps.kept_points() == 0  # released after the final solve
    kept = with_overrides(Config(), {"pipeline.method": "nn", "loops.enabled": False,
                                     "backend.retract_chi2": 0.0})
    none = SLAM(kept, simulated=True)
    for scan in sim.scans[:50]:
        none.step(scan)
    assert none.local_maps.kept_points() == 0  # nothing kept when nothing can be retracted
