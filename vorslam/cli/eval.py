"""``vorslam eval RUN_DIR``: trajectory error, consistency and association accuracy.

The functions ``evaluate_run_*`` read a run directory and what it is scored against
(:mod:`vorslam.io.runs`) and call the pure scores of :mod:`vorslam.evaluate.run`; the
command prints their results and writes them to ``RUN_DIR/eval.json``. A run is scored on
``trajectory.tum`` (its final answer) and, when it wrote one, also on
``trajectory_online.tum`` (each scan's pose as estimated at that scan): the ``online``
section of ``eval.json``; a run that continued a saved map (``--map``) also on
``trajectory_sessions.tum`` (every session's scans, re-solved), the ``sessions`` section,
against relations or a reference only (a simulation's truth covers one log).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vorslam.io.runs import ONLINE_TRAJECTORY, SESSIONS_TRAJECTORY, TRAJECTORY

if TYPE_CHECKING:  # the command imports the library when it runs, so --help stays quick
    from vorslam.evaluate.run import ReferenceEvaluation, TruthEvaluation
    from vorslam.evaluate.trajectory import RelationsError

SECTIONS = ("truth", "relations", "reference")


def _retag(error: Exception, where: Path | str) -> Exception:
    """The evaluation's error with the file it is about in front (one line for the user)."""
    from vorslam.errors import VorSLAMError

    return VorSLAMError(f"{where}: {error}")


def evaluate_run_truth(run_dir: str | Path, sim_dir: str | Path,
                       trajectory: str = TRAJECTORY) -> TruthEvaluation:
    """Score a run directory (its ``trajectory`` file, default ``trajectory.tum``, with
    ``pose_covariance.csv`` and ``associations.csv`` when present) against the truth of a
    ``vorslam simulate`` directory: ATE, robot-pose NEES, association accuracy."""
    from vorslam.evaluate.run import AssociationRows, EvaluationError, evaluate_truth
    from vorslam.io.results import floats, ints
    from vorslam.io.runs import (
        read_feature_table,
        read_run_estimate,
        read_sim_truth,
        require_file,
    )

    run_dir, sim_dir = Path(run_dir), Path(sim_dir)
    run = read_run_estimate(run_dir, trajectory)
    truth = read_sim_truth(sim_dir)
    estimate = run.trajectory
    covariances = run.covariances
    if covariances is not None and len(covariances) != len(estimate):
        raise _retag(EvaluationError(f"{len(covariances)} rows, {trajectory} has "
                                     f"{len(estimate)}: files of different runs?"),
                     run_dir / "pose_covariance.csv")
    rows = ids = corners_xy = None
    if run.associations is not None and trajectory == TRAJECTORY:
        cols = run.associations
        rows = AssociationRows(ints(cols["step"]),
                               np.column_stack((floats(cols["x"]), floats(cols["y"]))),
                               ints(cols["nn"]), ints(cols["chosen"]), cols["decision"],
                               cols.get("check"))
        corners = read_feature_table(require_file(sim_dir / "corners.csv",
                                                  "true corners of the simulation"))
        ids, corners_xy = corners.ids, corners.features_world[:, :2]
    try:
        return evaluate_truth(estimate.timestamps, estimate.poses, truth.trajectory.timestamps,
                              truth.poses, covariances=covariances, associations=rows,
                              true_corner_ids=ids, true_corners_xy=corners_xy)
    except EvaluationError as error:
        raise _retag(error, run_dir / trajectory) from None


def evaluate_run_relations(run_dir: str | Path, relations_path: str | Path,
                           max_dt: float = 0.001, trajectory: str = TRAJECTORY
                           ) -> RelationsError:
    """The Kümmerle et al. (2009) relative error of a run directory's ``trajectory`` file
    against a relations file (ends matched within ``max_dt`` s)."""
    from vorslam.evaluate.run import evaluate_relations
    from vorslam.io.runs import read_relations, read_run_estimate

    estimate = read_run_estimate(run_dir, trajectory, extras=False).trajectory
    return evaluate_relations(estimate.timestamps, estimate.poses,
                              read_relations(relations_path), max_dt)


