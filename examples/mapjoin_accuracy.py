"""On-line accuracy of map joining against the full EKF over many simulated seeds.

For every seed the same simulated log is run with one global map (``p = 0``, the full
EKF) and with local maps of ``p`` features joined as the run goes, ``backend.kind =
"ekf"``; the on-line trajectory (the pose the run answers at each step: with map joining,
the open local map joined into the global one) is compared with the truth, without
alignment (the start pose is known). Prints per seed and the mean ATE per p, with its
ratio to the full EKF's, and the duplicate corners the joins left (oracle method only:
the features' true labels are known).

    python examples/mapjoin_accuracy.py --world arched_corridor --seeds 1-20 --ps 0,30
    python examples/mapjoin_accuracy.py --world loop --seeds 1-10 --method oracle --noise paper
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vorslam.config import Config, with_overrides
from vorslam.evaluate.association import label_observations
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate

WORLDS = Path(__file__).resolve().parent.parent / "data" / "worlds"


def seed_range(text: str) -> list[int]:
    """``"1-20"`` or ``"1,4,7"`` as a list of seeds."""
    if "-" in text:
        a, b = (int(v) for v in text.split("-"))
        return list(range(a, b + 1))
    return [int(v) for v in text.split(",")]


def run(sim, method: str, p: int) -> tuple[float, int, float]:
    """ATE (m) of the on-line trajectory, duplicate corners in the final map (-1 when the
    labels are unknown) and CPU s."""
    def oracle(step, xy):
        return label_observations(np.full(len(xy), step), xy, sim.poses_true,
                                  sim.corners.xy, sim.corners.ids)

    config = with_overrides(Config(), {"pipeline.method": method, "backend.kind": "ekf",
                                       "ekf.local_map_features": p})
    slam = SLAM(config, simulated=True, oracle=oracle if method == "oracle" else None)
    start = time.process_time()
    poses = np.array([slam.step(scan).pose for scan in sim.scans])
    slam.finish()
    cpu = time.process_time() - start
    err = poses[:, :2] - sim.poses_true[:, :2]
    duplicates = -1
    if method == "oracle":
        labels = [slam.features[int(i)].label for i in slam.ekf.ids]
        duplicates = len(labels) - len(set(labels))
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), duplicates, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", default="arched_corridor")
    parser.add_argument("--seeds", default="1-20")
    parser.add_argument("--ps", default="0,30", help="local map sizes, 0 = the full EKF")
    parser.add_argument("--method", default="vorslam")
    parser.add_argument("--noise", default="default", help="odometry noise profile")
    parser.add_argument("--steps", type=int, default=None, help="default: the whole path")
    args = parser.parse_args()
    ps = [int(v) for v in args.ps.split(",")]
    world = load_world(WORLDS / f"{args.world}.geojson")
    ate: dict[int, list[float]] = {p: [] for p in ps}
    for seed in seed_range(args.seeds):
        sim = simulate(world, seed, steps=args.steps, noise=args.noise)
        cells = []
        for p in ps:
            value, duplicates, cpu = run(sim, args.method, p)
            ate[p].append(value)
            dup = f" dup {duplicates}" if duplicates >= 0 else ""
            cells.append(f"p={p}: {value:.3f} m{dup} ({cpu:.0f} s)")
        print(f"seed {seed:3d}  " + "   ".join(cells), flush=True)
    full = np.mean(ate[ps[0]])
    for p in ps:
        print(f"{args.world} ({args.method}, {len(ate[p])} seeds)  p={p:3d}  mean ATE "
              f"{np.mean(ate[p]):.3f} m  ratio to p={ps[0]}: {np.mean(ate[p]) / full:.2f}")


if __name__ == "__main__":
    main()
