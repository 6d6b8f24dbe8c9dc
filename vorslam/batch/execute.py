"""Running a plan's jobs: on a Dask cluster (:func:`run_on_dask`), or one after the other
in this process (:func:`run_in_process`, the reference the Dask results are compared with).

Both keep the same book: jobs completed earlier (``job.json`` with status ok) are not run
again, every job that finishes has its ``job.json`` written at once and its row in
``results.csv`` / ``results.md`` (rewritten atomically, at most twice a second), a failing
job is recorded with its error and the rest go on, and an interruption loses only the jobs
in flight. Dask itself is imported only by
:mod:`vorslam.batch.dask_cluster`, so this module works without the optional extra.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vorslam.batch.job import STATUS_FAILED, STATUS_NOT_RUN, STATUS_OK, base_row, completed_row
from vorslam.batch.job import failed_row as make_failed_row
from vorslam.batch.job import run_job as default_job_runner
from vorslam.batch.plan import Job, Plan
from vorslam.batch.report import results_csv_text, results_md_text
from vorslam.io.results import atomic_write_text

JobRunner = Callable[[Job], dict[str, Any]]
"""A function running one job and returning its row (:func:`vorslam.batch.job.run_job`)."""


@dataclass(frozen=True)
class BatchProgress:
    """What the progress display is told whenever a job finishes (and every second or so).

    Attributes:
        total: jobs in the plan.
        done: jobs finished with status ok (``reused`` of them completed by an earlier run).
        failed: jobs finished with status failed.
        running: jobs being run by a worker now.
        reused: jobs skipped because an earlier run completed them.
        elapsed_s: wall time since the batch started, s.
        eta_s: estimated time until every job has finished, s (None before a job finished).
        finished: the row of the job that just finished, or None.
    """

    total: int
    done: int
    failed: int
    running: int
    reused: int
    elapsed_s: float
    eta_s: float | None
    finished: dict[str, Any] | None = None


@dataclass
class BatchResult:
    """The rows of every job in plan order, and how the batch ended."""

    plan: Plan
    rows: list[dict[str, Any]]
    interrupted: bool = False
    elapsed_s: float = 0.0

    def count(self, status: str) -> int:
        """Number of jobs with ``status`` (``ok``, ``failed``, ``not run``)."""
        return sum(1 for row in self.rows if row.get("status") == status)

    @property
    def ran(self) -> int:
        """Jobs run by this batch (not reused from an earlier one)."""
        return sum(1 for row in self.rows
                   if row.get("status") != STATUS_NOT_RUN and not row.get("reused"))


@dataclass
class Book:
    """The rows of a batch in plan order, written out whenever one changes."""

    plan: Plan
    progress: Callable[[BatchProgress], None] | None = None
    rows: dict[str, dict[str, Any]] = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)
    finished_here: int = 0
    running: int = 0
    write_interval_s: float = 0.5
    _written: float = 0.0
    _dirty: bool = False

    def __post_init__(self) -> None:
        self.plan.out_dir.mkdir(parents=True, exist_ok=True)
        for job in self.plan.jobs:
            earlier = completed_row(job)
            if earlier is not None:
                self.rows[job.id] = {**earlier, "reused": True}
            else:
                self.rows[job.id] = {**base_row(job), "status": STATUS_NOT_RUN, "error": "",
                                     "reused": False}

    def todo(self) -> list[Job]:
        """The jobs this batch has to run (not completed by an earlier one)."""
        return [job for job in self.plan.jobs if not self.rows[job.id].get("reused")]

    def record(self, row: dict[str, Any]) -> None:
        """A job finished: keep its row, rewrite the results, tell the display."""
        self.rows[row["job_id"]] = {**row, "reused": False}
        self.finished_here += 1
        self._dirty = True
        self.flush()
        self.tell(row)

    def flush(self, force: bool = False) -> None:
        """Rewrite the results if a job finished since the last write, at most every
        ``write_interval_s`` (each job's own ``job.json`` is already written; with many
        short jobs, rewriting the whole table per job would cost O(jobs²))."""
        wait = 0.0 if force else self.write_interval_s
        if self._dirty and time.perf_counter() - self._written >= wait:
            self.write("running")

    def tell(self, row: dict[str, Any] | None = None) -> None:
        """Refresh the progress display."""
        if self.progress is None:
            return
        rows = list(self.rows.values())
        done = sum(1 for r in rows if r.get("status") == STATUS_OK)
        failed = sum(1 for r in rows if r.get("status") == STATUS_FAILED)
        reused = sum(1 for r in rows if r.get("reused"))
        elapsed = time.perf_counter() - self.started
        remaining = len(rows) - done - failed
        eta = (elapsed / self.finished_here * remaining) if self.finished_here else None
        self.progress(BatchProgress(len(rows), done, failed, self.running, reused, elapsed,
                                    eta, row))

    def write(self, state: str) -> None:
        """Rewrite ``results.csv`` and ``results.md`` (atomically)."""
        self._written = time.perf_counter()
        self._dirty = False
        rows = [self.rows[job.id] for job in self.plan.jobs]
        out = self.plan.out_dir
        atomic_write_text(out / "results.csv", results_csv_text(self.plan, rows))
        atomic_write_text(out / "results.md", results_md_text(
            self.plan, rows, state=state, elapsed_s=time.perf_counter() - self.started))

    def result(self, interrupted: bool) -> BatchResult:
        """Write the final results and return them."""
        self.write("interrupted" if interrupted else "finished")
        return BatchResult(self.plan, [self.rows[job.id] for job in self.plan.jobs],
                           interrupted, time.perf_counter() - self.started)


def run_in_process(plan: Plan, progress: Callable[[BatchProgress], None] | None = None,
                   job_runner: JobRunner = default_job_runner) -> BatchResult:
    """Run the plan's jobs one after the other in this process.

    Ctrl-C stops the batch after recording what finished (the job in flight is lost and
    runs again next time); the result says ``interrupted``.
    """
    book = Book(plan, progress)
    book.write("running")
    book.tell()
    try:
        for job in book.todo():
            book.running = 1
            book.tell()
            row = job_runner(job)
            book.running = 0
            book.record(row)
            book.flush(force=True)
    except KeyboardInterrupt:
        return book.result(interrupted=True)
    return book.result(interrupted=False)


def run_on_dask(plan: Plan, client: Any,
                progress: Callable[[BatchProgress], None] | None = None,
                job_runner: JobRunner = default_job_runner,
                poll_s: float = 0.2, resubmit_killed: int = 1) -> BatchResult:
    """Run the plan's jobs on the Dask cluster of ``client`` (a ``distributed.Client``).

    Jobs go to the cluster in plan order, as many at once as it has worker threads
    (:class:`vorslam.batch.dask_cluster.JobSubmitter`). A shared simulation is written by
    the first job that needs it (the others wait for it). A job whose worker dies is
    retried by Dask on another worker (up to the scheduler's
    ``distributed.scheduler.allowed-failures``); a job Dask then gives up on
    (``KilledWorker``) is submitted afresh up to ``resubmit_killed`` times and only then
    recorded as failed: Dask also counts a death against the tasks a dying worker merely
    held, and when it re-places a dead worker's task on a busy worker, an innocent job can
    be given up because of another job's deaths. Ctrl-C cancels the jobs in flight and
    records what finished.
    """
    from vorslam.batch.dask_cluster import JobSubmitter

    book = Book(plan, progress)
    book.write("running")
    book.tell()
    waiting = deque(book.todo())
    in_flight: dict[str, Job] = {}
    attempts: dict[str, int] = {}
    submitter = JobSubmitter(client, job_runner)
    last_tell = time.perf_counter()
    try:
        while waiting or in_flight:
            if waiting and len(in_flight) < submitter.capacity():
                while waiting and len(in_flight) < submitter.capacity():
                    job = waiting.popleft()
                    in_flight[submitter.submit(job, attempts.get(job.id, 0))] = job
                book.running = len(in_flight)
            for key, outcome in submitter.wait(poll_s):
                job = in_flight.pop(key)
                book.running = len(in_flight)
                if (type(outcome).__name__ == "KilledWorker"
                        and attempts.get(job.id, 0) < resubmit_killed):
                    attempts[job.id] = attempts.get(job.id, 0) + 1
                    waiting.appendleft(job)
                    continue
                book.record(_row_of(outcome, job))
                last_tell = time.perf_counter()
            book.flush()
            if time.perf_counter() - last_tell > 1.0:
                last_tell = time.perf_counter()
                book.tell()
    except KeyboardInterrupt:
        submitter.cancel()
        return book.result(interrupted=True)
    return book.result(interrupted=False)


def run_batch(plan: Plan, *, scheduler: str | None = None, workers: int | None = None,
              progress: Callable[[BatchProgress], None] | None = None,
              job_runner: JobRunner = default_job_runner) -> BatchResult:
    """Run a plan on Dask: the cluster at ``scheduler``, or a local cluster of ``workers``
    processes (default: the machine's cores). Raises
    :class:`vorslam.errors.MissingDependencyError` without the ``batch`` extra."""
    from vorslam.batch.dask_cluster import open_client

    with open_client(scheduler, workers) as client:
        return run_on_dask(plan, client, progress, job_runner)


def _row_of(outcome: Any, job: Job) -> dict[str, Any]:
    """The row of a finished job: its own, or the failure Dask reported (e.g. KilledWorker
    when its workers died), recorded, not lost."""
    if isinstance(outcome, dict):
        return outcome
    name = type(outcome).__name__
    reason = (f"the worker running the job died (retried by Dask): {name}: {outcome}"
              if name == "KilledWorker" else f"{name}: {outcome}")
    return make_failed_row(job, reason)


def batch_folder_is_safe(out_dir: Path) -> bool:
    """Whether ``out_dir`` is new, empty, or already a batch folder (holds results.csv)."""
    return (not out_dir.exists() or not any(out_dir.iterdir())
            or (out_dir / "results.csv").is_file())
