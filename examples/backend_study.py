"""The back-end study (factor-graph issue): is the final answer of a run never worse than
the online estimate and the raw odometry?

For each world, odometry-noise profile, seed and method (``nn``, ``jcbb``, ``vorslam``; the
default configuration, or ``--config paper`` / a TOML file, plus ``--set`` overrides) the
world is simulated (seeded; profiles ``default`` and ``paper`` for the arched corridor,
``default`` elsewhere, unless ``--noise``), the log is run by
:func:`vorslam.runner.run_log` and three trajectories are scored against the truth (ATE,
RMSE after SE(2) alignment, :func:`vorslam.evaluate.trajectory.absolute_trajectory_error`):

- **odometry**: the log's odometry poses (``odometry.tum``, written into the run folder);
- **online**: the causal per-scan estimate, ``trajectory_online.tum`` (a run of a version
  without that file: its ``trajectory.tum``, which then is the per-scan estimate);
- **final**: the run's answer, ``trajectory.tum`` (a version that still writes the pose
  graph's ``trajectory_smoothed.tum``: that file, its answer at the end of the run).

The three are scored on the same scans (those present in all three files). ``--real``
adds public logs (``../shared/data`` beside the clone), scored with the Kümmerle et al.
(2009) relations metric (mean translational error of all relations whose two ends match a
scan within 1 ms): ``intel`` (the 910-scan excerpt with raw odometry), ``intel-full``
(the whole Intel log), ``csail`` (MIT CSAIL) and ``fr079`` (the whole raw Freiburg 079
log); ``--stop-after N`` cuts them short.

Every simulation goes into ``OUT/sims/NAME`` and every run into its own folder
``OUT/runs/NAME`` (the files of ``vorslam run`` and ``score.json``); a finished run (one
with ``score.json``) is not redone, so an interrupted study continues where it stopped.
Each simulation and each run is its own process (``--jobs`` at once): a run that raises,
crashes or exceeds ``--timeout`` is reported and the study goes on. At the end the table
of every finished run under ``OUT`` (per world, noise, configuration and method: mean ±
std of the three errors over the seeds, and on how many seeds final ≤ online and final ≤
odometry) is printed and written to ``OUT/table.md``, one row per run to ``OUT/runs.csv``.

    python examples/backend_study.py --out study_backend --jobs 2
    python examples/backend_study.py --worlds arched_corridor --seeds 1-20 --jobs 2
    python examples/backend_study.py --worlds loop --seeds 1-10 --config paper
    python examples/backend_study.py --worlds --real intel intel-full csail
    python examples/backend_study.py --worlds my_world.geojson --seeds 4 9 --steps 600
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from multiprocessing.connection import wait  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VORSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
WORLDS = ("arched_corridor", "loop", "pilaster_gallery", "office_loop", "column_hall")
TWO_NOISES = ("arched_corridor",)
"""Worlds simulated with both odometry-noise profiles (``default`` and ``paper``)."""
METHODS = ("nn", "jcbb", "vorslam")
OTHER_METHODS = ("fastslam2", "ufastslam")
REAL = {
    "intel": ("intel/intel-910scans-odom.clf", "intel/intel.relations"),
    "intel-full": ("intel/intel.log.gz", "intel/intel.relations"),
    "csail": ("mit-csail/mit-csail.clf.gz", "mit-csail/mit-csail.relations"),
    "fr079": ("fr079/fr079-complete.log.gz", "fr079/fr079.relations"),
}
RELATION_MATCH = 1e-3  # s: both ends of a relation within this of a scan
TRUTH_MATCH = 1e-6  # s: simulated scans and the ground truth share their timestamps
ONLINE, FINAL, SMOOTHED = "trajectory_online.tum", "trajectory.tum", "trajectory_smoothed.tum"
SCORE, FAILED = "score.json", "failed.json"
CSV_FIELDS = ("world", "noise", "seed", "steps", "config", "method", "metric", "odometry_m",
              "online_m", "final_m", "online_file", "final_file", "poses", "scans", "loops",
              "features", "backend", "wall_s", "run")


@dataclass(frozen=True)
class Job:
    """One run of the study (a simulated world or a real log)."""

    name: str            # the run's folder under OUT/runs
    world: str           # world name (file stem) or real log name
    world_file: str      # the .geojson ("" for a real log)
    noise: str           # odometry-noise profile ("" for a real log)
    seed: int
    steps: int           # 0: the world's laps / the whole log
    method: str
    config: str          # preset name or TOML path
    sets: tuple[str, ...]
    config_label: str
    log: str = ""        # a real log's file
    relations: str = ""  # its relations file

    @property
    def sim_name(self) -> str:
        return f"{self.world}-{self.noise}-s{self.seed}" + (f"-n{self.steps}" if self.steps
                                                            else "")


# ----------------------------------------------------------------------------- scoring

def read_poses(path: Path) -> dict[str, np.ndarray]:
    """A TUM file's ``(3,)`` planar poses by timestamp as written."""
    from vorslam.io.tum import read_tum

    trajectory = read_tum(path)
    return dict(zip(trajectory.stamps, trajectory.poses, strict=True))


