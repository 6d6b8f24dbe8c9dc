"""Figures of map joining (Tardós et al. 2002; Neira's lecture on the scaling problem):
cost per step against the local-map size p, and the heading error against its 2σ.

1. Filter cost against p on a synthetic corridor of corner features (feature-level
   simulation: corners observed with Gaussian noise within 3 m, oracle association), up to
   ``--features`` features: the full EKF (p = 0) and map joining, sequential and
   divide-and-conquer, CPU per step amortised over the run (joins included).
2. The pipeline (``vorslam`` method) on the simulated arched corridor: CPU per step of
   the filter (predict, update, augment, joins) and of the whole step, against p.
3. Optionally the first ``--intel-scans`` scans of the Intel log (laser odometry).
4. The heading error of the filter against its claimed 2σ on the loop world with the
   paper's odometry noise (4° per step), full EKF and map joining (oracle association,
   so only the filter is compared), with the share of steps outside the bound.

Prints a table and writes ``mapjoin_cost.png`` and ``mapjoin_heading.png`` into ``--out``.

    python examples/mapjoin_figures.py --out examples/figures [--intel-scans 1000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vorslam.config import Config, with_overrides
from vorslam.ekf import EKF
from vorslam.evaluate.association import label_observations
from vorslam.geometry import relative, wrap_angle
from vorslam.mapjoin import MapJoiner, start_local_map
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate

WORLDS = Path(__file__).resolve().parent.parent / "data" / "worlds"
INTEL = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "intel" / "intel.log.gz"
OBS_STD = np.array([0.02, 0.02, np.deg2rad(2.0)])
ODO_STD = np.array([0.01, 0.01, np.deg2rad(1.0)])
FILTER_STAGES = ("predict", "update", "augment", "map_joining")


# ------------------------------------------------------------------ 1. synthetic corridor
def synthetic_corridor(features: int, rng: np.random.Generator):
    """Corners ``(n, 3)`` on both walls of a straight corridor (2 per metre, world frame),
    the true poses ``(K, 3)`` down its middle at 0.2 m per step and noisy odometry
    increments ``(K - 1, 3)``."""
    length = features / 2.0
    x = np.sort(rng.uniform(0.0, length, features))
    side = np.where(np.arange(features) % 2 == 0, 1.2, -1.2)
    corners = np.column_stack((x, side, np.where(side > 0, -np.pi / 2, np.pi / 2)))
    steps = int(length / 0.2)
    poses = np.column_stack((np.arange(steps) * 0.2, np.zeros(steps), np.zeros(steps)))
    increments = relative(poses[:-1], poses[1:]) + rng.standard_normal((steps - 1, 3)) * ODO_STD
    return corners, poses, increments


def filter_run(corners, poses, increments, p: int, order: str, rng: np.random.Generator
               ) -> tuple[float, int, float]:
    """CPU s per step of a feature-level EKF run (map joining when ``p > 0``), the
    features of the final map and its joint NEES against the truth per degree of freedom
    (1 when consistent)."""
    q = np.diag(ODO_STD**2)
    r = np.diag(OBS_STD**2)
    ekf = EKF(poses[0], np.zeros((3, 3)))
    joiner = MapJoiner(order) if p else None
    label_to_id: dict[int, int] = {}
    label_of: dict[int, int] = {}
    cpu = 0.0
    for k in range(len(poses)):
        z_true = relative(poses[k], corners)
        seen = np.flatnonzero(np.hypot(z_true[:, 0], z_true[:, 1]) < 3.0)
        z = z_true[seen] + rng.standard_normal((len(seen), 3)) * OBS_STD
        start = time.process_time()
        if k:
            ekf.predict(increments[k - 1], q)
        if joiner is not None and ekf.num_features >= p:
            # As the pipeline: closed after the prediction, the step's corners go to the
            # new map, seen from its origin.
            moved = joiner.add(ekf)
            for dup, survivor in moved.items():
                label_of.setdefault(survivor, label_of.get(dup, -1))
            ekf = start_local_map(first_id=joiner.next_id)
            label_to_id = {}
        known = [j for j, lab in enumerate(seen) if lab in label_to_id]
        if known:
            ekf.update(np.array([label_to_id[seen[j]] for j in known]), z[known],
                       np.repeat(r[None], len(known), axis=0))
        for j, lab in enumerate(seen):
            if lab not in label_to_id:
                label_to_id[int(lab)] = fid = ekf.augment(z[j], r)
                label_of[fid] = int(lab)
        cpu += time.process_time() - start
    if joiner is not None:
        start = time.process_time()
        joiner.add(ekf)
        joiner.collapse()
        cpu += time.process_time() - start
        ekf = joiner.maps[0]
    labels = np.array([label_of[int(i)] for i in ekf.ids])
    err = (ekf.features() - corners[labels]).ravel()
    err[2::3] = wrap_angle(err[2::3])
    # The joint NEES of the map: a long corridor without a loop drifts by metres, so the
    # error alone says little; its consistency with the claimed covariance does.
    nees = float(err @ np.linalg.solve(ekf.P[3:, 3:], err)) / len(err)
    return cpu / len(poses), ekf.num_features, nees


# ------------------------------------------------------------------ 2-4. the pipeline
def pipeline_run(scans, config: Config, simulated: bool, oracle=None):
    """Step the pipeline over ``scans``; returns the records, the SLAM (finished) and
    the CPU s per step of the filter stages and of the whole step."""
    slam = SLAM(config, simulated=simulated, oracle=oracle)
    records = []
    start = time.process_time()
    for scan in scans:
        records.append(slam.step(scan))
    slam.finish()
    total = time.process_time() - start
    stages = slam.timer.durations
    # "predict" includes laser odometry (timed again as "odometry"): not the filter's work.
    filter_s = (sum(sum(stages.get(s, [])) for s in FILTER_STAGES)
                - sum(stages.get("odometry", [])))
    return records, slam, filter_s / len(records), total / len(records)


def corridor_cost(ps: list[int], steps: int, seed: int) -> list[dict]:
    sim = simulate(load_world(WORLDS / "arched_corridor.geojson"), seed, steps=steps)
    rows = []
    for p in ps:
        config = with_overrides(Config(), {"ekf.local_map_features": p, "backend.kind": "ekf"})
        records, slam, filter_cpu, step_cpu = pipeline_run(sim.scans, config, True)
        err = np.array([r.pose for r in records]) - sim.poses_true
        rows.append({"p": p, "filter_ms": 1e3 * filter_cpu, "step_ms": 1e3 * step_cpu,
                     "features": slam.num_features,
                     "ate": float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)))})
    return rows


def intel_cost(ps: list[int], scans: int) -> list[dict]:
    from vorslam.io.logs import open_log

    reader = open_log(INTEL)
    chosen = []
    for scan in reader:
        if scan.index >= scans:
            break
        chosen.append(scan)
    rows = []
    for p in ps:
        config = with_overrides(Config(), {"ekf.local_map_features": p, "backend.kind": "ekf"})
        _, slam, filter_cpu, step_cpu = pipeline_run(chosen, config, False)
        rows.append({"p": p, "filter_ms": 1e3 * filter_cpu, "step_ms": 1e3 * step_cpu,
                     "features": slam.num_features})
    return rows


def loop_heading(ps: list[int], seed: int, steps: int | None
                 ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per p: the heading error ``(K,)`` (rad) and its claimed σ ``(K,)`` on the loop world
    with the paper's odometry noise."""
    sim = simulate(load_world(WORLDS / "loop.geojson"), seed, steps=steps, noise="paper")
    corners = sim.corners

    def oracle(step, xy):
        return label_observations(np.full(len(xy), step), xy, sim.poses_true, corners.xy,
                                  corners.ids)

    out = {}
    for p in ps:
        config = with_overrides(Config(), {"pipeline.method": "oracle", "backend.kind": "ekf",
                                           "ekf.local_map_features": p})
        records, _, _, _ = pipeline_run(sim.scans, config, True, oracle)
        error = wrap_angle(np.array([r.pose[2] for r in records]) - sim.poses_true[:, 2])
        sigma = np.sqrt([max(r.pose_covariance[2, 2], 0.0) for r in records])
        out[p] = (error, sigma)
    return out


