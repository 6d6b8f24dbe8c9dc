"""``vorslam eval`` and the scores behind it: pure functions returning result objects, the
final trajectory scored with the online one beside it, and eval.json's sections."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.evaluate.run import (
    EvaluationError,
    ReferenceEvaluation,
    evaluate_reference,
    evaluate_relations,
    evaluate_truth,
)
from vorslam.evaluate.trajectory import absolute_trajectory_error, relations_error
from vorslam.geometry import compose, relative
from vorslam.io.tum import write_tum

STEPS = 60


@pytest.fixture()
def scored_run(tmp_path):
    """A run directory whose final trajectory is close to a known truth and whose online
    one is far from it, a reference file and a relations file made from the truth."""
    rng = np.random.default_rng(4)
    stamps = [f"{0.2 * k:.6f}" for k in range(STEPS)]
    angle = np.linspace(0.0, 2.0, STEPS)
    truth = np.column_stack((4.0 * np.cos(angle), 3.0 * np.sin(angle), angle + np.pi / 2))
    final = truth + rng.normal(0.0, 0.02, truth.shape) * [1, 1, 0]
    online = truth + rng.normal(0.0, 0.3, truth.shape) * [1, 1, 0.1]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    write_tum(run_dir / "trajectory.tum", stamps, final)
    write_tum(run_dir / "trajectory_online.tum", stamps, online)
    write_tum(tmp_path / "reference.tum", stamps, truth)
    pairs = [(k, k + 1) for k in range(STEPS - 1)] + [(0, STEPS - 1)]
    delta = relative(truth[[a for a, _ in pairs]], truth[[b for _, b in pairs]])
    with open(tmp_path / "intel.relations", "w", encoding="ascii") as out:
        for (a, b), d in zip(pairs, delta, strict=True):
            out.write(f"{stamps[a]} {stamps[b]} {float(d[0])!r} {float(d[1])!r} 0 0 0 "
                      f"{float(d[2])!r}\n")
    times = np.array([float(s) for s in stamps])
    return run_dir, tmp_path, times, truth, final, online


def test_eval_scores_the_final_trajectory_and_the_online_one_beside_it(scored_run, capsys):
    run_dir, data, times, truth, final, online = scored_run
    assert main(["eval", str(run_dir), "--reference", str(data / "reference.tum"),
                 "--relations", str(data / "intel.relations")]) == 0
    text = capsys.readouterr().out
    assert "final (trajectory.tum)" in text and "online (trajectory_online.tum)" in text
    report = json.loads((run_dir / "eval.json").read_text())
    assert set(report) == {"reference", "relations", "online"}
    assert set(report["online"]) == {"reference", "relations"}
    for section, poses in ((report, final), (report["online"], online)):
        expected = absolute_trajectory_error(poses, truth)
        assert section["reference"]["ate_rmse_m"] == pytest.approx(expected.rmse, rel=1e-12)
        assert section["reference"]["matched"] == STEPS
        relations = np.loadtxt(data / "intel.relations")[:, [0, 1, 2, 3, 7]]
        expected_rel = relations_error(times, poses, relations)
        got = section["relations"]["all"]["translational_m"]
        assert got["count"] == STEPS
        assert got["mean"] == pytest.approx(expected_rel.translational.mean(), rel=1e-9)
    # the scores tell the two apart the right way round
    assert report["reference"]["ate_rmse_m"] < 0.05 < report["online"]["reference"]["ate_rmse_m"]


def test_eval_scores_every_session_of_a_continued_map(scored_run, capsys):
    run_dir, data, times, truth, final, online = scored_run
    # the run covers the log's second half; trajectory_sessions.tum both halves
    half = STEPS // 2
    stamps = [f"{t:.6f}" for t in times]
    earlier = truth + np.random.default_rng(5).normal(0.0, 0.1, truth.shape) * [1, 1, 0]
    sessions = np.concatenate((earlier[:half], final[half:]))
    write_tum(run_dir / "trajectory.tum", stamps[half:], final[half:])
    write_tum(run_dir / "trajectory_online.tum", stamps[half:], online[half:])
    write_tum(run_dir / "trajectory_sessions.tum", stamps, sessions)
    assert main(["eval", str(run_dir), "--reference", str(data / "reference.tum"),
                 "--relations", str(data / "intel.relations")]) == 0
    assert "every session (trajectory_sessions.tum)" in capsys.readouterr().out
    report = json.loads((run_dir / "eval.json").read_text())
    assert report["sessions"]["reference"]["matched"] == STEPS
    assert report["reference"]["matched"] == STEPS - half
    expected = absolute_trajectory_error(sessions, truth)
    assert report["sessions"]["reference"]["ate_rmse_m"] == pytest.approx(expected.rmse,
                                                                          rel=1e-12)
    relations = np.loadtxt(data / "intel.relations")[:, [0, 1, 2, 3, 7]]
    expected_rel = relations_error(times, sessions, relations)
    got = report["sessions"]["relations"]["all"]["translational_m"]
    assert got["mean"] == pytest.approx(expected_rel.translational.mean(), rel=1e-9)
    # gone with its file: a re-made run without sessions has no sessions section
    (run_dir / "trajectory_sessions.tum").unlink()
    assert main(["eval", str(run_dir), "--reference", str(data / "reference.tum")]) == 0
    assert "sessions" not in json.loads((run_dir / "eval.json").read_text())


def test_eval_drops_sections_of_files_the_run_no_longer_has(scored_run, capsys):
    run_dir, data, *_ = scored_run
    (run_dir / "eval.json").write_text(json.dumps({
        "reference_smoothed": {"ate_rmse_m": 9.0}, "relations_smoothed": {},
        "online": {"reference": {"ate_rmse_m": 9.0}}, "truth": {"kept": True}}))
    (run_dir / "trajectory_online.tum").unlink()
    assert main(["eval", str(run_dir), "--reference", str(data / "reference.tum")]) == 0
    report = json.loads((run_dir / "eval.json").read_text())
    # the earlier truth section of this run stays; the smoothed and online ones go
    assert set(report) == {"truth", "reference"} and report["truth"] == {"kept": True}
    assert "online" not in capsys.readouterr().out


def test_scores_are_result_objects_of_pure_functions():
    rng = np.random.default_rng(8)
    reference = np.cumsum(rng.normal(0.0, 0.5, (30, 3)), axis=0)
    times = 0.1 * np.arange(30)
    moved = compose(np.array([3.0, -1.0, 0.7]), reference)  # a rigid motion of the truth
    result = evaluate_reference(times, moved, times + 2e-4, reference)
    assert isinstance(result, ReferenceEvaluation)
    assert result.matched == result.run_poses == 30
    assert result.error.rmse < 1e-9  # the SE(2) alignment undoes a rigid motion exactly
    assert result.as_dict()["ate_rmse_m"] == result.error.rmse
    with pytest.raises(EvaluationError, match="no reference timestamp"):
        evaluate_reference(times, moved, times + 100.0, reference)
    with pytest.raises(EvaluationError, match="cannot pair them by order"):
        evaluate_reference(times, moved, times[:-1], reference[:-1], pair_by_order=True)
    relations = np.column_stack((times[:-1], times[1:], relative(reference[:-1], reference[1:])))
    assert evaluate_relations(times, moved, relations).translational.max() < 1e-9
    truth = evaluate_truth(times, moved, times, reference)
    assert truth.consistency is None and truth.association is None
    assert truth.trajectory.rmse < 1e-9
    with pytest.raises(EvaluationError, match="no pose of the run matches"):
        evaluate_truth(times + 100.0, moved, times, reference)


def test_eval_refuses_relations_that_match_no_pose_and_writes_nothing(scored_run, capsys):
    run_dir, data, *_ = scored_run
    other = data / "other.relations"
    other.write_text("1000.0 1000.5 0.1 0 0 0 0 0.01\n2000.0 2000.5 0.1 0 0 0 0 0\n")
    assert main(["eval", str(run_dir), "--relations", str(other)]) == 1
    assert "none of its 2 relations" in capsys.readouterr().err
    assert not (run_dir / "eval.json").exists()


def test_eval_refuses_a_trajectory_with_rows_the_run_did_not_make(scored_run, capsys):
    run_dir, data, *_ = scored_run
    (run_dir / "summary.json").write_text(json.dumps({"scans": STEPS - 10}))
    assert main(["eval", str(run_dir), "--reference", str(data / "reference.tum")]) == 1
    assert f"{STEPS} poses, but the run processed {STEPS - 10} scans" in (
        capsys.readouterr().err)
    (run_dir / "summary.json").write_text(json.dumps({"scans": STEPS}))
    assert main(["eval", str(run_dir), "--reference", str(data / "reference.tum")]) == 0
