"""The refinement study (scan-matching issue): are ICP-refined corner observations better
than the raw corners, and do they lower the ATE?

For the arched corridor and the loop world, 10 seeds each, both odometry-noise profiles
(``default`` and ``paper``), the simulated log is run twice with the same association
method (``--method``, default nn, so the refinement is judged alone), refinement off and
on. Per refined observation its error against the true corner (robot frame, from the
true pose) is compared with the raw corner's error on the same observation, and both
NEES with their own covariances. Results are appended to a JSON-lines file as runs
finish (a re-run skips finished runs); the summary table is printed as markdown.

    python examples/refinement_study.py [--seeds 10] [--method nn] [--out study_refine]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from vorslam.config import Config, with_overrides  # noqa: E402
from vorslam.evaluate.association import label_observations  # noqa: E402
from vorslam.evaluate.trajectory import absolute_trajectory_error  # noqa: E402
from vorslam.geometry import relative, wrap_angle  # noqa: E402
from vorslam.pipeline import SLAM  # noqa: E402
from vorslam.sim import load_world, simulate  # noqa: E402

WORLDS = ("arched_corridor", "loop")
PROFILES = ("default", "paper")
REPO = Path(__file__).resolve().parents[1]


def observation_errors(records, sim) -> list[dict]:
    """Raw and refined errors of every refined observation (robot frame, vs the truth)."""
    corners = sim.corners
    truth_by_id = {int(i): np.array([x, y, p]) for i, x, y, p in
                   zip(corners.ids, corners.xy[:, 0], corners.xy[:, 1], corners.phi,
                       strict=True)}
    out = []
    for record in records:
        rows = [r for r in record.associations if r.extra.get("refined")]
        if not rows:
            continue
        xy = np.array([r.z[:2] for r in rows])
        labels = label_observations(np.full(len(rows), record.index), xy, sim.poses_true,
                                    corners.xy, corners.ids)
        for row, label in zip(rows, labels, strict=True):
            if label < 0:
                continue
            truth = relative(sim.poses_true[record.index], truth_by_id[int(label)])
            out.append({"raw": _error(row.z, truth), "refined": _error(row.extra["refined_z"],
                                                                        truth),
                        "raw_nees": _nees(row.z, row.extra["raw_cov"], truth),
                        "refined_nees": _nees(row.extra["refined_z"], row.extra["refined_cov"],
                                              truth)})
    return out


def _error(z: np.ndarray, truth: np.ndarray) -> list[float]:
    e = np.asarray(z, dtype=float) - truth
    return [float(np.hypot(e[0], e[1])), float(abs(wrap_angle(e[2])))]


def _nees(z: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float:
    e = np.asarray(z, dtype=float) - truth
    e[2] = wrap_angle(e[2])
    return float(e @ np.linalg.solve(cov, e))


def run_one(world_name: str, seed: int, profile: str, refine: bool, method: str) -> dict:
    world = load_world(REPO / "data" / "worlds" / f"{world_name}.geojson")
    sim = simulate(world, seed, noise=profile)
    config = with_overrides(Config(), {"pipeline.method": method, "refine.enabled": refine})
    slam = SLAM(config, simulated=True)
    started = time.perf_counter()
    records = [slam.step(scan) for scan in sim.scans]
    wall = time.perf_counter() - started
    poses = np.array([r.pose for r in records])
    ate = absolute_trajectory_error(poses, sim.poses_true)
    return {"world": world_name, "seed": seed, "profile": profile, "refine": refine,
            "method": method, "ate": ate.rmse, "final": ate.final,
            "ms_per_step": 1e3 * wall / len(records), "icp": slam.registrations["icp"],
            "observations": observation_errors(records, sim) if refine else []}


def summarise(results: list[dict]) -> str:
    lines = ["| world | odometry noise | refined obs. | raw error mm / deg | refined error "
             "mm / deg | raw NEES | refined NEES | ATE off m | ATE on m | refine ms/step |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for world in WORLDS:
        for profile in PROFILES:
            off = [r for r in results if r["world"] == world and r["profile"] == profile
                   and not r["refine"]]
            on = [r for r in results if r["world"] == world and r["profile"] == profile
                  and r["refine"]]
            if not off or not on:
                continue
            obs = [o for r in on for o in r["observations"]]
            raw = np.array([o["raw"] for o in obs]).reshape(-1, 2)
            ref = np.array([o["refined"] for o in obs]).reshape(-1, 2)
            raw_nees = np.array([o["raw_nees"] for o in obs])
            ref_nees = np.array([o["refined_nees"] for o in obs])
            attempted = sum(r["icp"]["attempted"] for r in on)
            succeeded = sum(r["icp"]["succeeded"] for r in on)

            def med(a: np.ndarray, k: int, scale: float) -> str:
                return f"{np.median(a[:, k]) * scale:.1f}" if len(a) else "-"

            ate_off = np.mean([r["ate"] for r in off])
            ate_on = np.mean([r["ate"] for r in on])
            extra_ms = (np.mean([r["ms_per_step"] for r in on])
                        - np.mean([r["ms_per_step"] for r in off]))
            if not obs:
                lines.append(f"| {world} | {profile} | 0 of {attempted} | - | - | - | - | "
                             f"{ate_off:.3f} | {ate_on:.3f} | {extra_ms:.1f} |")
                continue
            lines.append(
                f"| {world} | {profile} | {succeeded} of {attempted} | "
                f"{med(raw, 0, 1e3)} / {med(raw, 1, 180 / np.pi)} | "
                f"{med(ref, 0, 1e3)} / {med(ref, 1, 180 / np.pi)} | "
                f"{np.mean(raw_nees):.2f} | {np.mean(ref_nees):.2f} | "
                f"{ate_off:.3f} | {ate_on:.3f} | {extra_ms:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--method", default="nn")
    parser.add_argument("--out", default="study_refine")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.jsonl"
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            r = json.loads(line)
            done[(r["world"], r["seed"], r["profile"], r["refine"], r["method"])] = r
    with path.open("a") as handle:
        for world in WORLDS:
            for profile in PROFILES:
                for seed in range(args.seeds):
                    for refine in (False, True):
                        key = (world, seed, profile, refine, args.method)
                        if key in done:
                            continue
                        result = run_one(world, seed, profile, refine, args.method)
                        handle.write(json.dumps(result) + "\n")
                        handle.flush()
                        done[key] = result
                        print(f"{world} {profile} seed {seed} refine={refine}: "
                              f"ATE {result['ate']:.3f} m", flush=True)
    table = summarise([r for r in done.values() if r["method"] == args.method])
    (out / "table.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
