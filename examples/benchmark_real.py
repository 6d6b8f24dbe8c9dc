"""The real-log benchmark of the README: nn, jcbb, vorslam and vorslam --config paper on the
public logs of ``../shared/data``, scored against their references.

- Intel ``intel-910scans-odom.clf`` (raw odometry) against ``intel.relations`` (Kümmerle
  et al. 2009; relations with both ends within 1 ms of a scan; target below 0.036 m);
- MIT CSAIL ``mit-csail.clf.gz`` (raw) against the corrected poses of
  ``csail-course-robotlaser1.log`` (ATE after SE(2) alignment; target 0.10 m);
- ACES, Freiburg 079, the MIT infinite corridor and the Freiburg campus: their corrected
  logs made SLAM inputs by ``vorslam perturb`` (seeds 1, 2, 3 by default), ATE against
  the corrected poses (target 0.15 m). The campus and corridor logs have constant
  timestamps: they run with ``--time-from-index 0.1`` and are paired with their reference
  by scan order.
- Full length (not in the default ``--logs``: 5-10 minutes each): the whole Intel log
  ``intel.log.gz`` (13631 scans), MIT CSAIL and the whole raw Freiburg 079 log
  ``fr079-complete.log.gz``, each against all its Kümmerle relations, and
  ``csail-full-perturbed``: the raw CSAIL log with more odometry noise (``vorslam
  perturb``'s model, 0.01 m/m and 0.3 °/m, seeds 1..N) against the same relations. Their
  table puts the published rows beside ours (Hess et al. 2016, Table II: Cartographer's
  translational and rotational errors and the graph-mapping and GMapping errors it cites;
  Cartographer's real-time factor is wall time on a workstation, ours CPU time).

Every run goes through :func:`vorslam.runner.run_log` (the files of ``vorslam run``, one
folder per run under ``OUT/runs``) and is scored twice: its final answer
(``trajectory.tum``) and, when the run wrote one, the online estimate
(``trajectory_online.tum``: each scan's pose as estimated at that scan). Each run's row is
appended to ``OUT/results.jsonl`` as soon as it is scored (a re-run skips the rows already
there); the markdown table is written to ``OUT/benchmark_real.md`` and printed.
``--figures DIR`` draws the occupancy grid of the vorslam run of each log with its
trajectories (PNG).

    python examples/benchmark_real.py --out out/real                      # everything
    python examples/benchmark_real.py --out out/real --logs intel csail --figures examples/figures
    python examples/benchmark_real.py --out out/real --logs aces --seeds 1 --methods vorslam
    python examples/benchmark_real.py --out out/full --methods vorslam \
        --logs intel-full csail-full fr079-full csail-full-perturbed

``OUT/benchmark_real.md`` holds every run made into ``OUT`` so far.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from vorslam.cli.eval import evaluate_run_reference, evaluate_run_relations
from vorslam.config import load_config, preset, with_overrides
from vorslam.io.logs import open_log
from vorslam.io.options import LogOptions
from vorslam.io.runs import ONLINE_TRAJECTORY, TRAJECTORY
from vorslam.io.tum import read_tum, write_tum
from vorslam.runner import run_log

DATA = Path(os.environ.get("VORSLAM_SHARED_DATA",
                          Path(__file__).resolve().parents[1].parent / "shared" / "data"))
MATCH_TOLERANCE = 1e-3  # s

# name: (raw log or None, kind of reference, reference or the corrected log to perturb,
#        seconds per scan when the log's timestamps are unusable)
LOGS = {
    "intel": ("intel/intel-910scans-odom.clf", "relations", "intel/intel.relations", None),
    "csail": ("mit-csail/mit-csail.clf.gz", "carmen",
              "mit-csail/csail-course-robotlaser1.log", None),
    "aces": (None, "perturb", "aces/aces-corrected.log.gz", None),
    "fr079": (None, "perturb", "fr079/freiburg-079-corrected.log.gz", None),
    "corridor": (None, "perturb", "mit-infinite-corridor/infinite-corridor-corrected.log.gz",
                 0.1),
    "campus": (None, "perturb", "freiburg-campus/freiburg-campus-corrected.log.gz", 0.1),
    "intel-full": ("intel/intel.log.gz", "relations", "intel/intel.relations", None),
    "csail-full": ("mit-csail/mit-csail.clf.gz", "relations", "mit-csail/mit-csail.relations",
                   None),
    "fr079-full": ("fr079/fr079-complete.log.gz", "relations", "fr079/fr079.relations", None),
    "csail-full-perturbed": ("mit-csail/mit-csail.clf.gz", "relations-perturb",
                             "mit-csail/mit-csail.relations", None),
}
FULL_LENGTH = ("intel-full", "csail-full", "fr079-full", "csail-full-perturbed")
"""Logs run only when asked for (``--logs``): several minutes each."""
PERTURBED = ("perturb", "relations-perturb")
"""Reference kinds whose log is a perturbed copy, one per seed."""
RAW_LOG_NOISE = {"per_metre": 0.01, "per_metre_theta": math.radians(0.3)}
"""The extra odometry noise of ``relations-perturb`` copies (``vorslam perturb
--per-metre 0.01 --per-metre-theta 0.3``): a raw log already has its own odometry error."""

PUBLISHED = {
    # log: (Cartographer m mean, std, deg mean, std; graph mapping m; GMapping m;
    #       Cartographer's real-time factor, wall time)
    "intel-full": (0.0229, 0.0239, 0.45, 1.34, 0.031, 0.070, 15.0),
    "csail-full": (0.0319, 0.0363, 0.37, 0.37, 0.004, 0.049, 12.0),
    "fr079-full": (0.0452, 0.0354, 0.54, 0.72, 0.056, 0.061, 17.0),
}
"""Hess et al. (2016), Table II (relations error of Kümmerle et al. 2009): what the
full-length rows are compared with; the perturbed CSAIL copies with CSAIL's row."""

