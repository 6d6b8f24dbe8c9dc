"""EKF cost per step against the number of features.

Median wall time of predict, a batched update with 5 observations, and the augmentation
of one feature, at n = 50, 200, 500, 1000 features; prints a markdown table and saves
``examples/figures/ekf_scaling.png``. One BLAS thread (as ``vorslam`` runs).

    python examples/bench_ekf.py [--repeat 50]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from vorslam.ekf import EKF  # noqa: E402
from vorslam.plot.timing import plot_scaling  # noqa: E402

SIZES = (50, 200, 500, 1000)


def filter_with(n: int, rng: np.random.Generator) -> EKF:
    ekf = EKF(np.zeros(3), np.eye(3) * 1e-4, capacity=64)
    for _ in range(n):
        z = np.array([rng.uniform(1, 5), rng.uniform(-2, 2), rng.uniform(-3, 3)])
        ekf.augment(z, np.eye(3) * 1e-3)
        ekf.predict(np.array([0.05, 0.0, 0.01]), np.eye(3) * 1e-5)  # correlate the map
    return ekf


def measure(n: int, repeat: int, rng: np.random.Generator) -> dict[str, float]:
    ekf = filter_with(n, rng)
    noise = np.stack([np.diag([1e-4, 1e-4, 1e-4])] * 5)
    times = {"predict": [], "update (5 obs)": [], "augment": []}
    for _ in range(repeat):
        t0 = time.perf_counter()
        ekf.predict(np.array([0.1, 0.0, 0.01]), np.eye(3) * 1e-4)
        times["predict"].append(time.perf_counter() - t0)
        ids = rng.choice(ekf.ids, 5, replace=False)
        z_hat, _ = ekf.predict_observations(np.array([ekf.slot(i) for i in ids]))
        t0 = time.perf_counter()
        ekf.update(ids, z_hat + rng.normal(size=z_hat.shape) * 1e-2, noise)
        times["update (5 obs)"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        fid = ekf.augment(np.array([2.0, 0.5, 0.3]), np.eye(3) * 1e-3)
        times["augment"].append(time.perf_counter() - t0)
        ekf.remove(fid)  # keep n fixed (removal is not timed)
    return {k: float(np.median(v) * 1e3) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=50)
    parser.add_argument("--figure", default=str(Path(__file__).parent / "figures"
                                                / "ekf_scaling.png"))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = {n: measure(n, args.repeat, rng) for n in SIZES}
    ops = list(next(iter(rows.values())))
    print("| features n | " + " | ".join(f"{op} ms" for op in ops) + " | step total ms |")
    print("|---|" + "---|" * (len(ops) + 1))
    for n, r in rows.items():
        print(f"| {n} | " + " | ".join(f"{r[op]:.3f}" for op in ops)
              + f" | {sum(r.values()):.3f} |")
    path = plot_scaling(SIZES, {op: [rows[n][op] for n in SIZES] for op in ops}, args.figure)
    print(f"figure: {path}")


if __name__ == "__main__":
    main()