# ------------------------------------------------------------------ main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("examples/figures"))
    parser.add_argument("--features", type=int, default=1000,
                        help="features of the synthetic corridor (default 1000)")
    parser.add_argument("--corridor-steps", type=int, default=300)
    parser.add_argument("--intel-scans", type=int, default=0,
                        help="also time the first N scans of the Intel log (default 0: no)")
    parser.add_argument("--loop-steps", type=int, default=None,
                        help="steps of the loop world (default: its whole lap, 808)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    rng = np.random.default_rng(args.seed)
    corners, poses, increments = synthetic_corridor(args.features, rng)
    synthetic = []
    for p, order in [(0, "sequential"), (20, "sequential"), (40, "sequential"),
                     (80, "sequential"), (160, "sequential"), (20, "tree"), (40, "tree"),
                     (80, "tree")]:
        cpu, n, nees = filter_run(corners, poses, increments, p, order,
                                  np.random.default_rng(args.seed + 1))
        synthetic.append({"p": p, "order": order, "ms": 1e3 * cpu, "features": n,
                          "nees": nees})
        print(f"synthetic corridor  p={p:4d} {order:10s}  {1e3 * cpu:7.3f} ms/step  "
              f"{n} features  map NEES/dof {nees:.2f}", flush=True)

    ps = [0, 15, 30, 60]
    corridor = corridor_cost(ps, args.corridor_steps, args.seed)
    for row in corridor:
        print(f"arched corridor     p={row['p']:4d}  filter {row['filter_ms']:6.2f} ms/step  "
              f"step {row['step_ms']:6.1f} ms  {row['features']} features  "
              f"ATE {row['ate']:.3f} m", flush=True)
    # The first 1000 Intel scans make about 30 features: local maps of 10.
    intel = intel_cost([0, 10], args.intel_scans) if args.intel_scans else []
    for row in intel:
        print(f"intel ({args.intel_scans} scans)  p={row['p']:4d}  filter "
              f"{row['filter_ms']:6.2f} ms/step  step {row['step_ms']:6.1f} ms  "
              f"{row['features']} features", flush=True)

    # The loop world has 44 corners: local maps of 10 make about a dozen joins per lap.
    heading = loop_heading([0, 10], args.seed, args.loop_steps)
    for p, (error, sigma) in heading.items():
        outside = float(np.mean(np.abs(error[1:]) > 2 * sigma[1:]))
        print(f"loop world, paper noise  p={p:3d}  |heading error| > 2σ on {outside:.0%} "
              f"of the steps; max |error| {np.degrees(np.abs(error).max()):.2f}°", flush=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 3 if intel else 2, figsize=(13 if intel else 9, 3.8))
    ax = axes[0]
    full = next(r["ms"] for r in synthetic if r["p"] == 0)
    for order, style in (("sequential", "o-"), ("tree", "s--")):
        rows = [r for r in synthetic if r["p"] and r["order"] == order]
        ax.plot([r["p"] for r in rows], [r["ms"] for r in rows], style, label=order)
    ax.axhline(full, color="k", lw=1, label="full EKF")
    ax.set_xscale("log")
    ax.set_xticks(sorted({r["p"] for r in synthetic if r["p"]}))
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xlabel("local map size p (features)")
    ax.set_ylabel("filter CPU per step (ms)")
    ax.set_title(f"synthetic corridor, {args.features} features")
    ax.legend()
    for ax, rows, title in ((axes[1], corridor, "arched corridor (pipeline)"),
                            *(((axes[2], intel, "Intel (pipeline)"),) if intel else ())):
        local = [r for r in rows if r["p"]]
        ax.plot([r["p"] for r in local], [r["filter_ms"] for r in local], "o-",
                label="filter, map joining")
        ax.axhline(rows[0]["filter_ms"], color="k", lw=1, label="filter, full EKF")
        ax.set_xlabel("local map size p (features)")
        ax.set_ylabel("filter CPU per step (ms)")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    fig.savefig(args.out / "mapjoin_cost.png", dpi=110)

    fig, axes = plt.subplots(1, len(heading), figsize=(9, 3.4), sharey=True)
    for ax, (p, (error, sigma)) in zip(axes, heading.items(), strict=True):
        ax.plot(np.degrees(error), lw=1, label="heading error")
        ax.plot(np.degrees(2 * sigma), "r", lw=1, label="±2σ")
        ax.plot(-np.degrees(2 * sigma), "r", lw=1)
        ax.set_title("full EKF" if p == 0 else f"map joining, p = {p}")
        ax.set_xlabel("step")
    axes[0].set_ylabel("deg")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(args.out / "mapjoin_heading.png", dpi=110)
    print(f"wrote {args.out / 'mapjoin_cost.png'} and {args.out / 'mapjoin_heading.png'}")


if __name__ == "__main__":
    main()
