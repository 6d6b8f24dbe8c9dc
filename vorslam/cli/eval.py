"""``vorslam eval RUN_DIR``: trajectory error, consistency and association accuracy."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval", help="evaluate a run against simulator truth, benchmark relations or a "
                     "reference trajectory",
        description="Print the evaluation of RUN_DIR and write it to RUN_DIR/eval.json "
                    "(sections truth / relations / reference are kept from earlier calls).")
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
    from vorslam.evaluate.run import SMOOTHED

    summary_path = run_dir / "summary.json"
    if not summary_path.is_file():
        return
    try:
        scans = json.loads(summary_path.read_text(encoding="utf-8")).get("scans")
    except (ValueError, AttributeError):
        raise VorSLAMError(f"{summary_path}: not a run summary (damaged JSON)") from None
    if not isinstance(scans, int):
        return
    for name in ("trajectory.tum", "trajectory_online.tum", SMOOTHED):
        path = run_dir / name
        if not path.is_file():
            continue
        with open(path, "rb") as handle:
            rows = sum(1 for line in handle if line.strip() and not line.startswith(b"#"))
        if rows != scans:
            raise VorSLAMError(f"{path}: {rows} poses, but the run processed {scans} scans "
                               "(summary.json): not the trajectory of this run")


def _used(result: dict, run_dir: Path, max_dt: float) -> dict:
    """``result`` of :func:`evaluate_relations`, or an error when no relation could be used."""
    from vorslam.errors import VorSLAMError

    if result["relations_used"] == 0:
        raise VorSLAMError(
            f"{result['relations_file']}: none of its {result['relations_total']} relations "
            f"has both timestamps within {max_dt} s of a pose of {run_dir} (the relations "
            "of another log?)")
    return result


def run(args: argparse.Namespace) -> int:
    from vorslam.errors import VorSLAMError
    from vorslam.evaluate.run import (
        SMOOTHED,
        evaluate_reference,
        evaluate_relations,
        evaluate_truth,
    )
    from vorslam.io.results import atomic_write_json

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise VorSLAMError(f"{run_dir}: not a run directory")
    if not (args.truth or args.relations or args.reference):
        raise VorSLAMError("give --truth SIM_DIR, --relations FILE or --reference TRAJ")
    eval_path = run_dir / "eval.json"
    report = {}
    if eval_path.is_file():
        try:
            report = json.loads(eval_path.read_text(encoding="utf-8"))
        except ValueError:  # not JSON, not UTF-8: an earlier eval's file, redone
            report = {}
    _check_run_rows(run_dir)
    if args.truth:
        truth = evaluate_truth(run_dir, args.truth)
        truth.pop("_nees", None)
        truth["truth_dir"] = str(args.truth)
        report["truth"] = truth
    smoothed = (run_dir / SMOOTHED).is_file()
    if not smoothed:  # an earlier eval of a run since re-made without loops
        report.pop("relations_smoothed", None)
        report.pop("reference_smoothed", None)
    if args.relations:
        report["relations"] = _used(evaluate_relations(run_dir, args.relations, args.max_dt),
                                    run_dir, args.max_dt)
        if smoothed:
            report["relations_smoothed"] = _used(
                evaluate_relations(run_dir, args.relations, args.max_dt, SMOOTHED),
                run_dir, args.max_dt)
    if args.reference:
        report["reference"] = evaluate_reference(run_dir, args.reference, args.max_dt)
        if smoothed:
            report["reference_smoothed"] = evaluate_reference(run_dir, args.reference,
                                                              args.max_dt, SMOOTHED)
    atomic_write_json(eval_path, report)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    if args.truth:
        _print_truth(report["truth"])
    for asked, section, show in ((args.relations, "relations", _print_relations),
                                 (args.reference, "reference", _print_reference)):
        for key, label in ((section, "filtered (trajectory.tum)"),
                           (f"{section}_smoothed", f"smoothed ({SMOOTHED})")):
            if asked and key in report and (smoothed or key == section):
                if smoothed:
                    print(label)
                show(report[key])
    print(f"written to {eval_path}")
    return 0