# method label: (preset, overrides)
METHODS = {
    "nn": ("default", {"pipeline.method": "nn"}),
    "jcbb": ("default", {"pipeline.method": "jcbb"}),
    "vorslam": ("default", {"pipeline.method": "vorslam"}),
    "vorslam-paper": ("paper", {"pipeline.method": "vorslam",
                                "pipeline.predict_source": "scanmatch"}),
    "vorslam-dataset": ("dataset", {"pipeline.method": "vorslam"}),
}
"""``vorslam-paper`` is the paper's configuration (no loops, no standstill skip, the
literal shape checks) with laser odometry as the prediction: the paper's constant process
noise on raw wheel odometry is not a configuration anyone would run on these logs, and
the benchmark measures the method, not its odometry. ``vorslam-dataset`` is ``vorslam``
with the log's own file of ``data/configs`` (:data:`DATASET_CONFIGS`), run only on the logs
that have one."""

CONFIGS = Path(__file__).resolve().parents[1] / "data" / "configs"
DATASET_CONFIGS = {"csail": "mit-csail.toml", "csail-full": "mit-csail.toml",
                   "csail-full-perturbed": "mit-csail.toml"}
"""The per-dataset configuration files (``data/configs``) and the logs they are for."""


def prepare(name: str, seed: int, work: Path) -> tuple[Path, str, Path, float | None] | None:
    """The input log, the kind and file of its reference, and the time per scan to stamp
    it with (None: its own timestamps); None when the data are absent."""
    log, kind, reference, time_step = LOGS[name]
    if kind == "carmen":
        log_path, source = DATA / log, DATA / reference
        if not (log_path.exists() and source.exists()):
            return None
        ref_path = work / f"{name}.reference.tum"
        if not ref_path.exists():
            work.mkdir(parents=True, exist_ok=True)
            scans = list(open_log(source))
            write_tum(ref_path, [s.stamp for s in scans], np.array([s.odometry for s in scans]))
        return log_path, "tum", ref_path, time_step
    if kind == "relations":
        log_path, ref_path = DATA / log, DATA / reference
        return (log_path, kind, ref_path, time_step) \
            if log_path.exists() and ref_path.exists() else None
    if kind == "relations-perturb":
        source, ref_path = DATA / log, DATA / reference
        if not (source.exists() and ref_path.exists()):
            return None
        from vorslam.sim.perturb import ProportionalNoise, perturb_log

        work.mkdir(parents=True, exist_ok=True)
        log_path = work / f"{name}-s{seed}.log.gz"
        if not log_path.exists():
            perturb_log(source, log_path, np.random.default_rng(seed),
                        ProportionalNoise(**RAW_LOG_NOISE))
        return log_path, "relations", ref_path, time_step
    source = DATA / reference
    if not source.exists():
        return None
    from vorslam.sim.perturb import perturb_log

    work.mkdir(parents=True, exist_ok=True)
    log_path = work / f"{name}-s{seed}.log.gz"
    ref_path = work / f"{name}-s{seed}.reference.tum"
    if not (log_path.exists() and ref_path.exists()):
        perturb_log(source, log_path, np.random.default_rng(seed))
    return log_path, "tum", ref_path, time_step


