"""Particle filters next to the EKF methods: ATE, association precision/recall and time per
step of ``fastslam2`` and ``ufastslam`` at 10, 40 and 100 particles beside ``nn``, ``jcbb``
and ``vorslam``, on simulated runs of the arched corridor and the loop world (default
odometry noise), and the Kümmerle relations error on the Intel log.

Every run goes through :func:`vorslam.runner.run_log` (the files of ``vorslam run``) and is
evaluated with :func:`vorslam.cli.eval.evaluate_run_truth` (or ``evaluate_run_relations``).
A particle filter writes the *best particle of each step* as it goes; its final best
particle's own path and associations (``FastSLAM.best_records``) are evaluated too
(column "final"), since lineage switches make the online trajectory a patchwork. Each
particle run uses its own filter seed (the simulation seed): with one filter seed for
all simulations the runs share their sampling noise and the seed-to-seed spread is
underestimated.

Sensitivity rows: ``Q=sim`` runs the particle filters (40 particles) with the
simulator's own odometry error as process noise instead of the paper's conservative
(1 cm, 1 cm, 4°) — a particle filter injects its process noise into the samples, so the
setting matters more than for an EKF; ``--es-seeds`` adds 10-particle rows with the
evolution-strategy moves of Li et al. 2008. No run writes the occupancy grid (every method
pays it alike and no metric reads it). "ms/step" is the wall time of the whole run
(reading, filtering, writing) over its scans.

Results are appended as they come, one JSON line per run (``runs.jsonl``); a second
invocation skips the runs already there, so an interrupted study resumes. The markdown
table is printed and written to ``particle_study.md``.

    python examples/particle_study.py --out study            # the full study (~1 h)
    python examples/particle_study.py --out quick --seeds 1 --no-intel   # a smoke run
    python examples/particle_study.py --out study --table-only   # table of runs.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from vorslam.cli.eval import evaluate_run_relations, evaluate_run_truth
from vorslam.config import Config, with_overrides
from vorslam.io.results import StepFiles
from vorslam.runner import run_log
from vorslam.sim import load_world, simulate, write_simulation

REPO = Path(__file__).resolve().parents[1]
WORLDS = ("arched_corridor", "loop")
EKF_METHODS = ("nn", "jcbb", "vorslam")
PARTICLE_METHODS = ("fastslam2", "ufastslam")
PARTICLES = (10, 40, 100)
INTEL = Path(os.environ.get("VORSLAM_SHARED_DATA", REPO.parent / "shared" / "data")) / "intel"


# The simulator's default odometry error per step (1 cm, 1 cm, 1°) as the filter's process
# noise, for the sensitivity rows: the particle filters inject their process noise into
# the samples, so the paper's conservative 4° heading costs them more than the EKF.
Q_SIMULATOR = {"ekf.q_xy": 0.01, "ekf.q_theta": float(np.deg2rad(1.0))}


def variants(seeds: int, seeds_100: int, q_seeds: int, es_seeds: int = 0
             ) -> list[tuple[str, str, int | None, int, dict]]:
    """``(label, method, particles, seeds, overrides)`` of every table row."""
    rows: list[tuple[str, str, int | None, int, dict]] = [
        (m, m, None, seeds, {}) for m in EKF_METHODS]
    for method in PARTICLE_METHODS:
        for n in PARTICLES:
            rows.append((method, method, n, seeds_100 if n == 100 else seeds, {}))
    if q_seeds:
        for method in PARTICLE_METHODS:
            rows.append((f"{method} Q=sim", method, 40, q_seeds, Q_SIMULATOR))
    if es_seeds:
        for method in PARTICLE_METHODS:
            rows.append((f"{method} ES", method, 10, es_seeds, {"fastslam.evolution": True}))
    return rows


def config_for(method: str, particles: int | None, seed: int, overrides: dict) -> Config:
    # No occupancy grid: it costs every method the same and no metric reads it.
    settings: dict = {"pipeline.method": method, "output.occupancy": False, **overrides}
    if particles is not None:
        settings.update({"fastslam.particles": particles, "fastslam.seed": seed})
    return with_overrides(Config(), settings)


def write_final(slam, out: Path) -> None:
    """The final best particle's own history as the per-scan files of a run."""
    out.mkdir(parents=True, exist_ok=True)
    files = StepFiles(out)
    for record in slam.best_records():
        files.write(record)
    files.close()


