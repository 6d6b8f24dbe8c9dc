"""``vorslam batch``: plan expansion, jobs, resumability, and the Dask execution (same
results as in-process, failures reported, dead workers retried or reported)."""

from __future__ import annotations

import csv
import json
import os
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from vorslam.batch.execute import run_in_process
from vorslam.batch.job import JOB_FILE, run_job
from vorslam.batch.plan import PlanError, load_plan
from vorslam.batch.report import METRIC_COLUMNS
from vorslam.cli.main import main
from vorslam.errors import ConfigError, MissingDependencyError

SMALL_PLAN = """
name = "small"
methods = ["vorslam", "nn"]
stop_after = 20

[[simulate]]
world = "square_room"
seeds = [1, 2]
steps = 20
"""


def write_plan(folder: Path, text: str, name: str = "plan.toml") -> Path:
    path = folder / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, encoding="utf-8", newline="") as handle:
        return list(csv.DictReader(handle))


class CountingRunner:
    """Runs jobs with :func:`run_job` and remembers which ones ran (in-process only)."""

    def __init__(self) -> None:
        self.ran: list[str] = []

    def __call__(self, job):
        self.ran.append(job.id)
        return run_job(job)


# ------------------------------------------------------------------------- plans
def test_plan_is_the_product_of_inputs_methods_variants_and_grid(tmp_path) -> None:
    plan_path = write_plan(tmp_path, """
        methods = ["vorslam", "nn"]
        [set]
        "ekf.motion_model" = "constant"
        [grid]
        "shape.vs_max" = [1.5, 3.0]
        "shape.vb_max" = [2.0]
        [[variants]]
        name = "q-sim"
        "ekf.q_xy" = 0.01
        [[variants]]
        name = "q-small"
        "ekf.q_xy" = 0.003
        [[simulate]]
        world = "square_room"
        seeds = {start = 5, count = 3}
        noise = ["default", "paper"]
        [[logs]]
        path = "some/log.clf"
        name = "fleet1"
    """)
    plan = load_plan(plan_path, tmp_path / "out")
    inputs = 3 * 2 + 1
    assert len(plan.jobs) == inputs * 2 * 2 * 2
    assert len({job.id for job in plan.jobs}) == len(plan.jobs)
    assert len(plan.sims) == 6  # shared by both methods, variants and grid points
    job = next(j for j in plan.jobs if j.id == "square_room-s6-paper-nn-q-small-vs_max=3-vb_max=2")
    overrides = dict(job.overrides)
    assert overrides == {"ekf.motion_model": "constant", "ekf.q_xy": 0.003,
                         "shape.vs_max": 3.0, "shape.vb_max": 2.0, "pipeline.method": "nn"}
    assert job.sim.seed == 6 and job.sim.noise == "paper" and job.truth
    assert Path(job.out_dir) == (tmp_path / "out" / job.id).resolve()
    log_job = next(j for j in plan.jobs if j.input == "fleet1")
    assert log_job.log == str((tmp_path / "some" / "log.clf").resolve())
    assert log_job.sim is None and not log_job.truth
    assert plan.grid_keys == ["shape.vs_max", "shape.vb_max"]


@pytest.mark.parametrize("text, fragment", [
    ("[[simulate]]\nworld = 'square_room'\nseeds = [1, 1]\n", "seed is listed twice"),
    ("[[simulate]]\nworld = 'nowhere'\nseed = 1\n", "unknown world"),
    ("methods = ['oracle']\n[[logs]]\npath = 'x.clf'\n", "needs simulator truth"),
    ("[[simulate]]\nworld = 'square_room'\nseed = 1\nspeed = 2\n", "simulate[0].speed"),
    ("colour = 'red'\n[[simulate]]\nworld = 'square_room'\n", "colour"),
    ("[grid]\n'shape.vs_max' = 3\n[[simulate]]\nworld = 'square_room'\n", "non-empty list"),
    ("methods = ['vorslam']\n", "no input"),
    ("[[simulate]]\nworld = 'square_room'\nseeds = {start = 3, stop = 3}\n", "holds no seed"),
    ("[[simulate]]\nworld = 'square_room'\nnoise = 'loud'\n", "unknown profile"),
    ("[[logs]]\npath = 'a/x.clf'\n[[logs]]\npath = 'b/x.clf'\n", "share the id"),
])
def test_malformed_plans_name_the_key(tmp_path, text, fragment) -> None:
    plan_path = write_plan(tmp_path, text)
    with pytest.raises(PlanError, match="plan.toml") as caught:
        load_plan(plan_path, tmp_path / "out")
    assert fragment in str(caught.value)