def score(kind: str, reference: Path, run_dir: Path, trajectory: str, by_order: bool) -> dict:
    """The error of a run's trajectory file against the log's reference (``vorslam eval``'s
    functions, condensed to the table's figures)."""
    if kind == "relations":
        error = evaluate_run_relations(run_dir, reference, MATCH_TOLERANCE,
                                       trajectory).as_dict()
        return {"error_m": error["all"]["translational_m"]["mean"],
                "error_std_m": error["all"]["translational_m"]["std"],
                "consecutive_m": error["consecutive"]["translational_m"]["mean"],
                "long_m": error["long"]["translational_m"]["mean"],
                "error_deg": error["all"]["rotational_deg"]["mean"],
                "error_deg_std": error["all"]["rotational_deg"]["std"],
                "used": error["all"]["translational_m"]["count"]}
    ate = evaluate_run_reference(run_dir, reference, MATCH_TOLERANCE, trajectory,
                                 pair_by_order=by_order).as_dict()
    return {"error_m": ate["ate_rmse_m"], "error_max_m": ate["ate_max_m"],
            "used": ate["matched"]}


def run_one(name: str, seed: int, method: str, work: Path) -> dict | None:
    """One run and its scores (None: the log is absent)."""
    prepared = prepare(name, seed, work / "logs")
    if prepared is None:
        return None
    log_path, kind, reference, time_step = prepared
    base, overrides = METHODS[method]
    if base == "dataset":
        if name not in DATASET_CONFIGS:
            return None
        config = with_overrides(load_config(CONFIGS / DATASET_CONFIGS[name]), overrides)
    else:
        config = with_overrides(preset(base), overrides)
    out = work / "runs" / f"{name}-s{seed}-{method}"
    options = LogOptions(time_from_index=time_step)
    started = time.perf_counter()
    result = run_log(log_path, out, config, options)
    wall = time.perf_counter() - started
    summary = result.summary
    stages = summary["timings"]
    row = {"log": name, "seed": seed, "method": method, "scans": summary["scans"],
           "features": summary["features"], "wall_s": wall,
           "real_time_factor": summary["real_time_factor"],
           "real_time_factor_cpu": summary.get("real_time_factor_cpu"),
           "cpu_s": summary.get("cpu_time_s"),
           "peak_memory_mb": summary["peak_memory_mb"],
           "ms_per_scan": 1e3 * wall / max(summary["scans"], 1),
           "stage_median_ms": {k: v.get("median_ms") for k, v in stages.items()},
           "loops": summary["loops"].get("events", 0),
           "final": score(kind, reference, out, TRAJECTORY, time_step is not None)}
    if (out / ONLINE_TRAJECTORY).exists():
        row["online"] = score(kind, reference, out, ONLINE_TRAJECTORY, time_step is not None)
    return row


def errors(row: dict) -> tuple[float | None, float]:
    """The online and final errors of a row (m). Rows of the earlier output layout hold
    ``filtered`` (the filter as it ran: online) and, after loops, ``smoothed`` (final)."""
    if "final" in row:
        return row.get("online", {}).get("error_m"), row["final"]["error_m"]
    return row["filtered"]["error_m"], row.get("smoothed", row["filtered"])["error_m"]


