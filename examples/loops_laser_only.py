"""Laser odometry + loop closure + pose-graph back end, without the EKF, on the real logs.

How much of the accuracy target the back end reaches by itself: every scan goes through
:class:`vorslam.odometry.LaserOdometry` (wheel odometry as the initial guess) and then
:class:`vorslam.loops.LoopCloser` (keyframes, place recognition, pose graph); the pose
follows the graph after each loop. The smoothed trajectory
(:meth:`LoopCloser.smoothed_poses`) is written as TUM (``timestamp x y z qx qy qz qw``,
timestamps verbatim from the log) and scored:

- Intel ``intel-910scans-odom.clf`` against ``intel.relations`` (Kümmerle et al. 2009;
  relations with both ends within 1 ms of a scan: all / consecutive / long);
- MIT CSAIL ``mit-csail.clf.gz`` (raw) against the corrected robot poses of
  ``csail-course-robotlaser1.log`` (ATE after SE(2) alignment, matched by timestamp);
- ACES, FR079, the MIT infinite corridor and the Freiburg campus: their GMapping-corrected
  logs made into SLAM inputs by ``vorslam perturb`` (motion-proportional odometry noise,
  seed 0, written once into ``--work``), ATE against the corrected poses.

Prints one table row per log and method (laser odometry alone; with loops): error, ms per
scan of the loop stage (median, p95, mean) and of the laser odometry, loops accepted and
rejected by reason.

    MPLBACKEND=Agg python examples/loops_laser_only.py                 # Intel and CSAIL
    python examples/loops_laser_only.py --logs intel csail aces fr079 corridor campus
    python examples/loops_laser_only.py --logs intel --set search_sigmas=4 -o out/
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
import tomllib
from pathlib import Path

import numpy as np

from vorslam.evaluate.trajectory import (
    absolute_trajectory_error,
    match_times,
    relations_error,
)
from vorslam.geometry import compose, compose_jacobians, relative
from vorslam.io.logs import open_log
from vorslam.io.runs import read_relations
from vorslam.io.tum import write_tum
from vorslam.loops import LoopCloser, LoopConfig
from vorslam.odometry import LaserOdometry, LaserOdometryConfig

DATA = Path(os.environ.get("VORSLAM_SHARED_DATA",
                          Path(__file__).resolve().parents[1].parent / "shared" / "data"))
MATCH_TOLERANCE = 1e-3  # s

# name: (log, kind of reference, reference file or the corrected log to perturb)
LOGS = {
    "intel": ("intel/intel-910scans-odom.clf", "relations", "intel/intel.relations"),
    "csail": ("mit-csail/mit-csail.clf.gz", "carmen", "mit-csail/csail-course-robotlaser1.log"),
    "aces": (None, "perturb", "aces/aces-corrected.log.gz"),
    "fr079": (None, "perturb", "fr079/freiburg-079-corrected.log.gz"),
    "corridor": (None, "perturb", "mit-infinite-corridor/infinite-corridor-corrected.log.gz"),
    "campus": (None, "perturb", "freiburg-campus/freiburg-campus-corrected.log.gz"),
}


def run_laser_loops(scans: list, odometry_config: LaserOdometryConfig,
                    loop_config: LoopConfig) -> dict:
    """Laser odometry and the loop closer over ``scans``.

    Returns the smoothed poses ``(N, 3)`` and the laser-odometry poses ``(N, 3)`` (world
    frame = the first robot pose), per-scan times (ms) of both stages, the closer's stats
    and the number of loop events.
    """
    odometry = LaserOdometry(odometry_config)
    closer = LoopCloser(loop_config)
    pose = np.zeros(3)
    pose_cov = np.zeros((3, 3))
    odometry_poses, odometry_ms, loop_ms = [], [], []
    previous = None
    for scan in scans:
        guess = None
        if previous is not None and scan.odometry is not None and previous.odometry is not None:
            guess = relative(previous.odometry, scan.odometry)
        points = scan.points_robot()
        start = time.perf_counter()
        result = odometry.step(points, guess, scan.laser_pose[:2])
        middle = time.perf_counter()
        jac_pose, jac_increment = compose_jacobians(pose, result.increment)
        pose_cov = (jac_pose @ pose_cov @ jac_pose.T
                    + jac_increment @ result.covariance @ jac_increment.T)
        pose = compose(pose, result.increment)
        event = closer.add_scan(scan.index, pose, pose_cov, points, result.increment,
                                result.covariance, sensor_origin=scan.laser_pose[:2])
        if event is not None:
            # The robot follows the graph; as certain as the keyframe it matched plus the match.
            pose = event.optimized_pose if event.optimized_pose is not None \
                else event.measured_pose
            pose_cov = event.absolute_covariance
        end = time.perf_counter()
        odometry_ms.append(1e3 * (middle - start))
        loop_ms.append(1e3 * (end - middle))
        odometry_poses.append(result.pose)
        previous = scan
    smoothed = closer.smoothed_poses([scan.index for scan in scans])
    return {"poses": smoothed, "odometry_poses": np.array(odometry_poses),
            "odometry_ms": np.array(odometry_ms), "loop_ms": np.array(loop_ms),
            "stats": closer.stats, "keyframes": closer.num_keyframes}


def score(name: str, kind: str, reference: Path, times: np.ndarray, poses: np.ndarray) -> dict:
    """The error of ``poses`` ``(N, 3)`` at ``times`` ``(N,)`` against the log's reference."""
    if kind == "relations":
        return relations_error(times, poses, read_relations(reference),
                               MATCH_TOLERANCE).as_dict()
    if kind == "carmen":
        ref = list(open_log(reference))
        ref_times = np.array([s.timestamp for s in ref])
        ref_poses = np.array([s.odometry for s in ref])
    else:
        from vorslam.io.tum import read_tum

        trajectory = read_tum(reference)
        ref_times, ref_poses = trajectory.timestamps, trajectory.poses
        if len(ref_poses) == len(poses) and not np.all(np.diff(ref_times) > 0.0):
            # vorslam perturb writes one reference pose per scan; some logs' timestamps are
            # constant or jump back, so pair them by order.
            out = absolute_trajectory_error(poses, ref_poses).as_dict()
            out["matched"] = len(poses)
            return out
    i_ref, i_est = match_times(ref_times, times, MATCH_TOLERANCE)
    out = absolute_trajectory_error(poses[i_est], ref_poses[i_ref]).as_dict()
    out["matched"] = int(len(i_est))
    return out