def test_a_bad_configuration_value_is_reported_before_any_job(tmp_path) -> None:
    plan_path = write_plan(tmp_path, """
        [grid]
        "shape.vs_max" = [1.0, -2.0]
        [[simulate]]
        world = "square_room"
    """)
    with pytest.raises(ConfigError, match="shape.vs_max"):
        load_plan(plan_path, tmp_path / "out")
    with pytest.raises(ConfigError, match="ekf.no_such_key"):
        load_plan(write_plan(tmp_path, "[set]\n'ekf.no_such_key' = 1\n[[simulate]]\n"
                                       "world = 'square_room'\n"), tmp_path / "out")


# ------------------------------------------------------------------ in-process
@pytest.mark.slow
def test_failures_are_recorded_and_a_rerun_skips_completed_jobs(tmp_path) -> None:
    plan_path = write_plan(tmp_path, SMALL_PLAN + """
        [[logs]]
        path = "missing.clf"
        name = "missing"
    """)
    out = tmp_path / "out"
    plan = load_plan(plan_path, out)
    runner = CountingRunner()
    result = run_in_process(plan, job_runner=runner)
    assert len(runner.ran) == 6 and not result.interrupted
    rows = read_rows(out / "results.csv")
    assert [r["job_id"] for r in rows] == [job.id for job in plan.jobs]
    status = {r["job_id"]: r["status"] for r in rows}
    assert status == {job.id: ("failed" if job.input == "missing" else "ok")
                      for job in plan.jobs}
    failed = next(r for r in rows if r["job_id"] == "missing-nn")
    assert "missing.clf" in failed["error"] and "no such file" in failed["error"]
    record = json.loads((out / "missing-nn" / JOB_FILE).read_text())
    assert "Traceback" in record["traceback"]
    ok = next(r for r in rows if r["job_id"] == "square_room-s1-default-nn")
    assert int(ok["scans"]) == 20 and float(ok["ate_rmse_m"]) >= 0
    assert float(ok["assoc_precision"]) <= 1 and float(ok["nees_mean"]) > 0
    assert 0 < float(ok["job_cpu_s"]) <= float(ok["job_wall_s"]) + 0.01
    assert (out / "square_room-s1-default-nn" / "eval.json").is_file()
    assert "failed" in (out / "results.md").read_text()
    # The simulation is shared: written once, under sims/.
    assert sorted(p.name for p in (out / "sims").iterdir()) == [
        "square_room-s1-default-n20", "square_room-s2-default-n20"]

    stamps = {job.id: os.stat(Path(job.out_dir) / JOB_FILE).st_mtime_ns
              for job in plan.jobs if job.input != "missing"}
    again = CountingRunner()
    result = run_in_process(load_plan(plan_path, out), job_runner=again)
    assert again.ran == ["missing-vorslam", "missing-nn"]  # only the failed ones run again
    assert result.count("ok") == 4 and sum(bool(r["reused"]) for r in result.rows) == 4
    assert stamps == {job_id: os.stat(out / job_id / JOB_FILE).st_mtime_ns
                      for job_id in stamps}
    rerun_rows = read_rows(out / "results.csv")
    for before, after in zip(rows, rerun_rows, strict=True):
        assert [before[c] for c in METRIC_COLUMNS] == [after[c] for c in METRIC_COLUMNS]


def test_a_changed_plan_reruns_the_jobs_it_changed(tmp_path) -> None:
    out = tmp_path / "out"
    plan_path = write_plan(tmp_path, SMALL_PLAN.replace('["vorslam", "nn"]', '["nn"]'))
    run_in_process(load_plan(plan_path, out))
    changed = write_plan(tmp_path, SMALL_PLAN.replace('["vorslam", "nn"]', '["nn"]')
                         .replace("stop_after = 20", "stop_after = 10"))
    runner = CountingRunner()
    run_in_process(load_plan(changed, out), job_runner=runner)
    assert len(runner.ran) == 2
    assert {r["scans"] for r in read_rows(out / "results.csv")} == {"10"}


