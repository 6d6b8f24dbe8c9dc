"""The association stage's cost per scan (issue 17's target: ≤ 5 ms median on the corridor).

Simulates the arched corridor (``--steps`` scans, ``--seed``, default odometry noise), runs
the filter on it (loop closure off) with the given ``--method`` and ``--set`` overrides,
and times ``SLAM._associate`` on every processed scan: this thread's CPU time (what the
stage costs, insensitive to other jobs on a shared machine) and the wall time (what the
summary's ``timings.association`` reports). Also prints how often the ICP fitness ran
and how many corners were deferred. One BLAS thread, as ``vorslam`` runs.

    python examples/bench_association.py
    python examples/bench_association.py --steps 300 --set shape.choice=veto
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from vorslam.config import Config, parse_set, with_overrides  # noqa: E402
from vorslam.pipeline import SLAM  # noqa: E402
from vorslam.sim import load_world, simulate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WORLD = REPO / "data" / "worlds" / "arched_corridor.geojson"
TARGET_MS = 5.0  # issue 17


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--method", default="vorslam")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = parser.parse_args()
    overrides = dict(parse_set(a) for a in ["loops.enabled=false",
                                            f"pipeline.method={args.method}", *args.set])
    config = with_overrides(Config(), overrides)
    sim = simulate(load_world(WORLD), np.random.default_rng(args.seed), steps=args.steps)
    slam = SLAM(config, simulated=True)
    cpu: list[float] = []
    wall: list[float] = []
    associate = slam._associate

    def timed(*a, **k):
        start_cpu, start_wall = time.thread_time(), time.perf_counter()
        out = associate(*a, **k)
        cpu.append(time.thread_time() - start_cpu)
        wall.append(time.perf_counter() - start_wall)
        return out

    slam._associate = timed
    for scan in sim.scans:
        slam.step(scan)
    cpu_ms, wall_ms = np.array(cpu) * 1e3, np.array(wall) * 1e3
    print(f"{args.method} {' '.join(args.set)}: {len(cpu_ms)} scans associated")
    print(f"association CPU per scan: median {np.median(cpu_ms):.2f} ms, "
          f"p95 {np.percentile(cpu_ms, 95):.2f} ms, mean {cpu_ms.mean():.2f} ms "
          f"(target median {TARGET_MS:.0f} ms: "
          f"{'met' if np.median(cpu_ms) <= TARGET_MS else 'missed'})")
    print(f"association wall per scan: median {np.median(wall_ms):.2f} ms, "
          f"p95 {np.percentile(wall_ms, 95):.2f} ms")
    print(f"ICP fitness runs {slam.counters.get('icp_fitness_runs', 0)}, "
          f"deferred corners {slam.counters.get('deferred', 0)}, "
          f"matched {slam.counters.get('matched', 0)}")


if __name__ == "__main__":
    main()