def truth_metrics(report: dict) -> dict:
    association = report.get("association", {})
    return {"ate_rmse_m": report["trajectory"]["ate_rmse_m"],
            "precision": association.get("precision"), "recall": association.get("recall"),
            "wrong": association.get("wrong_accepted"),
            "duplicates": association.get("duplicate_features"),
            "nees_mean": report.get("consistency", {}).get("nees_mean")}


def relation_metrics(report: dict) -> dict:
    return {"rel_all_m": report["all"]["translational_m"]["mean"],
            "rel_all_std_m": report["all"]["translational_m"]["std"],
            "rel_consecutive_m": report["consecutive"]["translational_m"]["mean"],
            "rel_long_m": report["long"]["translational_m"]["mean"],
            "rel_all_deg": report["all"]["rotational_deg"]["mean"],
            "relations_used": report["relations_used"]}


def run_one(log: Path, run_dir: Path, config: Config, evaluate, keep: bool) -> dict:
    """One run: run_log, evaluation of the written files and, for particle filters, of the
    final best particle's history."""
    started = time.perf_counter()
    result = run_log(log, run_dir, config, handle_sigterm=False)
    wall = time.perf_counter() - started
    summary = result.summary
    scans = max(summary["scans"], 1)
    row = {"scans": summary["scans"], "features": summary["features"],
           "wall_s": wall, "ms_per_step": 1e3 * summary["wall_time_s"] / scans}
    timings = summary["timings"]
    if "step" in timings:
        row["filter_ms_median"] = timings["step"]["median_ms"]
    row.update(evaluate(run_dir))
    slam = result.slam
    if hasattr(slam, "best_records"):
        final_dir = run_dir / "final"
        write_final(slam, final_dir)
        row.update({f"final_{k}": v for k, v in evaluate(final_dir).items()})
        row["resamples"] = slam.counters.get("resamples", 0)
        row["matched_unannounced"] = slam.counters.get("matched_unannounced", 0)
        row["n_eff_median"] = float(np.median(slam.effective_sizes))
    if not keep:
        shutil.rmtree(run_dir, ignore_errors=True)
    return row


def load_done(path: Path) -> tuple[list[dict], set[tuple]]:
    """The runs already in ``runs.jsonl`` and their keys (dataset, seed, label, particles).
    A line that is not a JSON object (e.g. cut by a kill) raises ``ValueError`` naming
    the file and line: delete it and the run is redone."""
    rows: list[dict] = []
    keys: set[tuple] = set()
    if path.is_file():
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                keys.add((row["dataset"], row["seed"], row["method"], row["particles"]))
            except (json.JSONDecodeError, KeyError, TypeError) as error:
                raise ValueError(f"{path}:{number}: not a run record ({error})") from None
            rows.append(row)
    return rows, keys


def simulations(out: Path, seeds: int) -> dict[tuple[str, int], Path]:
    sims = {}
    for world_name in WORLDS:
        world = load_world(REPO / "data" / "worlds" / f"{world_name}.geojson")
        for seed in range(1, seeds + 1):
            sim_dir = out / "sims" / f"{world_name}_{seed}"
            if not (sim_dir / "corners.csv").is_file():
                write_simulation(simulate(world, seed), sim_dir)
            sims[(world_name, seed)] = sim_dir
    return sims