@pytest.mark.slow
def test_an_interrupted_batch_loses_only_the_job_in_flight(tmp_path) -> None:
    out = tmp_path / "out"
    plan = load_plan(write_plan(tmp_path, SMALL_PLAN), out)
    calls = []

    def interrupted_at_third(job):
        calls.append(job.id)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return run_job(job)

    result = run_in_process(plan, job_runner=interrupted_at_third)
    assert result.interrupted
    assert [r["status"] for r in read_rows(out / "results.csv")] == [
        "ok", "ok", "not run", "not run"]
    runner = CountingRunner()
    result = run_in_process(load_plan(write_plan(tmp_path, SMALL_PLAN), out), job_runner=runner)
    assert runner.ran == [job.id for job in plan.jobs[2:]]
    assert result.count("ok") == 4


def test_oracle_jobs_get_the_simulations_truth(tmp_path) -> None:
    plan_path = write_plan(tmp_path, """
        methods = ["oracle"]
        [set]
        "ekf.motion_model" = "constant"
        [[simulate]]
        world = "square_room"
        seed = 3
        steps = 25
    """)
    result = run_in_process(load_plan(plan_path, tmp_path / "out"))
    row = result.rows[0]
    assert row["status"] == "ok", row["error"]
    # The oracle associates every labelled observation with its own corner's feature.
    assert row["assoc_wrong"] == 0 and row["assoc_accepted"] > 0
    assert row["assoc_recall"] == pytest.approx(1.0)


