"""Batch runs and Monte Carlo studies on Dask (``vorslam batch PLAN.toml -o DIR``).

A **plan** (TOML) lists inputs, methods and a configuration grid; their product is the set
of **jobs**. Each job is one simulation (shared by every job that uses the same world,
seed, noise and length, written once to ``DIR/sims/<key>/``) + one ``vorslam run`` + the
evaluation of its input, written into its own folder ``DIR/<job-id>/``. The job id is made
from the job's parameters, e.g. ``arched_corridor-s3-paper-vorslam-vs_max=2``: input, seed
and odometry-noise profile for a simulated input (the log's name for a log), method,
variant name, then ``key=value`` per grid key (the key's last part where unique).

Plan format (paths are relative to the plan file's folder)::

    name = "shape-sweep"            # optional: the title of results.md (default: file stem)
    config = "default"              # optional: base configuration, a preset (default,
                                    #   paper) or a TOML file as 'vorslam run --config' takes
    methods = ["vorslam", "nn"]     # optional: pipeline.method per job (vorslam, nn, jcbb,
                                    #   fastslam2, ufastslam, oracle); default: the config's
    stop_after = 200                # optional: only the first N scans of each log

    [set]                           # optional: overrides for every job ('vorslam run --set')
    "ekf.motion_model" = "constant"

    [grid]                          # optional: the cartesian product of these lists
    "shape.vs_max" = [1.5, 3.0]
    "shape.vb_max" = [1.5, 2.3]

    [[variants]]                    # optional: named sets of overrides, crossed with the
    name = "q-small"                #   grid (for values that change together)
    "ekf.q_xy" = 0.003
    "ekf.q_theta" = 0.005

    [[variants]]                    # a variant may also start from its own configuration
    name = "paper"                  #   (a preset or a TOML file) and apply to some
    config = "paper"                #   methods only
    methods = ["vorslam"]

    [[simulate]]                    # a simulated input (any number of them)
    world = "arched_corridor"       # a world of data/worlds, or a .geojson file
    seeds = [1, 2, 3]               # or seeds = {start = 1000, count = 50}
                                    #   (or {start = S, stop = E}, E excluded), or seed = 3
    noise = ["default", "paper"]    # optional: odometry-noise profiles (default, paper,
                                    #   none, "SX,SY,STH_DEG"); default ["default"]
    steps = 300                     # optional: scans (default: the path's laps)
    name = "corridor"               # optional: the id prefix (default: the world's name)
    truth = true                    # optional: evaluate against the simulation's truth

    [[logs]]                        # a recorded log (any number of them)
    path = "../../shared/data/intel/intel-910scans-odom.clf"
    name = "intel"                  # optional: the id prefix (default: the file's stem)
    relations = "../../shared/data/intel/intel.relations"   # optional evaluation
    reference = "../../shared/data/intel/intel-910scans-gmapping-poses.txt"  # optional
    max_dt = 0.001                  # optional: pose matching tolerance of both, s
    lenient = false                 # optional: log options as on the command line
                                    #   (time_from_index, laser_pose = [x, y, theta],
                                    #   max_range, scan_topic, odom_topic, wheel_radius,
                                    #   half_axle, ticks_per_degree)

``method = "oracle"`` is for simulated inputs only: the job builds the oracle association
from the simulation's truth (:func:`vorslam.batch.job.simulation_oracle`).

Outputs: ``DIR/<job-id>/`` holds the run's files (docs/method.md section 5), ``eval.json`` (as
``vorslam eval`` writes it) and, written atomically and last, ``job.json`` (the job's row,
its parameters, status, error and traceback, and where it ran). ``DIR/results.csv`` has one
row per job: parameters, grid values, ``status`` (ok / failed / not run), ``error``,
``reused``, the metrics (ATE, final error, NEES mean and share inside the 95 % band,
association precision / recall / wrong / duplicates, relations errors, reference ATE), then
``ms_per_step`` (SLAM stages per scan), wall times, the job's peak memory and its worker.
``DIR/results.md`` gives means ± std over seeds per configuration and lists failures. Both
are rewritten as jobs finish.

Re-running the same plan into the same folder skips every job whose ``job.json`` says ok
for the same parameters and runs the others (failed, interrupted, new); an interrupted
batch loses only the jobs that were running. Seeds come from the plan, so a job's metrics
do not depend on which worker ran it.

Execution: a local Dask cluster of one single-threaded worker process per core (BLAS
and kiss-icp on one thread each), or an existing cluster (``--scheduler ADDRESS``; its
workers need vorslam installed and must see the batch folder and the inputs at the same
paths). At most as many jobs are handed to the cluster as it has threads, so a worker that
dies (out of memory, killed) takes only its own job with it, which Dask retries elsewhere
and after repeated deaths reports (``KilledWorker``); the batch then submits it afresh
once more and only after that records it as failed.

Library use: :func:`load_plan` then :func:`run_batch` (Dask) or :func:`run_in_process`;
:func:`run_job` runs one job anywhere (the association study builds on it). A script that
starts a local cluster must do so under ``if __name__ == "__main__":`` (the worker
processes are spawned and import the script's main module)::

    from vorslam.batch import load_plan, run_batch

    if __name__ == "__main__":
        result = run_batch(load_plan("plan.toml", "out/study"), workers=2)
        print(result.count("ok"), "jobs ok")
"""

from __future__ import annotations

import importlib
from typing import Any

# The package imports nothing heavy itself, so 'vorslam batch --help' can show this page
# without loading numpy; the names below load on first use.
_EXPORTS = {
    "BatchProgress": "execute", "BatchResult": "execute", "run_batch": "execute",
    "run_in_process": "execute", "run_on_dask": "execute",
    "ensure_simulation": "job", "job_config": "job", "run_job": "job",
    "simulation_oracle": "job",
    "Job": "plan", "Plan": "plan", "PlanError": "plan", "SimSpec": "plan", "load_plan": "plan",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"vorslam.batch.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'vorslam.batch' has no attribute {name!r}")