def evaluate_run_reference(run_dir: str | Path, reference_path: str | Path,
                           max_dt: float = 0.001, trajectory: str = TRAJECTORY,
                           pair_by_order: bool = False) -> ReferenceEvaluation:
    """ATE of a run directory's ``trajectory`` file against a reference trajectory (TUM or
    ``t x y theta``), matched by timestamp within ``max_dt`` s or in order
    (``pair_by_order``)."""
    from vorslam.evaluate.run import EvaluationError, evaluate_reference
    from vorslam.io.runs import read_reference, read_run_estimate

    estimate = read_run_estimate(run_dir, trajectory, extras=False).trajectory
    reference = read_reference(reference_path)
    try:
        return evaluate_reference(estimate.timestamps, estimate.poses, reference.timestamps,
                                  reference.poses, max_dt, pair_by_order)
    except EvaluationError as error:
        raise _retag(error, reference_path) from None


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval", help="evaluate a run against simulator truth, benchmark relations or a "
                     "reference trajectory",
        description="Print the evaluation of RUN_DIR and write it to RUN_DIR/eval.json "
                    "(sections truth / relations / reference are kept from earlier calls). "
                    "The run is scored on trajectory.tum (its final answer) and, when it "
                    "has one, on trajectory_online.tum (the poses as estimated scan by "
                    "scan: the 'online' section) and on trajectory_sessions.tum (a continued "
                    "map's every session: the 'sessions' section, relations and reference "
                    "only).")
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a folder written by 'vorslam run'")
    parser.add_argument("--truth", metavar="SIM_DIR",
                        help="a folder written by 'vorslam simulate' (ATE, NEES, associations)")
    parser.add_argument("--relations", metavar="FILE",
                        help="a Kümmerle et al. (2009) relations file (relative error)")
    parser.add_argument("--reference", metavar="TRAJ",
                        help="a reference trajectory, TUM or 't x y theta' (ATE)")
    parser.add_argument("--max-dt", type=float, default=0.001, metavar="S",
                        help="largest timestamp difference when matching poses (default 1 ms)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")
    parser.set_defaults(func=run)


def _print_truth(result: dict) -> None:
    t = result["trajectory"]
    print(f"trajectory: ATE {t['ate_rmse_m']:.3f} m RMSE (max {t['ate_max_m']:.3f}, "
          f"final {t['final_error_m']:.3f} m, final heading {t['final_heading_error_deg']:.2f}°) "
          f"over {t['poses']} poses")
    c = result.get("consistency")
    if c and c["nees_mean"] is not None:
        print(f"consistency: robot NEES mean {c['nees_mean']:.2f} (3 expected), "
              f"{100 * c['fraction_inside_95']:.0f}% of steps inside the 95% band")
    a = result.get("association")
    if a:
        print(f"association: {a['accepted']} accepted, {a['wrong_accepted']} wrong, "
              f"{a['right_but_rejected']} right but rejected, {a['unknown_checks']} unknown "
              f"checks, {a['duplicate_features']} duplicate features; precision "
              f"{a['precision']:.4f}, recall {a['recall']:.4f}")


def _print_relations(result: dict) -> None:
    print(f"relations: {result['relations_used']} of {result['relations_total']} used")
    for part in ("all", "consecutive", "long"):
        tr = result[part]["translational_m"]
        rot = result[part]["rotational_deg"]
        if tr["count"]:
            print(f"  {part:12s} {tr['mean']:.4f} ± {tr['std']:.4f} m   "
                  f"{rot['mean']:.3f} ± {rot['std']:.3f}°   ({tr['count']} relations)")


def _print_reference(result: dict) -> None:
    print(f"reference: ATE {result['ate_rmse_m']:.3f} m RMSE (max {result['ate_max_m']:.3f}, "
          f"final {result['final_error_m']:.3f} m) over {result['matched']} of "
          f"{result['run_poses']} poses")


