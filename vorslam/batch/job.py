"""One job of a batch: simulate (shared, once) + run + evaluate, into the job's own folder.

:func:`run_job` is a plain function of a :class:`~vorslam.batch.plan.Job`: the Dask
workers call it, and so can anyone in-process. It never raises for a failing job: the
error and its traceback go into the returned row and into ``job.json``, which is written
atomically and last, so a folder whose ``job.json`` says ``ok`` holds a complete result.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import socket
import sys
import time
import traceback
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from vorslam.batch.plan import Job, SimSpec
from vorslam.threads import BLAS_THREAD_VARIABLES

JOB_FILE = "job.json"
"""Written last (atomically) into a job's folder: its row, parameters and status."""

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_NOT_RUN = "not run"

BLAS_VARIABLES = BLAS_THREAD_VARIABLES


def read_job_file(out_dir: str | Path) -> dict[str, Any] | None:
    """The ``job.json`` of a job folder, or None when absent or unreadable."""
    try:
        return json.loads((Path(out_dir) / JOB_FILE).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def completed_row(job: Job) -> dict[str, Any] | None:
    """The row of a job completed earlier (``job.json`` with status ok for the same job
    parameters), or None when the job must run."""
    record = read_job_file(job.out_dir)
    if not record or record.get("row", {}).get("status") != STATUS_OK:
        return None
    if _identity(record.get("job") or {}) != _identity(json.loads(json.dumps(job.as_dict()))):
        return None  # the folder holds another job's result (the plan changed)
    return record["row"]


def _identity(job: dict[str, Any]) -> dict[str, Any]:
    """What makes two jobs the same, whatever folder the batch was written to."""
    out = {k: v for k, v in job.items() if k != "out_dir"}
    if isinstance(out.get("sim"), dict):
        out["sim"] = {k: v for k, v in out["sim"].items() if k != "sim_dir"}
    return out


def ensure_simulation(spec: SimSpec) -> Path:
    """The folder of a shared simulation, simulating and writing it first if needed.

    The simulation is written to a temporary folder and renamed into place, so a folder
    under its final name is always complete, and two workers that simulate the same key at
    once both end with the same files (the simulator is deterministic given the seed).
    """
    from vorslam.sim.motion import odometry_noise
    from vorslam.sim.simulate import simulate, write_simulation

    final = Path(spec.sim_dir)
    if final.is_dir():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    world = _load_world(spec.world)
    simulation = simulate(world, spec.seed, steps=spec.steps, noise=odometry_noise(spec.noise))
    tmp = final.parent / f".tmp-{spec.key}-{uuid.uuid4().hex[:8]}"
    write_simulation(simulation, tmp)
    try:
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another worker was first
    return final


def _load_world(world: str):  # -> vorslam.sim.world.World
    from vorslam.sim.world import load_world
    from vorslam.sim.worlds import standard_world

    return load_world(world) if world.endswith(".geojson") else standard_world(world)


def simulation_oracle(sim_dir: str | Path):  # -> vorslam.pipeline.Oracle
    """The oracle association of a simulation: each observed corner labelled with its true
    corner (:func:`vorslam.evaluate.association.label_observations`, from the simulation's
    ``groundtruth.tum`` and ``corners.csv``)."""
    from vorslam.evaluate.association import label_observations
    from vorslam.io.runs import read_feature_table, read_sim_truth, require_file

    poses_true = read_sim_truth(sim_dir).poses
    corners = read_feature_table(require_file(Path(sim_dir) / "corners.csv",
                                              "true corners of the simulation"))
    corner_ids, corner_xy = corners.ids, corners.features_world[:, :2]

    def oracle(step: int, corners_robot: np.ndarray) -> np.ndarray:
        return label_observations(np.full(len(corners_robot), step), corners_robot,
                                  poses_true, corner_xy, corner_ids)

    return oracle


def job_config(job: Job):  # -> vorslam.config.Config
    """The configuration of a job: its base configuration with its overrides, and kiss-icp
    on one thread (workers run one job per core) unless the plan itself sets
    ``scanmatch.max_threads``."""
    from vorslam.config import resolve_config, with_overrides

    return with_overrides(resolve_config(job.config),
                          {"scanmatch.max_threads": 1, **dict(job.overrides)})


def _reset_peak_memory() -> bool:
    """Reset the kernel's peak-RSS counter of this process (Linux), so the peak read after
    the job is the job's own and not that of earlier jobs on the same worker."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
        return True
    except OSError:
        return False


def _peak_memory_mb() -> float:
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0


def worker_info() -> dict[str, Any]:
    """Where a job ran: host, process, Dask worker address, BLAS thread settings."""
    info: dict[str, Any] = {"host": socket.gethostname(), "pid": os.getpid(), "worker": ""}
    try:
        from distributed import get_worker

        info["worker"] = get_worker().address
    except (ImportError, ValueError):
        pass
    info["env"] = {name: os.environ.get(name, "") for name in BLAS_VARIABLES}
    return info


def metrics_from(summary: dict[str, Any], evaluation: dict[str, Any]) -> dict[str, Any]:
    """The flat metrics of one job (the table's columns) from the run's summary and its
    evaluation (the sections of ``eval.json``)."""
    out: dict[str, Any] = {"scans": summary.get("scans"), "features": summary.get("features")}
    truth = evaluation.get("truth") or {}
    trajectory = truth.get("trajectory") or {}
    for name in ("ate_rmse_m", "ate_max_m", "final_error_m", "final_heading_error_deg"):
        out[name] = trajectory.get(name)
    consistency = truth.get("consistency") or {}
    out["nees_mean"] = consistency.get("nees_mean")
    out["nees_inside_95"] = consistency.get("fraction_inside_95")
    association = truth.get("association") or {}
    for column, name in (("assoc_precision", "precision"), ("assoc_recall", "recall"),
                         ("assoc_accepted", "accepted"), ("assoc_wrong", "wrong_accepted"),
                         ("assoc_duplicates", "duplicate_features"),
                         ("assoc_right_but_rejected", "right_but_rejected"),
                         ("nn_wrong", "nn_wrong")):
        out[column] = association.get(name)
    relations = evaluation.get("relations") or {}
    every = relations.get("all") or {}
    out["rel_used"] = relations.get("relations_used")
    for column, part, stat in (("rel_trans_mean_m", "translational_m", "mean"),
                               ("rel_trans_std_m", "translational_m", "std"),
                               ("rel_rot_mean_deg", "rotational_deg", "mean"),
                               ("rel_rot_std_deg", "rotational_deg", "std")):
        out[column] = (every.get(part) or {}).get(stat)
    reference = evaluation.get("reference") or {}
    out["ref_ate_rmse_m"] = reference.get("ate_rmse_m")
    out["ref_final_error_m"] = reference.get("final_error_m")
    return out


def _evaluate(job: Job, run_dir: Path) -> dict[str, Any]:
    """Evaluate a run as ``vorslam eval`` does and write ``eval.json``; returns it."""
    from vorslam.cli.eval import (
        evaluate_run_reference,
        evaluate_run_relations,
        evaluate_run_truth,
    )
    from vorslam.io.results import atomic_write_json

    report: dict[str, Any] = {}
    if job.truth and job.sim is not None:
        truth = evaluate_run_truth(run_dir, job.sim.sim_dir).as_dict()
        report["truth"] = {**truth, "truth_dir": job.sim.sim_dir}
    if job.relations:
        relations = evaluate_run_relations(run_dir, job.relations, job.max_dt)
        report["relations"] = {**relations.as_dict(), "max_dt_s": job.max_dt,
                               "relations_file": str(job.relations)}
    if job.reference:
        reference = evaluate_run_reference(run_dir, job.reference, job.max_dt)
        report["reference"] = {**reference.as_dict(),
                               "reference_file": str(job.reference)}
    if report:
        atomic_write_json(run_dir / "eval.json", report)
    return report


def base_row(job: Job) -> dict[str, Any]:
    """The parameter columns of a job's row."""
    row: dict[str, Any] = {
        "job_id": job.id, "input": job.input,
        "world": job.sim.world if job.sim else "", "seed": job.sim.seed if job.sim else "",
        "noise": job.sim.noise if job.sim else "",
        "steps": (job.sim.steps if job.sim and job.sim.steps is not None else ""),
        "log": job.log or "", "method": job.method or "", "variant": job.variant or "",
    }
    row.update({key: value for key, value in job.params})
    return row


def failed_row(job: Job, error: str, trace: str = "") -> dict[str, Any]:
    """The row of a job that failed outside :func:`run_job` (e.g. its worker died), and
    the same ``job.json`` record :func:`run_job` writes for a failure."""
    row = base_row(job)
    row.update(status=STATUS_FAILED, error=error)
    write_job_file(job, row, trace)
    return row


def write_job_file(job: Job, row: dict[str, Any], trace: str = "",
                   extra: dict[str, Any] | None = None, folder: Path | None = None) -> None:
    """Write ``job.json`` atomically (the last file a job writes) into ``folder`` (the
    job's ``out_dir`` by default)."""
    from vorslam.io.results import atomic_write_json

    out = Path(job.out_dir) if folder is None else folder
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / JOB_FILE, {"row": row, "job": job.as_dict(), "traceback": trace,
                                       **(extra or {})})


def run_job(job: Job) -> dict[str, Any]:
    """Run one job and return its row of the results table.

    Simulates the job's input if its shared simulation is not written yet, runs SLAM with
    the job's configuration (the oracle association built from the simulation's truth for
    ``method = "oracle"``), evaluates the run (``eval.json``), and writes ``job.json`` last.
    A failure of any step is recorded (status ``failed``, error, traceback) and returned,
    not raised; only an interruption (Ctrl-C) propagates.
    """
    started = time.perf_counter()
    started_cpu = time.process_time()
    final = Path(job.out_dir)
    # Each attempt writes into a folder of its own and moves it into place when done: an
    # attempt cancelled by an interrupted batch may still be running on a worker when the
    # resumed batch starts the job again, and two attempts in one folder delete each
    # other's files.
    final.parent.mkdir(parents=True, exist_ok=True)
    out = final.parent / f".attempt-{final.name}-{uuid.uuid4().hex[:8]}"
    out.mkdir()
    try:
        row = _attempt(job, out, started, started_cpu)
        _publish(out, final)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return row


def _publish(attempt: Path, final: Path) -> None:
    """Move a finished attempt's folder to ``final``, replacing what an earlier attempt
    left there (renames: a reader sees the old folder or the new one, never a mix)."""
    for _ in range(3):  # another attempt may publish between our two renames
        try:
            os.rename(attempt, final)
            return
        except OSError:
            if not final.exists():
                raise
        stale = final.parent / f".stale-{final.name}-{uuid.uuid4().hex[:8]}"
        try:
            os.rename(final, stale)
        except FileNotFoundError:
            continue
        shutil.rmtree(stale, ignore_errors=True)
    os.rename(attempt, final)


def _attempt(job: Job, out: Path, started: float, started_cpu: float) -> dict[str, Any]:
    """One attempt of :func:`run_job`, written into the folder ``out``."""
    from vorslam.io.options import LogOptions
    from vorslam.runner import run_log

    _reset_peak_memory()
    row = base_row(job)
    trace = ""
    try:
        if job.sim is not None:
            ensure_simulation(job.sim)
        config = job_config(job)
        oracle = None
        if config.pipeline.method == "oracle":
            if job.sim is None:
                raise ValueError("method 'oracle' needs simulator truth (a simulated input)")
            oracle = simulation_oracle(job.sim.sim_dir)
        result = run_log(job.log_path, out, config, LogOptions(**dict(job.log_options)),
                         stop_after=job.stop_after, oracle=oracle, handle_sigterm=False)
        summary = result.summary
        if summary.get("interrupted"):
            raise KeyboardInterrupt  # the run saw Ctrl-C: the batch stops, the job is lost
        evaluation = _evaluate(job, out)
        row.update(status=STATUS_OK, error="")
        row.update(metrics_from(summary, evaluation))
        stage_s = sum(t.get("total_s", 0.0) for t in summary.get("timings", {}).values())
        scans = summary.get("scans") or 0
        row["ms_per_step"] = 1000.0 * stage_s / scans if scans else None
        row["run_wall_s"] = summary.get("wall_time_s")
    except Exception as error:  # noqa: BLE001 - every failure is recorded, none lost
        row.update(status=STATUS_FAILED, error=f"{type(error).__name__}: {error}")
        trace = traceback.format_exc()
    row["job_wall_s"] = time.perf_counter() - started
    # The job runs in this one thread: its CPU time beside the wall time shows how much of
    # a core it had (on a shared machine, wall time alone does not).
    row["job_cpu_s"] = time.process_time() - started_cpu
    row["peak_memory_mb"] = _peak_memory_mb()
    info = worker_info()
    row["worker"] = info["worker"] or f"pid {info['pid']}"
    write_job_file(job, row, trace, {"worker": info}, folder=out)
    return row