def headline(kind: str, error: dict) -> str:
    """The error columns of a table row."""
    if kind == "relations":
        parts = []
        for subset in ("all", "consecutive", "long"):
            t = error[subset]["translational_m"]
            r = error[subset]["rotational_deg"]
            parts.append(f"{subset} {t['mean']:.4f}±{t['std']:.4f} m "
                         f"{r['mean']:.2f}±{r['std']:.2f}° (n={t['count']})")
        return "relations " + "; ".join(parts)
    return (f"ATE rmse {error['ate_rmse_m']:.3f} m, median {error['ate_median_m']:.3f} m, "
            f"max {error['ate_max_m']:.3f} m, heading rmse {error['heading_rmse_deg']:.2f}° "
            f"({error['matched']} poses)")


def prepare(name: str, work: Path) -> tuple[Path, str, Path] | None:
    """The input log, the kind of reference and the reference of ``name`` (None: absent)."""
    log, kind, reference = LOGS[name]
    if kind != "perturb":
        log_path, ref_path = DATA / log, DATA / reference
        return (log_path, kind, ref_path) if log_path.exists() and ref_path.exists() else None
    source = DATA / reference
    if not source.exists():
        return None
    from vorslam.sim.perturb import perturb_log

    work.mkdir(parents=True, exist_ok=True)
    log_path = work / f"{name}-perturbed.log.gz"
    ref_path = work / f"{name}-perturbed.reference.tum"
    if not (log_path.exists() and ref_path.exists()):
        perturb_log(source, log_path, np.random.default_rng(0))
    return log_path, "tum", ref_path