def trajectory_files(run_dir: Path) -> tuple[str, str]:
    """The online and the final trajectory files of a run, of this version or an older one
    (module docstring)."""
    online = ONLINE if (run_dir / ONLINE).is_file() else FINAL
    final = SMOOTHED if (run_dir / SMOOTHED).is_file() else FINAL
    return online, final


def common_poses(run_dir: Path, names: tuple[str, ...]) -> tuple[np.ndarray,
                                                                  list[np.ndarray]]:
    """Times ``(N,)`` s of the scans present in every file of ``names``, in the order of
    the last one, and each file's ``(N, 3)`` poses at them."""
    tables = [read_poses(run_dir / name) for name in names]
    stamps = [s for s in tables[-1] if all(s in table for table in tables[:-1])]
    times = np.array([float(s) for s in stamps])
    return times, [np.array([table[s] for s in stamps]).reshape(-1, 3) for table in tables]


def score_run(run_dir: Path, truth_file: Path | None, relations_file: Path | None) -> dict:
    """The odometry, online and final errors of a finished run folder, m: ATE RMSE against
    ``truth_file`` (TUM) or the relations metric against ``relations_file``."""
    from vorslam.evaluate.trajectory import (
        absolute_trajectory_error,
        match_times,
        relations_error,
    )
    from vorslam.io.runs import read_relations
    from vorslam.io.tum import read_tum

    online, final = trajectory_files(run_dir)
    times, poses = common_poses(run_dir, ("odometry.tum", online, final))
    errors = []
    if truth_file is not None:
        truth = read_tum(truth_file)
        i_run, i_truth = match_times(times, truth.timestamps, TRUTH_MATCH)
        for estimate in poses:
            errors.append(absolute_trajectory_error(estimate[i_run],
                                                    truth.poses[i_truth]).rmse)
        metric, used = "ate_rmse", len(i_run)
    else:
        relations = read_relations(str(relations_file))
        used = 0
        for estimate in poses:
            result = relations_error(times, estimate, relations, RELATION_MATCH)
            errors.append(float(result.translational.mean()) if result.used else float("nan"))
            used = result.used
        metric = "relations"
    return {"metric": metric, "odometry_m": errors[0], "online_m": errors[1],
            "final_m": errors[2], "online_file": online, "final_file": final,
            "poses": int(used)}


# ------------------------------------------------------------------ the child processes

def make_simulation(world_file: str, noise: str, seed: int, steps: int, folder: str) -> None:
    """Simulate a world into ``folder`` (written beside it, then renamed: a folder that
    exists is a whole simulation)."""
    from vorslam.sim import load_world, simulate
    from vorslam.sim.simulate import write_simulation

    target = Path(folder)
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    sim = simulate(load_world(world_file), seed, steps=steps or None, noise=noise)
    write_simulation(sim, partial)
    partial.rename(target)


