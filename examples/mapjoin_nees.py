"""Robot NEES of map joining against the full EKF by a small Monte Carlo of the square room.

Oracle association, the filter's process noise equal to the simulator's odometry noise
(1 cm, 1° per step): the average robot NEES over the runs, step by step, should stay
inside the 95 % band of chi²(3 runs) / runs, as the full EKF's does.

    python examples/mapjoin_nees.py [--runs 8] [--steps 250] [--p 5]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from vorslam.config import Config, with_overrides
from vorslam.evaluate.association import label_observations
from vorslam.evaluate.trajectory import pose_nees
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate

WORLD = Path(__file__).resolve().parent.parent / "data" / "worlds" / "square_room.geojson"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--p", type=int, default=5, help="local map size (features)")
    args = parser.parse_args()
    world = load_world(WORLD)
    nees: dict[int, list[np.ndarray]] = {0: [], args.p: []}
    for seed in range(args.runs):
        sim = simulate(world, 1000 + seed, steps=args.steps)

        def oracle(step, xy, sim=sim):
            return label_observations(np.full(len(xy), step), xy, sim.poses_true,
                                      sim.corners.xy, sim.corners.ids)

        for p in nees:
            config = with_overrides(Config(), {
                "pipeline.method": "oracle", "backend.kind": "ekf",
                "ekf.motion_model": "constant", "ekf.q_xy": 0.01,
                "ekf.q_theta": float(np.deg2rad(1.0)), "ekf.local_map_features": p})
            slam = SLAM(config, simulated=True, oracle=oracle)
            records = [slam.step(scan) for scan in sim.scans]
            nees[p].append(pose_nees(np.array([r.pose for r in records]),
                                     np.array([r.pose_covariance for r in records]),
                                     sim.poses_true))
    low, high = chi2.ppf([0.025, 0.975], 3 * args.runs) / args.runs
    for p, runs in nees.items():
        mean = np.nanmean(np.array(runs)[:, 1:], axis=0)  # step 0: the known start
        inside = float(np.mean((mean > low) & (mean < high)))
        name = "full EKF" if p == 0 else f"map joining, p = {p}"
        print(f"{name:22s} average NEES inside the 95 % band on {inside:.0%} of the steps, "
              f"mean {np.mean(mean):.2f}")


if __name__ == "__main__":
    main()
