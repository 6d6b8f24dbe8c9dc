"""Map recovery after tracking loss: final ATE of disturbed runs against undisturbed ones,
with map segments, and with absolute fixes only at the start and the end of the run.

For each world and seed, the same path simulated undisturbed, with a blackout (no scans
for ``--blackout`` s from t = 15 s), with a kidnap (at drive step 75 the robot is
carried 2 m forward and turned 45°) and with a far kidnap (at drive step 100, 10 m back
along its path and turned 46°: beyond the window relocalisation's ±3 m / ±1 rad, into the
mapped part). Every run uses laser odometry guessed by the wheel odometry
(``pipeline.predict_source = "scanmatch"``: the kidnap test needs it). Set-ups:

``segments``
    the default configuration: a loss starts a new map segment, which loops or
    re-observed features may join to the old one (relocalisation is off by default);
``window relocalisation`` / ``global relocalisation``
    the same with ``backend.relocalise_scans = 50`` and ``relocalise_search`` =
    ``window`` / ``global`` (place recognition without a prior);
``no segments``
    ``backend.segments = false``: the scans after the loss are forced into the old map
    (what the system did before segments);
``fixes 20 %``
    fixes at 1 Hz, σ = 0.5 m, only during the first and last 20 % of the run
    (``--fix-outage``), loop closure and relocalisation off: the segments can be joined by
    the fixes alone;
``RTK 20 %``
    the same with σ = 0.05 m (RTK-grade fixes, as in Zhang et al. 2020);
``… bridged``
    ``backend.bridge_gaps = true``: the blackout keeps its dead-reckoned motion as a factor
    with an inflated covariance (run on the blackout only: nothing else changes).

Prints a Markdown table: per world, set-up and condition, the mean final ATE (RMSE of
``trajectory.tum`` against the truth, no alignment: the map frame is the true start), the
mean ratio to the undisturbed run of the same seed and set-up, the losses found, how
the segments were joined, and of the ``relocalised`` joins how many were right (the
segment's RMS error against the truth within 0.3 m of the undisturbed run's ATE) and
wrong. ``--setups`` and ``--conditions`` run a subset (names as in the table).

    python examples/tracking_study.py --seeds 2 --steps 200
    python examples/tracking_study.py --seeds 3 --worlds office_loop \
        --setups segments "window relocalisation" "global relocalisation" \
        --conditions undisturbed "kidnap 2 m / 45°" "kidnap 10 m back / 46°"
"""

from __future__ import annotations

import argparse
import math
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from vorslam.config import Config, with_overrides
from vorslam.io.fixes import write_fixes
from vorslam.io.results import read_csv_columns
from vorslam.io.tum import read_tum
from vorslam.runner import run_log
from vorslam.sim.simulate import FixModel, Kidnap, TimeWindow, simulate, write_simulation
from vorslam.sim.world import load_world

WORLDS = Path(__file__).resolve().parents[1] / "data" / "worlds"
PERIOD = 0.2  # s between simulated scans


def final_ate(run_dir: Path, sim_dir: Path) -> float:
    """RMSE (m) of the final trajectory's positions against the truth, by timestamp."""
    run = read_tum(run_dir / "trajectory.tum")
    truth = read_tum(sim_dir / "groundtruth.tum")
    true_by_stamp = dict(zip(truth.stamps, truth.poses, strict=True))
    errors = [np.hypot(*(p[:2] - true_by_stamp[s][:2]))
              for s, p in zip(run.stamps, run.poses, strict=True)]
    return float(np.sqrt(np.mean(np.square(errors))))


