"""The refinement study: are ICP-refined corner observations better
than the raw corners, and do they lower the ATE?

For the arched corridor and the loop world, 10 seeds each, both odometry-noise profiles
(``default`` and ``paper``), the simulated log is run twice with the same association
method (``--method``, default nn, so the refinement is judged alone), refinement off and
on. Per refined observation its error against the true corner (robot frame, from the
true pose) is compared with the raw corner's error on the same observation, and both
NEES with their own covariances; with ``--method vorslam`` (shape checks on)
the association accuracy of each run against the truth too (wrong accepted, precision,
recall; docs/method.md section 5). Loop closure (added after this study) is off unless
``--loops``: the study measures the refinement, and the loop closer's corrections would
mix in. ``--steps``, ``--worlds`` and ``--profiles`` make a reduced study. Results are
appended to a JSON-lines file as runs finish (a re-run skips finished runs); the summary
tables are printed as markdown.

    python examples/refinement_study.py [--seeds 10] [--method nn] [--out study_refine]
    python examples/refinement_study.py --method vorslam --seeds 2 --steps 250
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
from vorslam.evaluate.association import (  # noqa: E402
    association_accuracy,
    label_observations,
)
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


def association_counts(records, sim) -> dict:
    """Association accuracy of a run against the simulator's truth (docs/method.md section 5)."""
    rows = [(record.index, row) for record in records for row in record.associations]
    if not rows:
        return association_accuracy(*[np.zeros(0, dtype=int)] * 4, np.zeros(0, str)).as_dict()
    steps = np.array([step for step, _ in rows])
    xy = np.array([row.z[:2] for _, row in rows])
    labels = label_observations(steps, xy, sim.poses_true, sim.corners.xy, sim.corners.ids)
    accuracy = association_accuracy(
        steps, labels, np.array([row.nn for _, row in rows]),
        np.array([row.chosen for _, row in rows]), np.array([row.decision for _, row in rows]),
        np.array([row.check for _, row in rows]))
    return accuracy.as_dict()


def run_one(world_name: str, seed: int, profile: str, refine: bool, method: str,
            steps: int = 0, loops: bool = False) -> dict:
    world = load_world(REPO / "data" / "worlds" / f"{world_name}.geojson")
    sim = simulate(world, seed, steps=steps or None, noise=profile)
    config = with_overrides(Config(), {"pipeline.method": method, "refine.enabled": refine,
                                       "loops.enabled": loops})
    slam = SLAM(config, simulated=True)
    started = time.perf_counter()
    records = [slam.step(scan) for scan in sim.scans]
    wall = time.perf_counter() - started
    poses = np.array([r.pose for r in records])
    ate = absolute_trajectory_error(poses, sim.poses_true)
    return {"world": world_name, "seed": seed, "profile": profile, "refine": refine,
            "method": method, "steps": steps, "loops": loops, "ate": ate.rmse,
            "final": ate.final, "ms_per_step": 1e3 * wall / len(records),
            "icp": slam.registrations["icp"],
            "association": association_counts(records, sim),
            "observations": observation_errors(records, sim) if refine else []}


def key_of(r: dict) -> tuple:
    """A run's identity; results written before ``steps`` and ``loops`` existed were full
    runs without a loop closer."""
    return (r["world"], r["seed"], r["profile"], r["refine"], r["method"], r.get("steps", 0),
            r.get("loops", False))


def association_table(results: list[dict]) -> str:
    """Refinement off vs on: ATE and association accuracy, mean and worst seed."""
    lines = ["| world | odometry noise | refine | seeds | ATE m mean / worst | wrong accepted "
             "total / worst | precision | recall | rejected | right but rejected |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for world in WORLDS:
        for profile in PROFILES:
            for refine in (False, True):
                runs = [r for r in results if r["world"] == world and r["profile"] == profile
                        and r["refine"] == refine and "association" in r]
                if not runs:
                    continue
                acc = [r["association"] for r in runs]
                ate = [r["ate"] for r in runs]
                wrong = [a["wrong_accepted"] for a in acc]
                lines.append(
                    f"| {world} | {profile} | {'on' if refine else 'off'} | {len(runs)} | "
                    f"{np.mean(ate):.3f} / {np.max(ate):.3f} | {sum(wrong)} / {max(wrong)} | "
                    f"{np.mean([a['precision'] for a in acc]):.4f} | "
                    f"{np.mean([a['recall'] for a in acc]):.4f} | "
                    f"{sum(a['rejected'] for a in acc)} | "
                    f"{sum(a['right_but_rejected'] for a in acc)} |")
    return "\n".join(lines)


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
    parser.add_argument("--steps", type=int, default=0,
                        help="scans per run (0 = the world's whole path)")
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=WORLDS)
    parser.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=PROFILES)
    parser.add_argument("--loops", action="store_true",
                        help="loop closure on (off: the study measures the refinement)")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.jsonl"
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            r = json.loads(line)
            done[key_of(r)] = r
    with path.open("a") as handle:
        for world in args.worlds:
            for profile in args.profiles:
                for seed in range(args.seeds):
                    for refine in (False, True):
                        key = (world, seed, profile, refine, args.method, args.steps,
                               args.loops)
                        if key in done:
                            continue
                        result = run_one(world, seed, profile, refine, args.method,
                                         args.steps, args.loops)
                        handle.write(json.dumps(result) + "\n")
                        handle.flush()
                        done[key] = result
                        print(f"{world} {profile} seed {seed} refine={refine}: "
                              f"ATE {result['ate']:.3f} m, wrong accepted "
                              f"{result['association']['wrong_accepted']}", flush=True)
    chosen = [r for k, r in done.items() if k[4:] == (args.method, args.steps, args.loops)
              and k[0] in args.worlds and k[2] in args.profiles and k[1] < args.seeds]
    table = summarise(chosen) + "\n\n" + association_table(chosen)
    (out / "table.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
