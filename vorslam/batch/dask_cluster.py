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
    from distributed import Client, LocalCluster, Lock, wait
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
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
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


class JobSubmitter:
    """Submits jobs to the cluster, never more at once than it has threads.

    Dask would take all the jobs at once, but it then hands a small batch's tasks to the
    workers ahead of time (tasks of a group smaller than twice the threads are not kept in
    the scheduler's queue), and when a worker dies, Dask counts every task that worker held
    as a suspect, killing innocent jobs after ``distributed.scheduler.allowed-failures``
    deaths. Submitting only as many jobs as there are threads keeps each worker holding the
    one job it runs, so a dead worker makes only that job suspect; Dask still places,
    retries and reports each task.
    """

    def __init__(self, client: Any, job_runner: Any, refresh_s: float = 1.0) -> None:
        self.client = client
        self.job_runner = job_runner
        self.token = uuid.uuid4().hex[:8]
        self.futures: dict[str, Any] = {}
        self._threads = 1
        self._checked = -float("inf")
        self._refresh_s = refresh_s

    def capacity(self) -> int:
        """The cluster's worker threads now (at least one; re-read every second or so)."""
        now = time.monotonic()
        if now - self._checked > self._refresh_s:
            self._checked = now
            self._threads = max(1, sum(self.client.nthreads().values()))
        return self._threads

    def submit(self, job: Job, attempt: int = 0) -> str:
        """Submit one job (``attempt``: how many times it was submitted before); returns its
        task key."""
        key = f"vorslam-job-{job.id}-{self.token}" + (f"-{attempt}" if attempt else "")
        self.futures[key] = self.client.submit(_job_task, self.job_runner, job, key=key)
        return key

    def wait(self, poll_s: float) -> list[tuple[str, Any]]:
        """``(key, row or exception)`` of the jobs finished since the last call, waiting up
        to ``poll_s`` seconds (returning as soon as one finishes). Their futures are
        released: a job's row is kept by the caller, and a result still referenced would
        be recomputed if its worker died."""
        if not self.futures:
            return []
        try:
            done, _ = wait(list(self.futures.values()), timeout=poll_s,
                           return_when="FIRST_COMPLETED")
        except TimeoutError:
            return []
        finished = [future for future in done if future.status == "finished"]
        # One round trip for all the rows that are ready.
        rows = self.client.gather(finished) if finished else []
        out = [(future.key, row) for future, row in zip(finished, rows, strict=True)]
        for future in done:
            if future.status == "error":
                out.append((future.key, future.exception()))
            elif future.status != "finished":
                out.append((future.key, RuntimeError(f"the task ended {future.status}")))
        for future in done:
            self.futures.pop(future.key, None)
            future.release()
        return out

    def cancel(self) -> None:
        """Cancel every job submitted and not finished."""
        if self.futures:
            self.client.cancel(list(self.futures.values()))
            self.futures.clear()
