"""Summarise the NEES Monte Carlo batch (``examples/nees_montecarlo.toml``).

For each variant of the plan (the filter's process noise Q), read every job's
``trajectory.tum`` and ``pose_covariance.csv`` against its simulation's
``groundtruth.tum``, average the robot NEES over the runs step by step, and print the
share of steps whose average lies inside the 95 % band of a chi-square with 3 x runs
degrees of freedom divided by the runs (consistency: about 95 % with the right Q).

    vorslam batch examples/nees_montecarlo.toml -o out/nees
    python examples/nees_montecarlo.py out/nees
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from vorslam.batch.report import read_results_csv
from vorslam.evaluate.trajectory import match_times, pose_nees
from vorslam.io.results import read_pose_covariance
from vorslam.io.tum import read_tum


def job_nees(job_dir: Path) -> np.ndarray:
    """Robot NEES ``(K,)`` per step of one job against its simulation's truth (NaN where
    the pose covariance is singular, as at the known start)."""
    record = json.loads((job_dir / "job.json").read_text(encoding="utf-8"))
    sim_dir = Path(record["job"]["sim"]["sim_dir"])
    run = read_tum(job_dir / "trajectory.tum")
    _, covariances = read_pose_covariance(job_dir / "pose_covariance.csv")
    truth = read_tum(sim_dir / "groundtruth.tum")
    poses, true_poses = run.poses, truth.poses
    i_run, i_true = match_times(run.timestamps, truth.timestamps, 1e-6)
    nees = np.full(len(true_poses), np.nan)
    nees[i_true] = pose_nees(poses[i_run], covariances[i_run], true_poses[i_true])
    return nees


def summarise(batch_dir: Path) -> dict[str, dict[str, float]]:
    """Per variant: runs, steps, mean NEES, and the share of steps inside the 95 % band."""
    rows = [r for r in read_results_csv(batch_dir / "results.csv") if r["status"] == "ok"]
    by_variant: dict[str, list[np.ndarray]] = {}
    for row in rows:
        by_variant.setdefault(row["variant"], []).append(job_nees(batch_dir / row["job_id"]))
    out = {}
    for variant, runs in by_variant.items():
        length = min(len(n) for n in runs)
        stacked = np.array([n[:length] for n in runs])
        # Step 0 is the known start (zero covariance): no NEES there.
        mean_nees = np.nanmean(stacked[:, 1:], axis=0)
        count = len(runs)
        low, high = chi2.ppf([0.025, 0.975], 3 * count) / count
        inside = (mean_nees > low) & (mean_nees < high)
        out[variant] = {"runs": count, "steps": int(len(mean_nees)),
                        "mean_nees": float(np.mean(mean_nees)), "band_low": float(low),
                        "band_high": float(high), "inside_95": float(np.mean(inside))}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("batch_dir", type=Path, help="the folder 'vorslam batch' wrote")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(argv)
    if not (args.batch_dir / "results.csv").is_file():
        print(f"{args.batch_dir}: no results.csv; run first:  vorslam batch "
              f"examples/nees_montecarlo.toml -o {args.batch_dir}", file=sys.stderr)
        return 1
    summary = summarise(args.batch_dir)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    for variant, s in summary.items():
        print(f"{variant or '(no variant)'}: {s['runs']} runs, {s['steps']} steps, average "
              f"NEES {s['mean_nees']:.2f} (3 expected); {100 * s['inside_95']:.0f} % of the "
              f"steps inside the 95 % band [{s['band_low']:.2f}, {s['band_high']:.2f}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
