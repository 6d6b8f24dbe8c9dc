"""The Dask side of ``vorslam batch``: the cluster, the worker set-up, the task graph.

Only this module imports ``dask.distributed`` (the optional extra ``batch``); importing
it without Dask raises :class:`vorslam.errors.MissingDependencyError` saying how to
install it.

Workers run one job at a time (processes with one thread each) and use one BLAS thread
and one kiss-icp thread: a SLAM step's matrices are small, and a multi-threaded BLAS was
measured 5-10x slower on them (``vorslam.cli.main.single_threaded_blas``); the batch
parallelises across jobs instead. BLAS reads its thread count when numpy loads, and a Dask
worker has numpy loaded before any task runs, so a local cluster gets the variables
before its worker processes are spawned (``distributed.nanny.pre-spawn-environ``); workers
of an existing cluster (``--scheduler``) should be started with them set (the
:class:`SingleThreaded` plugin sets them for what the worker starts later and, where
``threadpoolctl`` is installed, limits the loaded BLAS); each job records the values its
worker saw in ``job.json``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from vorslam.errors import MissingDependencyError

try:
    import dask
    from distributed import Client, LocalCluster, Lock, as_completed
    from distributed.diagnostics.plugin import WorkerPlugin
except ImportError as error:  # pragma: no cover - exercised only without the extra
    raise MissingDependencyError("dask", "batch", "vorslam batch") from error

from vorslam.batch.job import BLAS_VARIABLES, ensure_simulation
from vorslam.batch.plan import Job

PLUGIN_NAME = "vorslam-single-threaded"


class SingleThreaded(WorkerPlugin):
    """Worker set-up: one BLAS/OpenMP thread for the worker and what it starts."""

    name = PLUGIN_NAME

    def setup(self, worker: Any) -> None:
        for variable in BLAS_VARIABLES:
            os.environ[variable] = "1"
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            return
        threadpool_limits(1)


def default_workers() -> int:
    """The machine's cores available to this process."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def open_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: of the cluster at ``scheduler`` (an address such as
    ``tcp://host:8786``), or of a new local cluster of ``workers`` processes (default: the
    machine's cores) with one thread each, closed on exit."""
    if scheduler:
        client = Client(scheduler)
        try:
            client.register_plugin(SingleThreaded(), name=PLUGIN_NAME)
            yield client
        finally:
            client.close()
        return
    n_workers = workers or default_workers()
    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
    environ.update({variable: 1 for variable in BLAS_VARIABLES})
    # A worker holds only the job it runs (worker-saturation 1, no job queued on it), so a
    # worker that dies makes only that job suspect.
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ,
                          "distributed.scheduler.worker-saturation": 1.0}):
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None,
                               silence_logs=logging.ERROR)
    try:
        client = Client(cluster)
        try:
            client.register_plugin(SingleThreaded(), name=PLUGIN_NAME)
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def _job_task(job_runner: Any, job: Job) -> dict[str, Any]:
    """A job on a worker: its shared simulation first, written by one job while the others
    that need it wait on a cluster-wide lock, then the job itself."""
    if job.sim is not None and not Path(job.sim.sim_dir).is_dir():
        try:
            with Lock(f"vorslam-sim-{job.sim.sim_dir}"):
                ensure_simulation(job.sim)
        except Exception:  # noqa: BLE001 - the job simulates again and records the error
            pass
    return job_runner(job)


def submit_jobs(client: Any, jobs: list[Job],
                job_runner: Any) -> tuple[dict[str, Job], list[Any], Any]:
    """Submit one task per job, earlier jobs of the plan first; returns the jobs by task
    key, the futures and an ``as_completed`` of them.

    The tasks have no dependencies, so the scheduler keeps them queued and hands a worker
    its next job only when it is free: a worker that dies takes one job with it (Dask
    marks every task a dead worker held as suspect, and gives a task up after
    ``distributed.scheduler.allowed-failures`` deaths).
    """
    token = uuid.uuid4().hex[:8]
    jobs_by_key: dict[str, Job] = {}
    futures = []
    for rank, job in enumerate(jobs):
        key = f"vorslam-job-{job.id}-{token}"
        futures.append(client.submit(_job_task, job_runner, job, key=key, priority=-rank))
        jobs_by_key[key] = job
    # Results come with their futures (one round trip per batch, not one per job);
    # failures come as the exception.
    return jobs_by_key, futures, as_completed(futures, with_results=True, raise_errors=False)


def wait_next(pool: Any, poll_s: float) -> list[tuple[Any, Any]]:
    """The ``(future, result or exception)`` of the jobs finished since the last call,
    waiting up to ``poll_s`` seconds."""
    batch = pool.next_batch(block=False)
    if not batch:
        time.sleep(poll_s)
        batch = pool.next_batch(block=False)
    return batch