def make_run(job: Job, out: str) -> None:
    """Run one job into ``OUT/runs/NAME`` and write its ``score.json``."""
    from vorslam.config import resolve_config, with_overrides
    from vorslam.io.logs import open_log
    from vorslam.io.tum import write_tum
    from vorslam.runner import run_log

    run_dir = Path(out) / "runs" / job.name
    config = with_overrides(resolve_config(job.config, list(job.sets)),
                            {"pipeline.method": job.method})
    if job.log:
        log, truth, relations = Path(job.log), None, Path(job.relations)
    else:
        sim_dir = Path(out) / "sims" / job.sim_name
        log, truth, relations = sim_dir / "log.clf", sim_dir / "groundtruth.tum", None
    stop_after = (job.steps or None) if job.log else None
    started = time.perf_counter()
    result = run_log(log, run_dir, config, stop_after=stop_after)
    wall = time.perf_counter() - started
    summary = result.summary
    if summary.get("interrupted"):
        raise RuntimeError("the run was interrupted")
    stamps, odometry = [], []
    for scan in open_log(log):
        if stop_after is not None and scan.index >= stop_after:
            break
        stamps.append(scan.stamp)
        odometry.append(scan.odometry)
    write_tum(run_dir / "odometry.tum", stamps, np.array(odometry).reshape(-1, 3))
    row = {**asdict(job), **score_run(run_dir, truth, relations),
           "scans": summary.get("scans"), "features": summary.get("features"),
           "loops": (summary.get("loops") or {}).get("events", 0), "wall_s": wall,
           "backend": summary.get("backend")}
    text = json.dumps(row, indent=1, default=str)
    (run_dir / (SCORE + ".partial")).write_text(text + "\n", encoding="utf-8")
    (run_dir / (SCORE + ".partial")).rename(run_dir / SCORE)


def _child(target: str, args: tuple, failure_file: str) -> None:
    """A process's body: the task, or its traceback into ``failure_file`` and exit 1."""
    try:
        {"simulate": make_simulation, "run": make_run}[target](*args)
    except BaseException as error:  # noqa: BLE001 - everything a task raises is a failure
        Path(failure_file).parent.mkdir(parents=True, exist_ok=True)
        Path(failure_file).write_text(json.dumps({
            "error": f"{type(error).__name__}: {error}",
            "traceback": traceback.format_exc()[-4000:]}) + "\n", encoding="utf-8")
        sys.exit(1)


def run_tasks(tasks: list[tuple[str, str, tuple, Path]], jobs: int, timeout: float | None,
              report) -> dict[str, str]:
    """Run ``(label, target, args, failure_file)`` tasks, ``jobs`` processes at once, each
    in a fresh process; ``report(label, error or None)`` as each ends. Returns the errors
    by label."""
    context = multiprocessing.get_context("spawn")
    pending = list(tasks)
    running: dict[int, tuple[object, str, Path, float]] = {}
    errors: dict[str, str] = {}

    def finished(process, label: str, failure: Path, error: str | None) -> None:
        if error is None and process.exitcode != 0:
            if failure.is_file():
                error = json.loads(failure.read_text())["error"]
            else:
                error = f"the process ended with code {process.exitcode}"
        if error is not None:
            errors[label] = error
        report(label, error)

    try:
        while pending or running:
            while pending and len(running) < max(jobs, 1):
                label, target, args, failure = pending.pop(0)
                failure.unlink(missing_ok=True)
                process = context.Process(target=_child, args=(target, args, str(failure)))
                process.start()
                running[process.sentinel] = (process, label, failure, time.monotonic())
            ready = wait(list(running), timeout=1.0)
            for sentinel in ready:
                process, label, failure, _ = running.pop(sentinel)
                process.join()
                finished(process, label, failure, None)
            if timeout:
                for sentinel, (process, label, failure, began) in list(running.items()):
                    if time.monotonic() - began > timeout:
                        process.kill()
                        process.join()
                        del running[sentinel]
                        finished(process, label, failure, f"over the {timeout:g} s timeout")
    except KeyboardInterrupt:
        # The children got the same Ctrl-C: runs end as interrupted (not finished).
        for process, label, _, _ in running.values():
            process.join(timeout=60)
            if process.is_alive():
                process.kill()
                process.join()
            errors[label] = "interrupted"
        raise
    return errors


# ---------------------------------------------------------------------- the study plan

def parse_seeds(texts: list[str]) -> list[int]:
    """Seeds from ``4``, ``1-20`` or several of them."""
    seeds: list[int] = []
    for text in texts:
        first, _, last = text.partition("-")
        try:
            low, high = int(first), int(last or first)
        except ValueError:
            raise SystemExit(f"--seeds: {text!r} is not a seed or a range like 1-20") from None
        seeds += [s for s in range(low, high + 1) if s not in seeds]
    return seeds