def fmt(values: list, digits: int = 3, scale: float = 1.0) -> str:
    values = [v * scale for v in values if v is not None and np.isfinite(v)]
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def table(rows: list[dict]) -> str:
    """The markdown tables: simulated worlds (mean ± std over seeds) and Intel."""
    lines = []
    for world in WORLDS:
        lines += [f"### {world} (default odometry noise)", "",
                  "| method | N | seeds | ATE m | ATE final m | precision | final prec. | "
                  "recall | final rec. | wrong final | dup. final | ms/step | N_eff/N |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for method, particles in _row_keys(rows, world):
            sel = [r for r in rows if r["dataset"] == world and r["method"] == method
                   and r["particles"] == particles]
            n = "" if particles is None else str(particles)
            neff = fmt([r["n_eff_median"] / particles for r in sel if "n_eff_median" in r], 2) \
                if particles else "–"

            def final(key: str, sel=sel) -> list:
                # The EKF methods have one history: their final is their online result.
                return [r.get(f"final_{key}", r[key]) for r in sel]

            lines.append(
                f"| {method} | {n} | {len(sel)} | {fmt([r['ate_rmse_m'] for r in sel])} | "
                f"{fmt(final('ate_rmse_m'))} | {fmt([r['precision'] for r in sel], 4)} | "
                f"{fmt(final('precision'), 4)} | {fmt([r['recall'] for r in sel], 4)} | "
                f"{fmt(final('recall'), 4)} | {fmt(final('wrong'), 1)} | "
                f"{fmt(final('duplicates'), 1)} | {fmt([r['ms_per_step'] for r in sel], 1)} | "
                f"{neff} |")
        lines.append("")
    lines += paired(rows)
    intel = [r for r in rows if r["dataset"] == "intel"]
    if intel:
        lines += ["### Intel (910 scans, raw odometry; relations with both ends matched)", "",
                  "| method | N | all m | consecutive m | long m | all ° | final all m | "
                  "final long m | ms/step |", "|---|---|---|---|---|---|---|---|---|"]
        for method, particles in _row_keys(rows, "intel"):
            sel = [r for r in intel if r["method"] == method and r["particles"] == particles]
            n = "" if particles is None else str(particles)
            lines.append(
                f"| {method} | {n} | {fmt([r['rel_all_m'] for r in sel])} | "
                f"{fmt([r['rel_consecutive_m'] for r in sel])} | "
                f"{fmt([r['rel_long_m'] for r in sel])} | "
                f"{fmt([r['rel_all_deg'] for r in sel], 2)} | "
                f"{fmt([r.get('final_rel_all_m') for r in sel])} | "
                f"{fmt([r.get('final_rel_long_m') for r in sel])} | "
                f"{fmt([r['ms_per_step'] for r in sel], 1)} |")
        lines.append("")
    return "\n".join(lines)


# The claim of the iterated-UPF paper (docs/method.md ref. 6): 10 iterated-unscented
# particles do as well as 40 plain FastSLAM ones. Compared seed by seed (the same
# simulation), since the spread between seeds is far larger than between the methods;
# the plain filter's own 10 against 40 and the two filters at 10 say whether the claim is
# about the unscented proposal at all.
PAIRS = ((("ufastslam", 10), ("fastslam2", 40)), (("fastslam2", 10), ("fastslam2", 40)),
         (("ufastslam", 10), ("fastslam2", 10)), (("ufastslam", 10), ("ufastslam", 40)))
PAIR_METRICS = (("ate_rmse_m", "ATE m", 3), ("final_ate_rmse_m", "ATE final m", 3),
                ("precision", "precision", 4), ("recall", "recall", 4))


def paired(rows: list[dict]) -> list[str]:
    """Markdown lines: per world and pair ``A - B`` of :data:`PAIRS`, the seed-by-seed
    difference (mean ± std over the seeds both have) and on how many seeds A did better
    (smaller ATE, larger precision or recall)."""
    lines = ["### Seed by seed: A minus B (on how many seeds A is better)", "",
             "| world | A | B | seeds | " + " | ".join(f"Δ {name}" for _, name, _ in PAIR_METRICS)
             + " |", "|---|---|---|---|" + "---|" * len(PAIR_METRICS)]
    found = False
    for world in WORLDS:
        for pair in PAIRS:
            by_seed = [{r["seed"]: r for r in rows if r["dataset"] == world
                        and r["method"] == method and r["particles"] == n} for method, n in pair]
            seeds = sorted(set(by_seed[0]) & set(by_seed[1]))
            if not seeds:
                continue
            found = True
            cells = []
            for key, _, digits in PAIR_METRICS:
                diff = [by_seed[0][s][key] - by_seed[1][s][key] for s in seeds]
                better = sum(d < 0 if "ate" in key else d > 0 for d in diff)
                cells.append(f"{fmt(diff, digits)} ({better})")
            lines.append(f"| {world} | {pair[0][0]} {pair[0][1]} | {pair[1][0]} {pair[1][1]} | "
                         f"{len(seeds)} | " + " | ".join(cells) + " |")
    return lines + [""] if found else []


def _row_keys(rows: list[dict], dataset: str) -> list[tuple[str, int | None]]:
    keys = []
    labels = EKF_METHODS + PARTICLE_METHODS + tuple(
        f"{m} {v}" for v in ("Q=sim", "ES") for m in PARTICLE_METHODS)
    for method in labels:
        for particles in (None,) + PARTICLES:
            if any(r["dataset"] == dataset and r["method"] == method
                   and r["particles"] == particles for r in rows):
                keys.append((method, particles))
    return keys


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("particle_study"),
                        help="folder for simulations, runs.jsonl and the table")
    parser.add_argument("--seeds", type=int, default=10, help="simulation seeds per world")
    parser.add_argument("--seeds-100", type=int, default=5,
                        help="seeds for the 100-particle rows (the slowest)")
    parser.add_argument("--q-seeds", type=int, default=5,
                        help="seeds of the 40-particle rows with the simulator's odometry "
                             "noise as process noise (0: none)")
    parser.add_argument("--es-seeds", type=int, default=0,
                        help="seeds of the 10-particle rows with the evolution-strategy moves "
                             "of Li et al. 2008 (0: none)")
    parser.add_argument("--no-intel", action="store_true", help="skip the Intel log")
    parser.add_argument("--intel-seeds", type=int, default=2,
                        help="filter seeds of the particle filters on Intel")
    parser.add_argument("--keep-runs", action="store_true", help="keep every run folder")
    parser.add_argument("--table-only", action="store_true",
                        help="run nothing: make the table from OUT/runs.jsonl as it is")
    args = parser.parse_args()
    out = args.out
    jsonl = out / "runs.jsonl"
    if args.table_only:
        if not jsonl.is_file():
            parser.error(f"--table-only: {jsonl} does not exist")
        rows, _ = load_done(jsonl)
        write_table(rows, out)
        return
    out.mkdir(parents=True, exist_ok=True)
    rows, done = load_done(jsonl)
    sims = simulations(out, args.seeds)
    plan = []
    for label, method, particles, seeds, overrides in variants(
            args.seeds, args.seeds_100, args.q_seeds, args.es_seeds):
        for world in WORLDS:
            for seed in range(1, seeds + 1):
                plan.append((world, seed, label, method, particles, overrides))
    if not args.no_intel and (INTEL / "intel-910scans-odom.clf").is_file():
        for label, method, particles, _, overrides in variants(1, 1, 0):
            for seed in range(args.intel_seeds if particles else 1):
                plan.append(("intel", seed, label, method, particles, overrides))
    # Seed by seed, so a partial study already has every row of the table.
    plan.sort(key=lambda k: (k[1], k[4] or 0, k[0], k[2]))
    started = time.perf_counter()
    with open(jsonl, "a", encoding="utf-8") as sink:
        for dataset, seed, label, method, particles, overrides in plan:
            if (dataset, seed, label, particles) in done:
                continue
            config = config_for(method, particles, seed, overrides)
            name = f"{dataset}_{seed}_{label.replace(' ', '_').replace('=', '')}{particles or ''}"
            if dataset == "intel":
                log = INTEL / "intel-910scans-odom.clf"
                relations = INTEL / "intel.relations"

                def evaluate(run_dir, relations=relations):
                    return relation_metrics(evaluate_run_relations(run_dir, relations).as_dict())
            else:
                sim_dir = sims[(dataset, seed)]
                log = sim_dir / "log.clf"

                def evaluate(run_dir, sim_dir=sim_dir):
                    return truth_metrics(evaluate_run_truth(run_dir, sim_dir).as_dict())
            row = {"dataset": dataset, "seed": seed, "method": label, "particles": particles}
            row.update(run_one(log, out / "runs" / name, config, evaluate, args.keep_runs))
            rows.append(row)
            sink.write(json.dumps(row) + "\n")
            sink.flush()
            print(f"[{time.perf_counter() - started:7.0f} s] {name}: "
                  + ", ".join(f"{k} {v:.4g}" for k, v in row.items()
                              if isinstance(v, float) and k in (
                                  "ate_rmse_m", "final_ate_rmse_m", "precision", "recall",
                                  "rel_all_m", "final_rel_all_m", "ms_per_step")),
                  flush=True)
    write_table(rows, out)


def write_table(rows: list[dict], out: Path) -> None:
    """Print the markdown table of ``rows`` and write it to ``out/particle_study.md``."""
    text = table(rows)
    (out / "particle_study.md").write_text(text + "\n", encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