# ------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_cli_help_dry_run_and_in_process(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit):
        main(["batch", "--help"])
    text = capsys.readouterr().out
    assert "[[simulate]]" in text and "[grid]" in text and "--scheduler" in text
    plan_path = write_plan(tmp_path, SMALL_PLAN)
    assert main(["batch", str(plan_path), "-o", str(tmp_path / "out"), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "4 jobs, 2 simulations" in text and "square_room-s2-default-nn" in text
    assert not (tmp_path / "out").exists()
    assert main(["batch", str(plan_path), "-o", str(tmp_path / "out"), "--in-process",
                 "--quiet"]) == 0
    assert "4 ok" in capsys.readouterr().out
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert main(["batch", str(plan_path), "-o", str(tmp_path / "other")]) == 1
    assert "not a batch folder" in capsys.readouterr().err


def test_without_dask_the_command_says_how_to_install_it(tmp_path, monkeypatch,
                                                         capsys) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    monkeypatch.delitem(sys.modules, "vorslam.batch.dask_cluster", raising=False)
    with pytest.raises(MissingDependencyError, match=r"vorslam\[batch\]"):
        import vorslam.batch.dask_cluster  # noqa: F401
    monkeypatch.delitem(sys.modules, "vorslam.batch.dask_cluster", raising=False)
    assert main(["batch", str(write_plan(tmp_path, SMALL_PLAN)), "-o",
                 str(tmp_path / "out")]) == 1
    assert 'pip install "vorslam[batch]"' in capsys.readouterr().err


# ------------------------------------------------------------------------ Dask
@pytest.fixture(scope="module")
def dask_client():
    """A local cluster of two single-threaded worker processes; a task whose worker dies
    twice is given up (KilledWorker) instead of the default four times."""
    pytest.importorskip("distributed", reason="Dask is the optional extra 'batch'")
    import dask

    from vorslam.batch.dask_cluster import open_client

    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        with open_client(workers=2) as client:
            yield client


@pytest.mark.slow
def test_dask_gives_the_same_results_as_in_process(tmp_path, dask_client) -> None:
    from vorslam.batch.execute import run_on_dask

    plan_path = write_plan(tmp_path, SMALL_PLAN)
    local = run_in_process(load_plan(plan_path, tmp_path / "local"))
    remote = run_on_dask(load_plan(plan_path, tmp_path / "dask"), dask_client)
    assert remote.count("ok") == 4 and local.count("ok") == 4
    local_rows = read_rows(tmp_path / "local" / "results.csv")
    dask_rows = read_rows(tmp_path / "dask" / "results.csv")
    assert [r["job_id"] for r in dask_rows] == [r["job_id"] for r in local_rows]
    for mine, theirs in zip(local_rows, dask_rows, strict=True):
        assert {c: mine[c] for c in METRIC_COLUMNS} == {c: theirs[c] for c in METRIC_COLUMNS}
        assert theirs["worker"].startswith("tcp://127.0.0.1")
    # Both workers ran jobs, and each saw one BLAS thread.
    workers = set()
    for row in dask_rows:
        record = json.loads((tmp_path / "dask" / row["job_id"] / JOB_FILE).read_text())
        workers.add(record["worker"]["worker"])
        assert set(record["worker"]["env"].values()) == {"1"}
    assert len(workers) == 2
    # The trajectories themselves are the same, to the last digit.
    for row in dask_rows:
        name = f"{row['job_id']}/trajectory.tum"
        assert (tmp_path / "dask" / name).read_text() == (tmp_path / "local" / name).read_text()


@pytest.mark.slow
def test_dask_reports_a_failing_job_and_skips_completed_ones(tmp_path, dask_client) -> None:
    from vorslam.batch.execute import run_on_dask

    plan_path = write_plan(tmp_path, SMALL_PLAN.replace('["vorslam", "nn"]', '["nn"]') + """
        [[logs]]
        path = "missing.clf"
    """)
    out = tmp_path / "out"
    first = run_on_dask(load_plan(plan_path, out), dask_client)
    assert [r["status"] for r in first.rows] == ["ok", "ok", "failed"]
    assert "missing.clf" in first.rows[2]["error"]
    stamps = [os.stat(out / r["job_id"] / JOB_FILE).st_mtime_ns for r in first.rows[:2]]
    again = run_on_dask(load_plan(plan_path, out), dask_client)
    assert again.ran == 1  # only the failed job was submitted
    assert [bool(r["reused"]) for r in again.rows] == [True, True, False]
    assert stamps == [os.stat(out / r["job_id"] / JOB_FILE).st_mtime_ns
                      for r in again.rows[:2]]


@pytest.mark.slow
def test_a_job_whose_worker_dies_is_retried_or_reported(tmp_path, dask_client) -> None:
    from vorslam.batch.execute import run_on_dask

    markers = tmp_path / "markers"
    markers.mkdir()

    def dies_on_demand(job):  # pickled by value: defined in the test
        import os as _os
        from pathlib import Path as _Path

        from vorslam.batch.job import run_job as _run_job

        marker = _Path(str(markers)) / job.id
        if job.input == "doomed" or (job.method == "nn" and not marker.exists()):
            marker.touch()
            _os._exit(1)  # the worker process dies mid-job, as on an out-of-memory kill
        return _run_job(job)

    plan_path = write_plan(tmp_path, SMALL_PLAN.replace("seeds = [1, 2]", "seeds = [1]") + """
        [[simulate]]
        world = "square_room"
        name = "doomed"
        seed = 9
        steps = 5
    """)
    out = tmp_path / "out"
    result = run_on_dask(load_plan(plan_path, out), dask_client, job_runner=dies_on_demand)
    status = {r["job_id"]: r["status"] for r in result.rows}
    assert status == {"square_room-s1-default-vorslam": "ok",
                      "square_room-s1-default-nn": "ok",  # killed once, retried
                      "doomed-s9-default-vorslam": "failed", "doomed-s9-default-nn": "failed"}
    assert (markers / "square_room-s1-default-nn").exists()
    doomed = next(r for r in result.rows if r["job_id"] == "doomed-s9-default-nn")
    assert "KilledWorker" in doomed["error"]
    assert json.loads((out / "doomed-s9-default-nn" / JOB_FILE).read_text())["row"][
        "status"] == "failed"
    rows = read_rows(out / "results.csv")
    assert len(rows) == 4 and np.all([r["status"] in ("ok", "failed") for r in rows])


@pytest.mark.slow
def test_the_same_plan_runs_on_an_existing_cluster(tmp_path, dask_client) -> None:
    from vorslam.batch.execute import run_batch

    plan_path = write_plan(tmp_path, SMALL_PLAN.replace('["vorslam", "nn"]', '["nn"]'))
    result = run_batch(load_plan(plan_path, tmp_path / "out"),
                       scheduler=dask_client.scheduler.address)
    assert result.count("ok") == 2
    workers = set(dask_client.scheduler_info()["workers"])
    assert {row["worker"] for row in result.rows} <= workers


@pytest.mark.slow
def test_an_interrupted_dask_batch_keeps_what_finished(tmp_path, dask_client) -> None:
    import time

    from vorslam.batch.execute import run_on_dask

    def stop_after_first(progress) -> None:
        if progress.finished is not None:
            raise KeyboardInterrupt

    plan_path = write_plan(tmp_path, SMALL_PLAN)
    out = tmp_path / "out"
    result = run_on_dask(load_plan(plan_path, out), dask_client, progress=stop_after_first)
    assert result.interrupted
    statuses = [r["status"] for r in read_rows(out / "results.csv")]
    assert statuses.count("ok") == 1 and statuses.count("not run") == 3
    # A cancelled job already running on a worker finishes there (a local cluster's workers
    # are stopped with the batch instead); wait for it before resuming.
    deadline = time.monotonic() + 60
    while any(dask_client.processing().values()) and time.monotonic() < deadline:
        time.sleep(0.2)
    again = run_on_dask(load_plan(plan_path, out), dask_client)
    assert again.count("ok") == 4 and 2 <= again.ran <= 3


def test_job_configuration_pins_kiss_icp_to_one_thread(tmp_path) -> None:
    from vorslam.batch.job import job_config

    config_file = tmp_path / "threads.toml"
    config_file.write_text("[scanmatch]\nmax_threads = 0\n[shape]\nvs_max = 1.25\n")
    plan = load_plan(write_plan(tmp_path, """
        config = "threads.toml"
        [grid]
        "shape.vb_max" = [1.0]
        [[simulate]]
        world = "square_room"
    """), tmp_path / "out")
    config = job_config(plan.jobs[0])
    assert config.scanmatch.max_threads == 1
    assert config.shape.vs_max == 1.25 and config.shape.vb_max == 1.0
    explicit = load_plan(write_plan(tmp_path, """
        [set]
        "scanmatch.max_threads" = 2
        [[simulate]]
        world = "square_room"
    """, "explicit.toml"), tmp_path / "out2")
    assert job_config(explicit.jobs[0]).scanmatch.max_threads == 2


def test_two_attempts_of_one_job_do_not_delete_each_others_files(tmp_path,
                                                                  monkeypatch) -> None:
    """A cancelled attempt may still run on a worker while the resumed batch runs the job
    again: here a second attempt runs from start to end between the first one's run and
    its evaluation. The first attempt's files survive it, both end ok, and the job's
    folder is left with one attempt's complete files and no attempt folders."""
    import vorslam.runner as runner

    plan = load_plan(write_plan(tmp_path, SMALL_PLAN), tmp_path / "out")
    job = plan.jobs[0]
    real_run_log = runner.run_log
    second = []

    def run_log_then_a_second_attempt(log_path, out, *args, **kwargs):
        result = real_run_log(log_path, out, *args, **kwargs)
        if not second:
            second.append(None)  # the second attempt's own run_log goes straight through
            written = sorted(p.name for p in Path(out).iterdir())
            second[0] = run_job(job)
            assert sorted(p.name for p in Path(out).iterdir()) == written
        return result

    monkeypatch.setattr(runner, "run_log", run_log_then_a_second_attempt)
    first = run_job(job)
    assert second[0]["status"] == "ok", second[0]["error"]
    assert first["status"] == "ok", first["error"]
    out = Path(job.out_dir)
    assert json.loads((out / JOB_FILE).read_text())["row"]["status"] == "ok"
    assert (out / "eval.json").is_file() and (out / "trajectory.tum").is_file()
    assert not [p.name for p in out.parent.iterdir() if p.name.startswith(".")]