def world_file(name: str) -> Path:
    """A world's file: a path given as such, or ``data/worlds/NAME.geojson``."""
    if name.endswith(".geojson") or "/" in name:
        return Path(name).resolve()
    return REPO / "data" / "worlds" / f"{name}.geojson"


def config_label(spec: str, sets: list[str]) -> str:
    """A short name of a configuration for folder names and the table."""
    label = Path(spec).stem if spec.endswith(".toml") else spec
    if sets:
        digest = hashlib.sha1("\n".join(sorted(sets)).encode()).hexdigest()[:6]
        label += f"+set{digest}"
    return label


def plan(args: argparse.Namespace) -> list[Job]:
    """Every job the arguments ask for."""
    label = config_label(args.config, args.set)
    sets = tuple(args.set)
    jobs = []
    for world in args.worlds:
        path = world_file(world)
        if not path.is_file():
            raise SystemExit(f"--worlds: no world file {path}")
        name = path.stem
        noises = args.noise or (["default", "paper"] if name in TWO_NOISES else ["default"])
        for noise in noises:
            for seed in args.seeds:
                for method in args.methods:
                    run = (f"{name}-{noise}-s{seed}" + (f"-n{args.steps}" if args.steps else "")
                           + f"-{label}-{method}")
                    jobs.append(Job(run, name, str(path), noise, seed, args.steps, method,
                                    args.config, sets, label))
    for real in args.real:
        log, relations = (DATA / part for part in REAL[real])
        if not (log.is_file() and relations.is_file()):
            print(f"{real}: {log} or {relations} absent, skipped", file=sys.stderr)
            continue
        stop = args.stop_after or 0
        for method in args.methods:
            run = f"{real}" + (f"-n{stop}" if stop else "") + f"-{label}-{method}"
            jobs.append(Job(run, real, "", "", 0, stop, method, args.config, sets, label,
                            str(log), str(relations)))
    return jobs


# ------------------------------------------------------------------------- the table

def finished_rows(out: Path) -> list[dict]:
    """The score of every finished run under ``OUT/runs``."""
    rows = []
    for path in sorted((out / "runs").glob(f"*/{SCORE}")):
        rows.append(json.loads(path.read_text()))
    return rows


def _stat(values: list[float]) -> str:
    values = [v for v in values if np.isfinite(v)]
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{np.mean(values):.3f} ± {np.std(values):.3f}"


def _not_worse(final: list[float], other: list[float]) -> str:
    """``k/n``: on k of the n seeds scored (both errors finite) final ≤ other."""
    pairs = [(f, o) for f, o in zip(final, other, strict=True)
             if np.isfinite(f) and np.isfinite(o)]
    if not pairs:
        return "–"
    return f"{sum(f <= o for f, o in pairs)}/{len(pairs)}"