def parse_sets(sets: list[str]) -> dict:
    """``key=value`` overrides of :class:`LoopConfig` (values in TOML syntax)."""
    overrides = {}
    for item in sets:
        key, _, text = item.partition("=")
        overrides[key.strip()] = tomllib.loads(f"v = {text.strip()}")["v"]
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", nargs="+", default=["intel", "csail"], choices=list(LOGS))
    parser.add_argument("-o", "--output", type=Path, default=Path("loops_laser_only"),
                        help="directory for the trajectories and results.json")
    parser.add_argument("--work", type=Path, default=None,
                        help="where the perturbed logs are written once (default OUTPUT/inputs)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a LoopConfig field (TOML value)")
    parser.add_argument("--stop-after", type=int, default=None, metavar="N",
                        help="only the first N scans of each log")
    args = parser.parse_args()

    loop_config = dataclasses.replace(LoopConfig(), **parse_sets(args.set))
    args.output.mkdir(parents=True, exist_ok=True)
    work = args.work or args.output / "inputs"
    results = {}
    for name in args.logs:
        prepared = prepare(name, work)
        if prepared is None:
            print(f"{name}: log or reference absent, skipped")
            continue
        log_path, kind, ref_path = prepared
        scans = list(open_log(log_path))[: args.stop_after]
        times = np.array([scan.timestamp for scan in scans])
        start = time.perf_counter()
        run = run_laser_loops(scans, LaserOdometryConfig(), loop_config)
        wall = time.perf_counter() - start
        write_tum(args.output / f"{name}_loops.tum", [scan.stamp for scan in scans],
                  run["poses"], header=f"laser odometry + loops of {log_path.name} "
                                       "(examples/loops_laser_only.py)")
        write_tum(args.output / f"{name}_laser_odometry.tum", [scan.stamp for scan in scans],
                  run["odometry_poses"], header=f"laser odometry of {log_path.name}")
        errors = {"laser odometry": score(name, kind, ref_path, times, run["odometry_poses"]),
                  "+ loops": score(name, kind, ref_path, times, run["poses"])}
        loop_ms, odo_ms = run["loop_ms"], run["odometry_ms"]
        stats = run["stats"]
        print(f"{name}: {len(scans)} scans, {run['keyframes']} keyframes, wall {wall:.1f} s")
        for method, error in errors.items():
            print(f"  {method:<15} {headline(kind, error)}")
        print(f"  loop stage: {np.median(loop_ms):.2f} ms median, "
              f"{np.percentile(loop_ms, 95):.1f} ms p95, {loop_ms.mean():.2f} ms mean per scan "
              f"(laser odometry {np.median(odo_ms):.2f} / {np.percentile(odo_ms, 95):.1f} / "
              f"{odo_ms.mean():.2f}); registrations {stats['attempted']}, accepted "
              f"{stats['accepted']}, rejected {stats['failures']}")
        results[name] = {"scans": len(scans), "errors": errors, "stats": stats,
                         "keyframes": run["keyframes"], "wall_s": wall,
                         "loop_ms": {"median": float(np.median(loop_ms)),
                                     "p95": float(np.percentile(loop_ms, 95)),
                                     "mean": float(loop_ms.mean())},
                         "odometry_ms": {"median": float(np.median(odo_ms)),
                                         "p95": float(np.percentile(odo_ms, 95)),
                                         "mean": float(odo_ms.mean())},
                         "config": dataclasses.asdict(loop_config)}
    with open(args.output / "results.json", "w", encoding="utf-8") as out:
        json.dump(results, out, indent=2)


if __name__ == "__main__":
    main()