def table(rows: list[dict]) -> str:
    """The markdown table: one row per log and method, mean ± std over seeds."""
    lines = ["| log | method | runs | scans | online error m | final error m | "
             "loops | real-time factor | RTF on CPU time | ms/scan | peak MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["log"], r["method"]) for r in rows},
                  key=lambda k: (list(LOGS).index(k[0]), list(METHODS).index(k[1])))

    def stat(values: list[float], digits: int = 3) -> str:
        if not values:
            return "–"
        if len(values) == 1:
            return f"{values[0]:.{digits}f}"
        return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"

    for log, method in keys:
        group = [r for r in rows if r["log"] == log and r["method"] == method]
        online = [e for e in (errors(r)[0] for r in group) if e is not None]
        final = [errors(r)[1] for r in group]
        metric = "relations" if LOGS[log][1].startswith("relations") else "ATE"
        cpu_factor = [r["real_time_factor_cpu"] for r in group if r.get("real_time_factor_cpu")]
        lines.append(
            f"| {log} ({metric}) | {method} | {len(group)} | {group[0]['scans']} | "
            f"{stat(online)} | {stat(final)} | {stat([r['loops'] for r in group], 0)} | "
            f"{stat([r['real_time_factor'] for r in group], 1)} | "
            f"{stat(cpu_factor, 1)} | "
            f"{stat([r['ms_per_scan'] for r in group], 1)} | "
            f"{stat([r['peak_memory_mb'] for r in group], 0)} |")
    return "\n".join(lines)


def _spread(group: list[dict], key: str, std_key: str, digits: int) -> str:
    """One run's final ``key`` ± its ``std_key`` over the relations; several runs' mean and
    range."""
    values = [r["final"][key] for r in group]
    if len(group) == 1:
        return f"{values[0]:.{digits}f} ± {group[0]['final'][std_key]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ({min(values):.{digits}f}–{max(values):.{digits}f})"


def published_table(rows: list[dict]) -> str:
    """The full-length rows against the published ones: per log (``vorslam`` runs, then
    ``vorslam-dataset`` runs with the log's ``data/configs`` file) the final
    relations error, translational m and rotational °, mean ± std over the relations (over
    seeds: the mean of the runs' means, their range in brackets), the online error, speed
    and memory, then Hess et al.'s figures."""
    lines = ["| log | runs | final m | final ° | online m | RTF on CPU | peak MB | "
             "Cartographer m | Cartographer ° | graph mapping m | GMapping m | "
             "Cartographer RTF (wall) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for log, method in ((name, method) for name in LOGS if name in FULL_LENGTH
                        for method in ("vorslam", "vorslam-dataset")):
        group = [r for r in rows if r["log"] == log and r["method"] == method
                 and "error_std_m" in r["final"]]
        if not group:
            continue
        label = log if method == "vorslam" else f"{log}, {DATASET_CONFIGS[log]}"
        published = PUBLISHED.get(log.replace("-perturbed", ""))
        online = [r["online"]["error_m"] for r in group if "online" in r]
        cpu = [r["real_time_factor_cpu"] for r in group if r.get("real_time_factor_cpu")]
        ours = (f"| {label} | {len(group)} | {_spread(group, 'error_m', 'error_std_m', 4)} | "
                f"{_spread(group, 'error_deg', 'error_deg_std', 2)} | ")
        ours += f"{np.mean(online):.4f} | " if online else "– | "
        ours += (f"{np.mean(cpu):.1f} | " if cpu else "– | ")
        ours += f"{max(r['peak_memory_mb'] for r in group):.0f} | "
        if published is None:
            ours += "– | – | – | – | – |"
        else:
            m, m_std, deg, deg_std, graph, gmapping, factor = published
            ours += (f"{m:.4f} ± {m_std:.4f} | {deg:.2f} ± {deg_std:.2f} | {graph:.3f} | "
                     f"{gmapping:.3f} | {factor:.0f} |")
        lines.append(ours)
    return "\n".join(lines) if len(lines) > 2 else ""


