"""``vorslam batch PLAN.toml -o DIR``: many runs (Monte Carlo studies, sweeps, fleets of
logs) on a Dask cluster, with a results table."""

from __future__ import annotations

import argparse
import re
import signal
import sys
import time
from pathlib import Path

import vorslam.batch  # light: the package loads its modules on first use


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "batch", help="run a plan of many jobs (simulate + run + eval) on Dask, with a "
                      "results table",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run every job of PLAN.toml (inputs x methods x configuration grid) on "
                    "a Dask cluster: by default a local one with one single-threaded worker "
                    "process per core. Each job writes into DIR/<job-id>/; DIR/results.csv "
                    "(one row per job) and DIR/results.md are rewritten as jobs finish. "
                    "Re-running skips completed jobs. Needs the optional extra: "
                    "pip install \"vorslam[batch]\".",
        epilog=_plain(vorslam.batch.__doc__ or ""))
    parser.add_argument("plan", metavar="PLAN.toml", help="the batch plan (format below)")
    parser.add_argument("-o", "--output", required=True, metavar="DIR",
                        help="the batch folder (created if missing; re-use it to resume)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on the existing Dask cluster at ADDRESS (e.g. "
                             "tcp://host:8786; its workers must see DIR and the inputs at "
                             "the same paths)")
    parser.add_argument("--workers", type=_positive_int, metavar="N",
                        help="workers of the local cluster (default: the machine's cores)")
    parser.add_argument("--dry-run", action="store_true",
                        help="check the plan and list its jobs without running anything")
    parser.add_argument("--in-process", action="store_true",
                        help="run the jobs one after the other in this process, without "
                             "Dask (for debugging a plan)")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    parser.set_defaults(func=run)


def _plain(text: str) -> str:
    """A reST docstring as plain help text (roles and literal quotes dropped)."""
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text)
    return text.replace("``", "").replace("::\n", ":\n")


class ProgressDisplay:
    """Progress on stderr: a line refreshed in place on a terminal, else one line per
    finished job."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self._last = 0.0

    def __call__(self, progress) -> None:  # progress: vorslam.batch.BatchProgress
        if not self.enabled:
            return
        eta = "" if progress.eta_s is None else f", ETA {_duration(progress.eta_s)}"
        reused = f" ({progress.reused} from before)" if progress.reused else ""
        text = (f"{progress.done + progress.failed}/{progress.total} jobs: {progress.done} "
                f"ok{reused}, {progress.failed} failed, {progress.running} running, "
                f"{_duration(progress.elapsed_s)}{eta}")
        if self.tty:
            now = time.monotonic()
            if progress.finished is None and now - self._last < 0.5:
                return
            self._last = now
            sys.stderr.write(f"\r  {text}   ")
        elif progress.finished is not None:
            row = progress.finished
            error = f" ({row.get('error')})" if row.get("status") == "failed" else ""
            sys.stderr.write(f"  {row['job_id']}: {row['status']}{error} — {text}\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


def _on_sigterm(signum, frame) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    from vorslam.batch.execute import batch_folder_is_safe, run_batch, run_in_process
    from vorslam.batch.job import completed_row
    from vorslam.batch.plan import load_plan
    from vorslam.errors import VorSLAMError

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise VorSLAMError(f"{out}: not a folder")
    if not batch_folder_is_safe(out):
        raise VorSLAMError(f"{out}: a non-empty folder that is not a batch folder (no "
                           "results.csv); give a new or empty folder")
    if args.scheduler and (args.workers or args.in_process):
        raise VorSLAMError("--workers and --in-process are for a local run; an existing "
                           "cluster (--scheduler) has its own workers")
    plan = load_plan(args.plan, out)
    if args.dry_run:
        completed = sum(1 for job in plan.jobs if completed_row(job) is not None)
        print(f"plan {plan.name}: {len(plan.jobs)} jobs, {len(plan.sims)} simulations, "
              f"{completed} already completed in {out}")
        for job in plan.jobs:
            print(f"  {job.id}")
        return 0
    if not args.in_process:
        import vorslam.batch.dask_cluster  # noqa: F401 - says how to install Dask if missing

    display = ProgressDisplay(not args.quiet)
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        if args.in_process:
            result = run_in_process(plan, display)
        else:
            result = run_batch(plan, scheduler=args.scheduler, workers=args.workers,
                               progress=display)
    finally:
        signal.signal(signal.SIGTERM, previous)
        display.close()
    ok, failed, not_run = (result.count(s) for s in ("ok", "failed", "not run"))
    reused = sum(1 for row in result.rows if row.get("reused"))
    state = "interrupted" if result.interrupted else "finished"
    print(f"{state}: {len(result.rows)} jobs, {ok} ok ({reused} from an earlier run), "
          f"{failed} failed, {not_run} not run, {result.elapsed_s:.1f} s")
    print(f"results in {out / 'results.csv'} and {out / 'results.md'}")
    if result.interrupted:
        return 130
    return 1 if failed else 0