def table(rows: list[dict]) -> str:
    """Markdown: per world, noise, configuration and method, mean ± std over the seeds."""
    lines = ["| world | noise | config | method | seeds | odometry m | online m | final m | "
             "final ≤ online | final ≤ odometry | s/run |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    order = {name: k for k, name in enumerate((*WORLDS, *REAL))}
    methods = {name: k for k, name in enumerate((*METHODS, *OTHER_METHODS))}
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        key = (row["world"], row["steps"], row["noise"], row["config_label"], row["method"])
        groups.setdefault(key, []).append(row)
    for key in sorted(groups, key=lambda k: (order.get(k[0], len(order)), k[0], k[1], k[2],
                                             k[3], methods.get(k[4], len(methods)))):
        world, steps, noise, label, method = key
        group = sorted(groups[key], key=lambda r: r["seed"])
        odometry = [r["odometry_m"] for r in group]
        online = [r["online_m"] for r in group]
        final = [r["final_m"] for r in group]
        metric = "relations" if group[0]["metric"] == "relations" else "ATE"
        where = f"{world} ({metric}{f', {steps} steps' if steps else ''})"
        lines.append(
            f"| {where} | {noise or '–'} | {label} | {method} | {len(group)} | "
            f"{_stat(odometry)} | {_stat(online)} | {_stat(final)} | "
            f"{_not_worse(final, online)} | {_not_worse(final, odometry)} | "
            f"{np.mean([r['wall_s'] for r in group]):.0f} |")
    return "\n".join(lines)


def write_csv(rows: list[dict], path: Path) -> None:
    """One line per run (the fields of :data:`CSV_FIELDS`)."""
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for row in sorted(rows, key=lambda r: (r["world"], r["noise"], r["config_label"],
                                               r["method"], r["seed"])):
            backend = row.get("backend")
            writer.writerow({**row, "config": row["config_label"], "run": row["name"],
                             "backend": backend.get("kind", "") if isinstance(backend, dict)
                             else ""})


# ----------------------------------------------------------------------------- main

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", nargs="*", default=list(WORLDS),
                        help="world names (data/worlds) or .geojson files; none: real logs "
                             f"only (default: {' '.join(WORLDS)})")
    parser.add_argument("--seeds", nargs="+", default=["1-10"],
                        help="seeds: N, A-B, or several (default 1-10)")
    parser.add_argument("--steps", type=int, default=0,
                        help="scans per simulated run (default: the world's laps)")
    parser.add_argument("--noise", nargs="+", default=None,
                        help="odometry-noise profiles for every world (default: default and "
                             "paper for the arched corridor, default elsewhere)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS),
                        choices=[*METHODS, *OTHER_METHODS])
    parser.add_argument("--config", default="default",
                        help="preset (default, paper) or TOML file (default: default)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one parameter (repeatable)")
    parser.add_argument("--real", nargs="*", default=[], choices=list(REAL),
                        help="public logs scored with the relations metric")
    parser.add_argument("--stop-after", type=int, default=0,
                        help="process only the first N scans of the real logs")
    parser.add_argument("--jobs", type=int, default=1, help="processes at once (default 1)")
    parser.add_argument("--timeout", type=float, default=0.0,
                        help="seconds after which a run is stopped and failed (default: none)")
    parser.add_argument("--out", type=Path, default=Path("study_backend"))
    args = parser.parse_args(argv)
    args.seeds = parse_seeds(args.seeds)
    if args.steps < 0 or args.stop_after < 0:
        parser.error("--steps and --stop-after must be >= 0")
    from vorslam.config import resolve_config

    resolve_config(args.config, args.set)  # a bad configuration fails here, not N times
    out = args.out
    (out / "runs").mkdir(parents=True, exist_ok=True)
    (out / "sims").mkdir(parents=True, exist_ok=True)
    jobs = [job for job in plan(args) if not (out / "runs" / job.name / SCORE).is_file()]

    def report(label: str, error: str | None) -> None:
        score = out / "runs" / label / SCORE
        if error:
            text = f"failed: {error}"
        elif score.is_file():
            row = json.loads(score.read_text())
            text = (f"odometry {row['odometry_m']:.3f}, online {row['online_m']:.3f}, final "
                    f"{row['final_m']:.3f} m ({row['metric']}), {row['wall_s']:.0f} s")
        else:
            text = "done"
        print(f"{label}: {text}", file=sys.stderr, flush=True)

    errors: dict[str, str] = {}
    timeout = args.timeout or None
    try:
        sims = {}
        for job in jobs:
            if not job.log and not (out / "sims" / job.sim_name).is_dir():
                sims[job.sim_name] = job
        errors.update(run_tasks(
            [(f"simulate {name}", "simulate",
              (job.world_file, job.noise, job.seed, job.steps, str(out / "sims" / name)),
              out / "sims" / f"{name}.{FAILED}") for name, job in sims.items()],
            args.jobs, timeout, report))
        runnable = []
        for job in jobs:
            if not job.log and f"simulate {job.sim_name}" in errors:
                errors[job.name] = f"no simulation ({errors[f'simulate {job.sim_name}']})"
                continue
            shutil.rmtree(out / "runs" / job.name, ignore_errors=True)  # a partial run
            runnable.append(job)
        errors.update(run_tasks(
            [(job.name, "run", (job, str(out)), out / "runs" / job.name / FAILED)
             for job in runnable], args.jobs, timeout, report))
    except KeyboardInterrupt:
        print("interrupted: the table holds the runs finished so far", file=sys.stderr)
    rows = finished_rows(out)
    text = table(rows)
    if errors:
        text += "\n\nFailed in this invocation:\n\n" + "\n".join(
            f"- {label}: {error}" for label, error in errors.items())
    (out / "table.md").write_text(text + "\n", encoding="utf-8")
    write_csv(rows, out / "runs.csv")
    print(text)
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
