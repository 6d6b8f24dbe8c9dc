"""Association study, part 1: how well does each shape score separate right pairs from
wrong ones?

Simulated runs with the oracle association (so the map is right) on the arched corridor
and the loop world. Before every step, for every observed corner with a true corner:

* the **right pair**: the feature made from that true corner (if it exists yet);
* a **deliberately wrong pair**: the nearest other feature of the same kind within 6 m
  and 20° of phi (world frame, the observation placed with the true pose);
* the **NN proposal** of the step (from the filter's gate), labelled right or wrong.

Each pair is scored in both modes (``default``: docs/method.md step 5 sides over the full
circle; ``paper``: the observation clipped to the candidate's cell, the candidate's own
map, the front half plane) with VS, VB, the ICP outlier fraction and the ICP correction;
VS/VB also for a sweep of the radius ``R`` and the hole-filling ``gap``. Writes every
score to ``OUT/pairs.jsonl`` and prints ROC AUCs and the thresholds at which 99 % of the
right pairs pass, with the share of wrong pairs they let through.

    python examples/association_separation.py [--seeds 2] [--every 4] [--out study_assoc]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from vorslam.association.check import ShapeChecker  # noqa: E402
from vorslam.config import Config, with_overrides  # noqa: E402
from vorslam.evaluate.association import label_observations  # noqa: E402
from vorslam.geometry import compose, wrap_angle  # noqa: E402
from vorslam.pipeline import SLAM  # noqa: E402
from vorslam.sim import load_world, simulate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCORES = ("vs", "vb", "icp_outlier", "icp_shift", "icp_d2")
RADII = (2.0, 3.0, 4.0, 5.0)
GAPS = (0.2, 0.4, 0.8)


def auc(right: np.ndarray, wrong: np.ndarray) -> float:
    """Probability that a wrong pair scores higher than a right one (ties count half)."""
    right = right[np.isfinite(right)]
    wrong = wrong[np.isfinite(wrong)]
    if len(right) == 0 or len(wrong) == 0:
        return float("nan")
    values = np.concatenate((right, wrong))
    ranks = np.argsort(np.argsort(values, kind="stable"), kind="stable") + 1.0
    # average ranks of ties
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    ranks = (sums / counts)[inverse]
    wrong_ranks = ranks[len(right):].sum()
    return float((wrong_ranks - len(wrong) * (len(wrong) + 1) / 2) / (len(right) * len(wrong)))


def checkers(config: Config) -> dict[str, ShapeChecker]:
    """One shape checker per (mode, R, gap) variant; ICP only for the two main ones."""
    out = {}
    for mode in ("default", "paper"):
        out[mode] = ShapeChecker(dataclasses.replace(config.shape, mode=mode,
                                                     icp_fitness=True), config.scanmatch)
    for radius in RADII:
        for gap in GAPS:
            shape = dataclasses.replace(config.shape, radius=radius, gap=gap, icp_fitness=False)
            out[f"R{radius:g}_gap{gap:g}"] = ShapeChecker(shape, None)
    return out


def score_pair(checker: ShapeChecker, slam: SLAM, slot: int, points, z, z_cov) -> dict:
    start = 3 + 3 * slot
    feature_cov = slam.ekf.P[start : start + 3, start : start + 3]
    s = checker.score(slam.local_maps, slam.ekf.features(), slam.ekf.ids, slot, points, z,
                      None, z_cov, feature_cov)
    return {"vs": s.vs, "vb": s.vb, "icp_outlier": s.icp_outlier, "icp_shift": s.icp_shift,
            "icp_d2": s.icp_d2, "verdict": s.verdict}


def study_run(world_name: str, seed: int, profile: str, handle, every: int = 1) -> int:
    world = load_world(REPO / "data" / "worlds" / f"{world_name}.geojson")
    sim = simulate(world, seed, noise=profile)
    corners = sim.corners

    def oracle(step, xy):
        return label_observations(np.full(len(xy), step), xy, sim.poses_true, corners.xy,
                                  corners.ids)

    config = with_overrides(Config(), {"pipeline.method": "oracle",
                                       "shape.icp_every_method": True})
    slam = SLAM(config, simulated=True, oracle=oracle)
    variants = checkers(config)
    written = 0
    for scan in sim.scans:
        if slam.ekf is not None and slam.ekf.num_features and scan.index % every == 0:
            points, obs = slam.extract_corners(scan)
            labels = oracle(scan.index, obs.z[:, :2]) if len(obs) else []
            features = slam.ekf.features()
            ids = slam.ekf.ids
            feature_label = np.array([slam.features[int(i)].label for i in ids])
            kinds = np.array([slam.features[int(i)].kind for i in ids])
            for j, label in enumerate(labels):
                if label < 0:
                    continue
                pairs = []
                right = np.flatnonzero(feature_label == label)
                if len(right):
                    pairs.append(("right", int(right[0])))
                world_obs = compose(sim.poses_true[scan.index], obs.z[j])
                dist = np.hypot(*(features[:, :2] - world_obs[:2]).T)
                dphi = np.abs(wrap_angle(features[:, 2] - world_obs[2]))
                wrong = np.flatnonzero((feature_label != label) & (kinds == obs.kind[j])
                                       & (dist <= 6.0) & (dphi <= np.deg2rad(20.0)))
                if len(wrong):
                    pairs.append(("wrong", int(wrong[np.argmin(dist[wrong])])))
                for truth, slot in pairs:
                    row = {"world": world_name, "seed": seed, "profile": profile,
                           "step": scan.index, "pair": truth,
                           "distance": float(dist[slot])}
                    for name, checker in variants.items():
                        row[name] = score_pair(checker, slam, slot, points, obs.z[j],
                                               obs.cov[j])
                    handle.write(json.dumps(row) + "\n")
                    written += 1
        record = slam.step(scan)
        # NN proposals, scored by the pipeline against the map of this step before update
        rows = [r for r in record.associations if r.nn >= 0 and r.check]
        if rows:
            obs_labels = oracle(scan.index, np.array([r.z[:2] for r in rows]))
            for row, label in zip(rows, obs_labels, strict=True):
                right = label >= 0 and slam.features[row.nn].label == label
                handle.write(json.dumps({
                    "world": world_name, "seed": seed, "profile": profile,
                    "step": scan.index, "pair": "nn_right" if right else "nn_wrong",
                    "default": {"vs": row.vs, "vb": row.vb,
                                "icp_outlier": row.extra.get("icp_outlier", np.nan),
                                "icp_shift": row.extra.get("icp_shift", np.nan),
                                "icp_d2": row.extra.get("icp_d2", np.nan),
                                "verdict": row.check}}) + "\n")
                written += 1
    handle.flush()
    return written


def summarise(path: Path) -> str:
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    lines = []
    for profile in sorted({r["profile"] for r in rows}):
        sub = [r for r in rows if r["profile"] == profile]
        right = [r for r in sub if r["pair"] == "right"]
        wrong = [r for r in sub if r["pair"] == "wrong"]
        nn_right = [r for r in sub if r["pair"] == "nn_right"]
        nn_wrong = [r for r in sub if r["pair"] == "nn_wrong"]
        lines.append(f"\n### odometry noise `{profile}`: {len(right)} right pairs, "
                     f"{len(wrong)} deliberately wrong pairs; NN proposals {len(nn_right)} "
                     f"right, {len(nn_wrong)} wrong\n")
        lines.append("| mode | score | AUC | 99 % of right pass below | wrong pairs passing |")
        lines.append("|---|---|---|---|---|")
        for mode in ("default", "paper"):
            for score in SCORES:
                r = np.array([x[mode].get(score, np.nan) for x in right], dtype=float)
                w = np.array([x[mode].get(score, np.nan) for x in wrong], dtype=float)
                if not np.isfinite(r).any():
                    continue
                threshold = float(np.nanpercentile(r, 99))
                passing = float(np.mean(w[np.isfinite(w)] <= threshold)) if len(w) else np.nan
                lines.append(f"| {mode} | {score} | {auc(r, w):.3f} | {threshold:.3f} | "
                             f"{passing:.1%} |")
        if nn_right and nn_wrong:
            lines.append("\nNN proposals (the pairs the filter's gate actually proposed):\n")
            lines.append("| score | AUC | wrong NN proposals caught at the 99 % threshold |")
            lines.append("|---|---|---|")
            for score in SCORES:
                r = np.array([x["default"].get(score, np.nan) for x in nn_right], dtype=float)
                w = np.array([x["default"].get(score, np.nan) for x in nn_wrong], dtype=float)
                if not np.isfinite(r).any():
                    continue
                threshold = float(np.nanpercentile(r, 99))
                caught = float(np.mean(w[np.isfinite(w)] > threshold)) if np.isfinite(w).any() \
                    else np.nan
                lines.append(f"| {score} | {auc(r, w):.3f} | {caught:.1%} |")
        lines.append("\n| R m | gap m | AUC VS | AUC VB |")
        lines.append("|---|---|---|---|")
        for radius in RADII:
            for gap in GAPS:
                key = f"R{radius:g}_gap{gap:g}"
                r_vs = np.array([x[key]["vs"] for x in right], dtype=float)
                w_vs = np.array([x[key]["vs"] for x in wrong], dtype=float)
                r_vb = np.array([x[key]["vb"] for x in right], dtype=float)
                w_vb = np.array([x[key]["vb"] for x in wrong], dtype=float)
                lines.append(f"| {radius:g} | {gap:g} | {auc(r_vs, w_vs):.3f} | "
                             f"{auc(r_vb, w_vb):.3f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--out", default="study_assoc")
    parser.add_argument("--every", type=int, default=4,
                        help="score the pairs of every k-th step (all steps' NN proposals)")
    parser.add_argument("--profiles", default="default,paper,slip",
                        help="odometry-noise profiles (comma-separated)")
    parser.add_argument("--summary-only", action="store_true")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "pairs.jsonl"
    if not args.summary_only:
        with path.open("w") as handle:
            for world in ("arched_corridor", "loop"):
                for profile in args.profiles.split(","):
                    for seed in range(100, 100 + args.seeds):
                        n = study_run(world, seed, profile, handle, args.every)
                        print(f"{world} {profile} seed {seed}: {n} pairs", flush=True)
    table = summarise(path)
    (out / "separation.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
