"""Map joining in the pipeline (``ekf.local_map_features``): a simulated run on local maps
against the truth and against the same run on one global map."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from vorslam.config import Config, resolve_config, with_overrides
from vorslam.errors import ConfigError
from vorslam.evaluate.association import label_observations
from vorslam.geometry import wrap_angle
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate

STEPS = 150


@pytest.fixture(scope="module")
def square_room(worlds_dir):
    return simulate(load_world(worlds_dir / "square_room.geojson"), 7, steps=STEPS)


def run(sim, overrides: dict, order: str = "sequential"):
    config = with_overrides(Config(), {"pipeline.method": "oracle", "ekf.map_joining": order,
                                       "backend.kind": "ekf", **overrides})
    corners = sim.corners

    def oracle(step, xy):
        return label_observations(np.full(len(xy), step), xy, sim.poses_true, corners.xy,
                                  corners.ids)

    slam = SLAM(config, simulated=True, oracle=oracle)
    records = [slam.step(scan) for scan in sim.scans]
    mid_run_table = slam.feature_table()
    slam.finish()
    return slam, records, mid_run_table


@pytest.mark.parametrize("order", ["sequential", "tree"])
def test_local_maps_join_into_one_map_of_the_true_corners(square_room, order) -> None:
    slam, records, mid_run = run(square_room, {"ekf.local_map_features": 5}, order)
    assert slam.counters["local_maps_closed"] >= 4
    corners = square_room.corners.features
    table = slam.feature_table()
    labels = np.array([slam.features[int(i)].label for i in table["ids"]])
    # Every true corner seen is in the joined map once.
    assert len(set(labels.tolist())) == len(labels) == len(corners)
    # The features are where the corners are, within their joint covariance.
    idx = np.concatenate([3 + 3 * slam.ekf.slot(int(i)) + np.arange(3) for i in table["ids"]])
    err = slam.ekf.x[idx] - corners[labels].ravel()
    err[2::3] = wrap_angle(err[2::3])
    assert err @ np.linalg.solve(slam.ekf.P[np.ix_(idx, idx)], err) < chi2.ppf(0.99, len(idx))
    # The covariance of the whole joined map stays SPD.
    np.linalg.cholesky(slam.ekf.P)
    # Dense maps: only the surviving features have one, and no point was lost.
    assert set(slam.local_maps.ids()) <= set(int(i) for i in table["ids"])
    assert slam.local_maps.total_count() == slam.local_maps.stats["integrated"]
    # The map read before the end (the open local map joined on the fly) is the same map.
    assert len(mid_run["ids"]) == len(corners)


def test_recorded_poses_are_world_poses_consistent_with_the_truth(square_room) -> None:
    _, records, _ = run(square_room, {"ekf.local_map_features": 5})
    _, full_records, _ = run(square_room, {})
    poses = np.array([r.pose for r in records])
    full = np.array([r.pose for r in full_records])
    truth = square_room.poses_true
    for estimate in (poses, full):
        err = estimate - truth
        err[:, 2] = wrap_angle(err[:, 2])
        assert np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)) < 0.05
    err = poses - truth
    err[:, 2] = wrap_angle(err[:, 2])
    nees = [e @ np.linalg.solve(r.pose_covariance, e) for e, r in zip(err[1:], records[1:],
                                                                      strict=True)]
    # One run: the mean NEES over its steps is inside chi2(3 K)/K's 99.9 % bound.
    assert np.mean(nees) < chi2.ppf(0.999, 3 * len(nees)) / len(nees)


def test_distance_closes_local_maps(square_room) -> None:
    slam, records, _ = run(square_room, {"ekf.local_map_distance": 1.0})
    travelled = np.sum(np.hypot(*np.diff(square_room.poses_odometry[:, :2], axis=0).T))
    assert slam.counters["local_maps_closed"] >= int(travelled / 1.0)


def test_map_joining_with_the_graph_back_end_is_a_clear_error() -> None:
    config = with_overrides(Config(), {"backend.kind": "graph", "ekf.local_map_features": 20})
    with pytest.raises(ConfigError, match="backend.kind"):
        SLAM(config, simulated=True)


def test_set_works_under_the_paper_preset() -> None:
    config = resolve_config("paper", ["ekf.local_map_features=30", "ekf.map_joining=tree"])
    assert config.ekf.local_map_features == 30 and config.ekf.map_joining == "tree"
    assert config.pipeline.method == "vorslam"
    with pytest.raises(Exception, match="local_map_features"):
        resolve_config("paper", ["ekf.local_map_features=-1"])


def test_bounded_joined_maps_in_the_pipeline(square_room) -> None:
    # Joined maps of at most 6 features: the room's corners end in a chain of joined maps
    # whose table has every corner where it is, within its marginal covariance.
    slam, records, _ = run(square_room, {"ekf.local_map_features": 3,
                                         "ekf.join_max_features": 6})
    assert slam.joiner is not None and len(slam.joiner.maps) >= 2
    table = slam.feature_table()
    assert slam.num_features == len(table["ids"])
    corners = square_room.corners.features
    labels = np.array([slam.features[int(i)].label for i in table["ids"]])
    assert set(labels.tolist()) == set(range(len(corners)))
    err = table["features"] - corners[labels]
    err[:, 2] = wrap_angle(err[:, 2])
    z2 = (err / table["std"]) ** 2
    assert z2.mean() < chi2.ppf(0.999, z2.size) / z2.size
    assert set(slam.local_maps.ids()) <= set(int(i) for i in table["ids"])