def segment_rms(run_dir: Path, sim_dir: Path, first: int, last: int) -> float:
    """RMSE (m) of the final trajectory's positions against the truth over the scans
    ``first..last`` (log indices: the truth has one row per scan)."""
    run = read_tum(run_dir / "trajectory.tum")
    truth = read_tum(sim_dir / "groundtruth.tum")
    stamps = set(truth.stamps[first:last + 1])
    true_by_stamp = dict(zip(truth.stamps, truth.poses, strict=True))
    errors = [np.hypot(*(p[:2] - true_by_stamp[s][:2]))
              for s, p in zip(run.stamps, run.poses, strict=True) if s in stamps]
    return float(np.sqrt(np.mean(np.square(errors)))) if errors else float("inf")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--blackout", type=float, default=10.0, help="seconds")
    parser.add_argument("--worlds", nargs="+", default=["arched_corridor", "loop"])
    parser.add_argument("--setups", nargs="+", default=None, help="run only these set-ups")
    parser.add_argument("--conditions", nargs="+", default=None,
                        help="run only these conditions")
    args = parser.parse_args()
    duration = args.steps * PERIOD
    outage = TimeWindow(0.2 * duration, 0.6 * duration)
    kidnap = Kidnap(75, (2.0, 0.0, math.radians(45.0)))
    conditions = {"undisturbed": {}, f"blackout {args.blackout:g} s":
                  {"blackouts": [TimeWindow(15.0, args.blackout)]},
                  "kidnap 2 m / 45°": {"kidnaps": [kidnap]},
                  "kidnap 10 m back / 46°": {"kidnaps": [Kidnap(100, (-10.0, 0.0, 0.8))]}}
    if args.steps <= 120:  # the far kidnap needs a run that goes on after step 100
        del conditions["kidnap 10 m back / 46°"]
    if args.conditions:
        conditions = {k: v for k, v in conditions.items()
                      if k in args.conditions or k.startswith("blackout")
                      and "blackout" in args.conditions}
    base = {"pipeline.predict_source": "scanmatch"}
    setups = {
        "segments": with_overrides(Config(), base),
        "window relocalisation": with_overrides(Config(), {
            **base, "backend.relocalise_scans": 50, "backend.relocalise_search": "window"}),
        "global relocalisation": with_overrides(Config(), {
            **base, "backend.relocalise_scans": 50, "backend.relocalise_search": "global"}),
        "no segments": with_overrides(Config(), {**base, "backend.segments": False}),
    }
    fixes_only = with_overrides(Config(), {**base, "loops.enabled": False,
                                           "backend.relocalise_scans": 0})
    setups["fixes 20 %"] = setups["RTK 20 %"] = fixes_only
    bridged = {"backend.bridge_gaps": True}
    setups["segments, bridged"] = with_overrides(setups["segments"], bridged)
    setups["fixes 20 %, bridged"] = with_overrides(fixes_only, bridged)
    if args.setups:
        setups = {k: v for k, v in setups.items() if k in args.setups}
    fix_sigma = {k: v for k, v in {"fixes 20 %": 0.5, "RTK 20 %": 0.05}.items()
                 if k in setups}
    only_blackout = {"segments, bridged", "fixes 20 %, bridged"}
    print("| world | set-up | condition | final ATE (m) | ratio to undisturbed | losses found "
          "| segments joined | relocalised right / wrong |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for name in args.worlds:
            world = load_world(WORLDS / f"{name}.geojson")
            results: dict[tuple[str, str], list[tuple[float, int, Counter]]] = {}
            for seed in range(args.seeds):
                for number, (condition, disturbance) in enumerate(conditions.items()):
                    sim_dir = root / f"{name}_{seed}_{number}"
                    fix_files = {}
                    if not fix_sigma:
                        write_simulation(simulate(world, seed, steps=args.steps,
                                                  **disturbance), sim_dir)
                    for setup, sigma in fix_sigma.items():
                        # fixes have their own random stream: the log is the same each time
                        fixes = FixModel(1.0, sigma, outages=(outage,))
                        simulation = simulate(world, seed, steps=args.steps, fixes=fixes,
                                              **disturbance)
                        write_simulation(simulation, sim_dir)
                        fix_files[setup] = sim_dir / f"fixes_{sigma:g}.txt"
                        write_fixes(fix_files[setup], simulation.fixes)
                    if "fixes 20 %" in fix_files:
                        fix_files["fixes 20 %, bridged"] = fix_files["fixes 20 %"]
                    for setup, config in setups.items():
                        if setup in only_blackout and "blackout" not in condition:
                            continue
                        out = sim_dir / setup.replace(" ", "_").replace("%", "pc").replace(
                            ",", "")
                        result = run_log(sim_dir / "log.clf", out, config,
                                         fixes=fix_files.get(setup), handle_sigterm=False)
                        joins: Counter = Counter()
                        relocalised: list[float] = []
                        if (out / "segments.csv").exists():
                            rows = read_csv_columns(out / "segments.csv")
                            joins.update(str(v) for v in rows["joined_by"][1:])
                            relocalised = [segment_rms(out, sim_dir, int(a), int(b))
                                           for how, a, b in zip(rows["joined_by"],
                                                                rows["first_scan"],
                                                                rows["last_scan"],
                                                                strict=True)
                                           if how == "relocalised"]
                        results.setdefault((setup, condition), []).append(
                            (final_ate(out, sim_dir), len(result.summary["tracking_losses"]),
                             joins, relocalised))
            for setup in setups:
                reference = setup.replace(", bridged", "")  # the undisturbed runs are alike
                plain = [r[0] for r in results.get((reference, "undisturbed"), [])]
                for condition in conditions:
                    rows = results.get((setup, condition))
                    if rows is None:
                        continue
                    ate = [r[0] for r in rows]
                    ratio = ("-" if condition == "undisturbed" or not plain else
                             f"{np.mean(np.divide(ate, plain)):.2f}")
                    right = wrong = 0
                    for seed_rows, r in enumerate(rows):
                        bound = (plain[seed_rows] if plain else 0.0) + 0.3
                        right += sum(e <= bound for e in r[3])
                        wrong += sum(e > bound for e in r[3])
                    joins = sum((r[2] for r in rows), Counter())
                    joined = ", ".join(f"{k} {v}" for k, v in sorted(joins.items())) or "-"
                    losses = "/".join(str(r[1]) for r in rows)
                    print(f"| {name} | {setup} | {condition} | {np.mean(ate):.3f} "
                          f"({', '.join(f'{a:.3f}' for a in ate)}) | {ratio} | {losses} | "
                          f"{joined} | {right} / {wrong} |")


if __name__ == "__main__":
    main()
