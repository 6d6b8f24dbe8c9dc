"""Shape checks: the cost per candidate pair of VS/VB and of the ICP fitness.

Realistic pairs come from a simulated arched corridor run (``--steps`` scans, method
``vorslam``, default configuration): every call the pipeline makes to ``SLAM._score``
is a candidate pair, with the local maps, the filter and the scan exactly as the
pipeline has them at that moment. The run is made twice (it is deterministic): the first
pass counts the calls, the second times ``--pairs`` of them spread evenly over the run.
At each timed call, ``--repeat`` times each:

* sides: the map side and the observation side of the pair (``map_side`` +
  ``observation_side``), which both scores need;
* (a) VS/VB: both sides' visibility profiles + ``compare_profiles`` (VS and VB);
* (b) ICP fitness: both sides thinned, the compared bins, ``icp_fitness`` (scanmatch)
  and the correction's Mahalanobis size, as ``ShapeChecker.score`` does them;
* (c) the whole ``SLAM._score`` call (sides, both scores, thresholds).

(a) and (b) are timed on the pairs whose sides are both thick enough to compare (the
others are ``unknown`` and skip both scores). A pair's time is the median of its
repetitions; the table gives the median, p95 and mean of those over the pairs, and the
sides' point counts; the CPU-time column is this process's own CPU time (less
sensitive than wall time to other jobs on a shared machine). One BLAS thread, kiss-icp
on one thread (as ``vorslam`` runs).

    python examples/bench_shape.py
    python examples/bench_shape.py --pairs 300 --repeat 5 --steps 150
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from vorslam.association.check import (  # noqa: E402
    correction_d2,
    icp_fitness,
    thin,
)
from vorslam.association.shape import (  # noqa: E402
    bins_of,
    compare_profiles,
    map_side,
    observation_side,
    visibility_profile,
)
from vorslam.config import Config, with_overrides  # noqa: E402
from vorslam.pipeline import SLAM  # noqa: E402
from vorslam.sim import load_world, simulate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WORLD = REPO / "data" / "worlds" / "arched_corridor.geojson"
VSVB_TARGET_MS = 0.2  # ms per pair: the cost the shape checks were designed to stay under


def repeated_ms(function, repeat: int) -> tuple[float, float]:
    """Median wall time and median CPU time (this process) of ``repeat`` calls, ms."""
    wall, cpu = [], []
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        function()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


class PairTimer:
    """Wraps ``SLAM._score``: counts its calls and times the chosen ones in place."""

    def __init__(self, slam: SLAM, chosen: set[int], repeat: int) -> None:
        self.slam = slam
        self.score = slam._score  # the pipeline's own bound method
        self.chosen = chosen
        self.repeat = repeat
        self.calls = 0
        self.times: dict[str, list[tuple[float, float]]] = defaultdict(list)
        self.counts: dict[str, list[int]] = defaultdict(list)
        self.verdicts: dict[str, int] = defaultdict(int)
        slam._score = self

    def __call__(self, slot, points_robot, z, z_cov, use_icp=None, **options):
        index = self.calls
        self.calls += 1
        # The pipeline's options (count, the stage's side cache) pass through; the timed
        # repetitions below compute every side afresh.
        result = self.score(slot, points_robot, z, z_cov, use_icp, **options)
        if index in self.chosen:
            self._time(int(slot), points_robot, z, z_cov, use_icp)
            self.verdicts[result.verdict] += 1
        return result

    def _time(self, slot: int, points_robot: np.ndarray, z: np.ndarray, z_cov: np.ndarray,
              use_icp) -> None:
        slam, repeat = self.slam, self.repeat
        checker = slam.shape_checker
        cfg = checker.config
        features_world, ids = slam.ekf.features(), slam.ekf.ids
        start = 3 + 3 * slot
        feature_cov = slam.ekf.P[start : start + 3, start : start + 3]
        # Counters of extra calls are of no interest; the pipeline's call was counted.
        counters = dict(slam.counters)
        self.times["whole"].append(repeated_ms(
            lambda: self.score(slot, points_robot, z, z_cov, use_icp), repeat))
        slam.counters.clear()
        slam.counters.update(counters)

        def sides():
            return (map_side(slam.local_maps, features_world, ids, slot, cfg.radius,
                             with_neighbours=cfg.mode != "paper"),
                    observation_side(points_robot, z, cfg.radius))

        self.times["sides"].append(repeated_ms(sides, repeat))
        map_points, obs_points = sides()
        if min(len(map_points), len(obs_points)) < cfg.min_side_points or cfg.mode == "paper":
            return  # unknown: neither score is computed (paper mode: not benchmarked here)
        self.times["whole_compared"].append(self.times["whole"][-1])

        def vsvb():
            profile_map = visibility_profile(map_points, cfg.bins, cfg.r_min, cfg.gap)
            profile_obs = visibility_profile(obs_points, cfg.bins, cfg.r_min, cfg.gap)
            return profile_map, profile_obs, compare_profiles(profile_map, profile_obs)

        self.times["vsvb"].append(repeated_ms(vsvb, repeat))
        profile_map, profile_obs, _ = vsvb()

        def fitness():
            both = profile_map.covered & profile_obs.covered
            obs_thin = thin(obs_points, cfg.icp_thinning)
            compared = both[bins_of(obs_thin, cfg.bins)]
            _, _, correction = icp_fitness(thin(map_points, cfg.icp_thinning), obs_thin,
                                           checker.icp_config, cfg.icp_outlier_distance,
                                           compared)
            if correction is not None:
                correction_d2(correction, z, z_cov, features_world[slot], feature_cov)

        if (cfg.icp_fitness if use_icp is None else use_icp) and checker.icp_config is not None:
            self.times["icp"].append(repeated_ms(fitness, repeat))
        self.counts["map side"].append(len(map_points))
        self.counts["observation side"].append(len(obs_points))
        self.counts["map side thinned (ICP)"].append(len(thin(map_points, cfg.icp_thinning)))
        self.counts["observation side thinned (ICP)"].append(
            len(thin(obs_points, cfg.icp_thinning)))


def run(scans: list, config: Config, chosen: set[int], repeat: int) -> PairTimer:
    slam = SLAM(config, simulated=True)
    timer = PairTimer(slam, chosen, repeat)
    for scan in scans:
        slam.step(scan)
    return timer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=300, help="candidate pairs timed")
    parser.add_argument("--repeat", type=int, default=5, help="repetitions per pair")
    parser.add_argument("--steps", type=int, default=150, help="scans of the corridor run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", default="default", help="odometry noise profile")
    args = parser.parse_args()

    sim = simulate(load_world(WORLD), np.random.default_rng(args.seed), steps=args.steps,
                   noise=args.noise)
    config = with_overrides(Config(), {"pipeline.method": "vorslam"})
    calls = run(sim.scans, config, set(), 1).calls
    chosen = set(np.unique(np.linspace(0, calls - 1, min(args.pairs, calls)).round()
                           .astype(int)).tolist())
    timer = run(sim.scans, config, chosen, args.repeat)
    if timer.calls != calls:
        raise RuntimeError(f"the run is not deterministic: {calls} then {timer.calls} calls")

    verdicts = ", ".join(f"{k} {v}" for k, v in sorted(timer.verdicts.items()))
    print(f"arched corridor, seed {args.seed}, noise {args.noise}, {len(sim.scans)} scans, "
          f"{calls} _score calls; timed {len(chosen)} pairs x {args.repeat} repetitions "
          f"({verdicts})")
    print()
    print("| per candidate pair | pairs | median (ms) | p95 (ms) | mean (ms) | CPU median (ms) |")
    print("|---|---|---|---|---|---|")
    labels = {"vsvb": "(a) VS/VB: 2 profiles + VS + VB",
              "icp": "(b) ICP fitness score",
              "sides": "sides: map side + observation side",
              "whole_compared": "(c) whole `_score`, compared pairs",
              "whole": "(c) whole `_score`, all timed pairs (incl. unknown)"}
    for key, label in labels.items():
        times = np.array(timer.times.get(key, [])).reshape(-1, 2)
        if len(times) == 0:
            print(f"| {label} | 0 | - | - | - | - |")
            continue
        ms = times[:, 0]
        print(f"| {label} | {len(ms)} | {np.median(ms):.3f} | {np.percentile(ms, 95):.3f} | "
              f"{ms.mean():.3f} | {np.median(times[:, 1]):.3f} |")
    print()
    print("| side of a compared pair | median points | p95 | max |")
    print("|---|---|---|---|")
    for name, values in timer.counts.items():
        n = np.array(values)
        print(f"| {name} | {np.median(n):.0f} | {np.percentile(n, 95):.0f} | {n.max()} |")
    vsvb = np.array(timer.times.get("vsvb", [(np.nan, np.nan)]))[:, 0]
    print()
    print(f"VS/VB median {np.median(vsvb):.3f} ms (target under {VSVB_TARGET_MS} ms: "
          f"{'met' if np.median(vsvb) < VSVB_TARGET_MS else 'missed'})")


if __name__ == "__main__":
    main()