def _check_run_rows(run_dir: Path) -> None:
    """The run's trajectory files must hold one pose per scan the run processed (its
    ``summary.json``): anything else is a mixture or a damaged file, not this run."""
    from vorslam.errors import VorSLAMError

    summary_path = run_dir / "summary.json"
    if not summary_path.is_file():
        return
    try:
        scans = json.loads(summary_path.read_text(encoding="utf-8")).get("scans")
    except (ValueError, AttributeError):
        raise VorSLAMError(f"{summary_path}: not a run summary (damaged JSON)") from None
    if not isinstance(scans, int):
        return
    for name in (TRAJECTORY, ONLINE_TRAJECTORY):
        path = run_dir / name
        if not path.is_file():
            continue
        with open(path, "rb") as handle:
            rows = sum(1 for line in handle if line.strip() and not line.startswith(b"#"))
        if rows != scans:
            raise VorSLAMError(f"{path}: {rows} poses, but the run processed {scans} scans "
                               "(summary.json): not the trajectory of this run")


def _sections(args: argparse.Namespace, run_dir: Path, trajectory: str) -> dict[str, Any]:
    """The sections asked for on the command line, scored on ``trajectory``."""
    from vorslam.errors import VorSLAMError

    out: dict[str, Any] = {}
    if args.truth:
        truth = evaluate_run_truth(run_dir, args.truth, trajectory).as_dict()
        out["truth"] = {**truth, "truth_dir": str(args.truth)}
    if args.relations:
        relations = evaluate_run_relations(run_dir, args.relations, args.max_dt, trajectory)
        if relations.used == 0:  # a score of nothing is not a score: say why instead
            raise VorSLAMError(
                f"{args.relations}: none of its {relations.total} relations has both "
                f"timestamps within {args.max_dt} s of a pose of {run_dir / trajectory} (the "
                "relations of another log?)")
        out["relations"] = {**relations.as_dict(), "max_dt_s": args.max_dt,
                            "relations_file": str(args.relations)}
    if args.reference:
        reference = evaluate_run_reference(run_dir, args.reference, args.max_dt, trajectory)
        out["reference"] = {**reference.as_dict(), "reference_file": str(args.reference)}
    return out


def run(args: argparse.Namespace) -> int:
    from vorslam.errors import VorSLAMError
    from vorslam.io.results import atomic_write_json

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise VorSLAMError(f"{run_dir}: not a run directory")
    if not (args.truth or args.relations or args.reference):
        raise VorSLAMError("give --truth SIM_DIR, --relations FILE or --reference TRAJ")
    eval_path = run_dir / "eval.json"
    report: dict[str, Any] = {}
    if eval_path.is_file():
        try:
            report = json.loads(eval_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            report = {}
        if not isinstance(report, dict):
            report = {}
    # Sections of earlier calls stay; those of other, older output layouts do not.
    report = {key: value for key, value in report.items()
              if key in SECTIONS + ("online", "sessions")}
    _check_run_rows(run_dir)
    report.update(_sections(args, run_dir, TRAJECTORY))
    online = (run_dir / ONLINE_TRAJECTORY).is_file()
    if online:
        kept = report.get("online") if isinstance(report.get("online"), dict) else {}
        report["online"] = {**kept, **_sections(args, run_dir, ONLINE_TRAJECTORY)}
    else:  # an earlier eval of a run since re-made without an online trajectory
        report.pop("online", None)
    sessions = (run_dir / SESSIONS_TRAJECTORY).is_file() and bool(args.relations
                                                                  or args.reference)
    if sessions:
        kept = report.get("sessions") if isinstance(report.get("sessions"), dict) else {}
        report["sessions"] = {**kept, **_sections(
            argparse.Namespace(**{**vars(args), "truth": None}), run_dir,
            SESSIONS_TRAJECTORY)}
    elif not (run_dir / SESSIONS_TRAJECTORY).is_file():
        report.pop("sessions", None)
    atomic_write_json(eval_path, report)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    shown = [(report, f"final ({TRAJECTORY})")]
    if online:
        shown.append((report["online"], f"online ({ONLINE_TRAJECTORY})"))
    if sessions:
        shown.append((report["sessions"], f"every session ({SESSIONS_TRAJECTORY})"))
    for section, asked, show in (("truth", args.truth, _print_truth),
                                 ("relations", args.relations, _print_relations),
                                 ("reference", args.reference, _print_reference)):
        if not asked:
            continue
        for part, label in shown:
            if section not in part:  # the sessions are not scored on a simulation's truth
                continue
            if len(shown) > 1:
                print(label)
            show(part[section])
    print(f"written to {eval_path}")
    return 0