def draw_map(run_dir: Path, target: Path, title: str) -> None:
    """The occupancy grid of a run with its trajectories (online, final), as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = {}
    for line in (run_dir / "map.yaml").read_text().splitlines():
        key, _, value = line.partition(":")
        meta[key.strip()] = value.strip()
    resolution = float(meta["resolution"])
    origin = [float(v) for v in meta["origin"].strip("[]").split(",")]
    with open(run_dir / "map.pgm", "rb") as handle:
        header: list[bytes] = []
        while len(header) < 4:
            line = handle.readline()
            if not line.startswith(b"#"):  # comment lines in the PGM header
                header += line.split()
        width, height = int(header[1]), int(header[2])
        image = np.frombuffer(handle.read(), dtype=np.uint8).reshape(height, width)
    fig, ax = plt.subplots(figsize=(8, 8))
    extent = (origin[0], origin[0] + width * resolution, origin[1],
              origin[1] + height * resolution)
    ax.imshow(image, cmap="gray", extent=extent, origin="upper")
    if (run_dir / ONLINE_TRAJECTORY).exists():
        online = read_tum(run_dir / ONLINE_TRAJECTORY).poses
        ax.plot(online[:, 0], online[:, 1], lw=0.6, color="tab:blue",
                label="online (as estimated at each scan)")
    final = read_tum(run_dir / TRAJECTORY).poses
    ax.plot(final[:, 0], final[:, 1], lw=0.6, color="tab:red", label="final")
    ax.set_title(title)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=150, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmark_real"))
    parser.add_argument("--logs", nargs="+", choices=list(LOGS),
                        default=[name for name in LOGS if name not in FULL_LENGTH],
                        help="default: all but the full-length ones (" +
                             ", ".join(FULL_LENGTH) + ")")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seeds", type=int, default=3,
                        help="perturbation seeds of the corrected logs (1..N)")
    parser.add_argument("--figures", type=Path, default=None,
                        help="write the vorslam map of each log here as PNG")
    parser.add_argument("--jobs", type=int, default=1,
                        help="runs at once, each in its own process (default 1: the "
                             "wall-time real-time factor is then not shared with a second run)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = args.out / "results.jsonl"
    rows = [json.loads(line) for line in results.read_text().splitlines()
            if line.strip()] if results.exists() else []
    done = {(r["log"], r["seed"], r["method"]) for r in rows}
    todo = []
    for name in args.logs:
        seeds = range(1, args.seeds + 1) if LOGS[name][1] in PERTURBED else [0]
        todo += [(name, seed, method) for seed in seeds for method in args.methods
                 if (name, seed, method) not in done
                 and (METHODS[method][0] != "dataset" or name in DATASET_CONFIGS)]
    # Perturbed logs are made here, once, before runs that share them start in parallel.
    absent = set()
    for name, seed, _ in todo:
        if name not in absent and prepare(name, seed, args.out / "logs") is None:
            print(f"{name}: data absent under {DATA}, skipped")
            absent.add(name)
    todo = [job for job in todo if job[0] not in absent]
    # One fresh process per run: the peak memory a run reports (the process's maximum
    # resident size) is then its own, not the largest of the runs before it.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(args.jobs, 1), mp_context=context,
                             max_tasks_per_child=1) as pool:
        futures = {pool.submit(run_one, name, seed, method, args.out): (name, seed, method)
                   for name, seed, method in todo}
        for future in as_completed(futures):
            name, seed, method = futures[future]
            row = future.result()
            rows.append(row)
            with open(results, "a", encoding="utf-8") as handle:
                handle.write(json.dumps(row) + "\n")
            online, final = errors(row)
            print(f"{name} s{seed} {method}: final {final:.3f} m, "
                  f"online {'–' if online is None else f'{online:.3f}'} m, "
                  f"{row['loops']} loops, RTF {row['real_time_factor']:.1f} "
                  f"({row['real_time_factor_cpu']:.1f} on CPU time)", flush=True)
    if args.figures is not None and "vorslam" in args.methods:
        for name in args.logs:
            seed = 1 if LOGS[name][1] in PERTURBED else 0
            run_dir = args.out / "runs" / f"{name}-s{seed}-vorslam"
            if (run_dir / "map.pgm").exists():
                draw_map(run_dir, args.figures / f"map_{name}.png", f"{name}: vorslam")
    # Every run of OUT, not only this invocation's logs: runs in several invocations (as
    # the README's two commands do) make one table.
    text = table(rows)
    published = published_table(rows)
    if published:
        text += "\n\nFull length, against the published rows (Hess et al. 2016):\n\n" + published
    (args.out / "benchmark_real.md").write_text(text + "\n", encoding="utf-8")
    print(text)

if __name__ == "__main__":
    main()
