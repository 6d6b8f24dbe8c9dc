"""Consistency of the whole filter (simulator, corner extraction, EKF) by Monte Carlo NEES.

Neira's lecture "The scaling problem" (docs/method.md ref. 2) calls it the consistency
problem: with the oracle association and the filter's process noise equal to the
simulator's odometry noise, the robot NEES averaged over Monte Carlo runs must stay inside
its 95 % band; with a process noise that is too small it must not.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from vorslam.config import Config, with_overrides
from vorslam.evaluate.association import label_observations
from vorslam.evaluate.trajectory import pose_nees
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate

RUNS = 50
SIM_SIGMA_XY = 0.01  # the simulator's default odometry noise per step
SIM_SIGMA_THETA = float(np.deg2rad(1.0))


def average_nees(worlds_dir, q_scale: float, runs: int = RUNS) -> np.ndarray:
    """Robot NEES per step averaged over ``runs`` simulations of the square room."""
    world = load_world(worlds_dir / "square_room.geojson")
    config = with_overrides(Config(), {
        "pipeline.method": "oracle", "ekf.motion_model": "constant",
        "ekf.q_xy": SIM_SIGMA_XY * q_scale, "ekf.q_theta": SIM_SIGMA_THETA * q_scale})
    nees = []
    for seed in range(runs):
        sim = simulate(world, 1000 + seed)
        corners = sim.corners

        def oracle(step, xy, sim=sim, corners=corners):
            return label_observations(np.full(len(xy), step), xy, sim.poses_true,
                                      corners.xy, corners.ids)

        slam = SLAM(config, simulated=True, oracle=oracle)
        records = [slam.step(scan) for scan in sim.scans]
        poses = np.array([r.pose for r in records])
        covariances = np.array([r.pose_covariance for r in records])
        nees.append(pose_nees(poses, covariances, sim.poses_true))
    # Step 0 is the known start (zero covariance): no NEES there.
    return np.nanmean(np.array(nees)[:, 1:], axis=0)


def inside_band(mean_nees: np.ndarray, runs: int = RUNS) -> float:
    low, high = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    return float(np.mean((mean_nees > low) & (mean_nees < high)))


@pytest.mark.slow
def test_consistent_with_the_simulators_noise(worlds_dir) -> None:
    mean_nees = average_nees(worlds_dir, 1.0)
    assert inside_band(mean_nees) >= 0.9, (
        f"average NEES inside the 95% band at {inside_band(mean_nees):.0%} of the steps; "
        f"mean {mean_nees.mean():.2f}")


@pytest.mark.slow
def test_too_small_process_noise_is_caught(worlds_dir) -> None:
    mean_nees = average_nees(worlds_dir, 0.3)
    assert inside_band(mean_nees) < 0.9
    assert np.mean(mean_nees) > 3.0
