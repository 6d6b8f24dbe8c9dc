"""Laser odometry alone on the Intel Research Lab log, scored with the Kümmerle relations.

Runs :class:`vorslam.odometry.LaserOdometry` over every scan of
``../shared/data/intel/intel-910scans-odom.clf`` (wheel-odometry increments as the initial
guesses), writes the trajectory as TUM (``timestamp x y z qx qy qz qw``, the log's
timestamps verbatim) and prints the Kümmerle et al. (2009) relative error against
``intel.relations`` for the relations whose two timestamps match scans within 1 ms:
consecutive-scan relations and longer ones apart (mean ± std, translational m and
rotational deg), with raw odometry and GMapping's poses on the same relations for
comparison.

    python examples/laser_odometry_real.py -o intel_laser_odometry.tum
    python examples/laser_odometry_real.py --set multistart_cost=0.4
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import tomllib
from pathlib import Path

import numpy as np

from vorslam.geometry import relative, wrap_angle
from vorslam.io.logs import open_log
from vorslam.io.tum import write_tum
from vorslam.odometry import LaserOdometry, LaserOdometryConfig

DATA = Path(os.environ.get("VORSLAM_SHARED_DATA",
                          Path(__file__).resolve().parents[1].parent / "shared" / "data")) / "intel"
MATCH_TOLERANCE = 1e-3  # s


def run_laser_odometry(scans: list, config: LaserOdometryConfig) -> dict:
    """Laser odometry over ``scans``; returns poses ``(N, 3)``, per-step ms and counts."""
    odometry = LaserOdometry(config)
    poses, times, previous = [], [], None
    for scan in scans:
        increment = None
        if previous is not None and scan.odometry is not None and previous.odometry is not None:
            increment = relative(previous.odometry, scan.odometry)
        start = time.perf_counter()
        result = odometry.step(scan.points_robot(), increment, scan.laser_pose[:2])
        times.append(time.perf_counter() - start)
        poses.append(result.pose)
        previous = scan
    return {"poses": np.array(poses), "ms": 1e3 * np.array(times),
            "multistart": odometry.multistart_steps, "failed": odometry.failed_steps}


def read_relations(path: Path) -> np.ndarray:
    """Kümmerle relations ``(R, 8)``: ``t1 t2 dx dy dz droll dpitch dyaw``."""
    return np.loadtxt(path, ndmin=2)


def relation_errors(stamps: np.ndarray, poses: np.ndarray, relations: np.ndarray
                    ) -> dict[str, np.ndarray]:
    """Per relation whose both ends match a scan within 1 ms: translational (m) and
    rotational (deg) error of ``inv(true) · estimated``, and whether it is consecutive."""
    order = np.argsort(stamps)
    sorted_stamps = stamps[order]

    def nearest(t: float) -> int:
        i = int(np.clip(np.searchsorted(sorted_stamps, t), 1, len(sorted_stamps) - 1))
        j = i - 1 if abs(sorted_stamps[i - 1] - t) <= abs(sorted_stamps[i] - t) else i
        return int(order[j]) if abs(sorted_stamps[j] - t) <= MATCH_TOLERANCE else -1

    trans, rot, consecutive = [], [], []
    for t1, t2, dx, dy, _dz, _roll, _pitch, dyaw in relations:
        a, b = nearest(t1), nearest(t2)
        if a < 0 or b < 0:
            continue
        error = relative(np.array([dx, dy, dyaw]), relative(poses[a], poses[b]))
        trans.append(float(np.hypot(error[0], error[1])))
        rot.append(float(np.degrees(abs(wrap_angle(error[2])))))
        consecutive.append(abs(a - b) == 1)
    return {"trans": np.array(trans), "rot": np.array(rot),
            "consecutive": np.array(consecutive, dtype=bool)}


def summary(errors: dict[str, np.ndarray], label: str) -> str:
    """One line per subset: mean ± std of the translational and rotational errors."""
    lines = []
    for name, keep in (("consecutive", errors["consecutive"]),
                       ("longer", ~errors["consecutive"]),
                       ("all", np.ones_like(errors["consecutive"]))):
        t, r = errors["trans"][keep], errors["rot"][keep]
        if len(t) == 0:
            continue
        lines.append(f"  {label:<16} {name:<12} n={len(t):3d}  {t.mean():.4f} ± {t.std():.4f} m"
                     f"  {r.mean():.3f} ± {r.std():.3f} deg")
    return "\n".join(lines)


def parse_sets(sets: list[str]) -> dict:
    """``key=value`` overrides of :class:`LaserOdometryConfig` (values in TOML syntax)."""
    overrides = {}
    for item in sets:
        key, _, text = item.partition("=")
        overrides[key.strip()] = tomllib.loads(f"v = {text.strip()}")["v"]
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=DATA / "intel-910scans-odom.clf")
    parser.add_argument("--relations", type=Path, default=DATA / "intel.relations")
    parser.add_argument("--gmapping", type=Path, default=DATA / "intel-910scans-gmapping-poses.txt")
    parser.add_argument("-o", "--output", type=Path, default=Path("intel_laser_odometry.tum"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a LaserOdometryConfig field (TOML value)")
    args = parser.parse_args()

    config = dataclasses.replace(LaserOdometryConfig(), **parse_sets(args.set))
    scans = list(open_log(args.log))
    run = run_laser_odometry(scans, config)
    stamps = [scan.stamp for scan in scans]
    write_tum(args.output, stamps, run["poses"],
              header=f"laser odometry of {args.log.name} (examples/laser_odometry_real.py)")

    times = np.array([scan.timestamp for scan in scans])
    relations = read_relations(args.relations)
    print(f"{args.log}: {len(scans)} scans; laser odometry {np.median(run['ms']):.2f} ms median, "
          f"{np.percentile(run['ms'], 95):.2f} ms p95 per scan; multi-start in "
          f"{run['multistart']} scans ({100 * run['multistart'] / len(scans):.0f} %), "
          f"every start failed in {run['failed']}; trajectory -> {args.output}")
    print(f"Kümmerle relations ({args.relations.name}) with both ends within "
          f"{MATCH_TOLERANCE * 1e3:.0f} ms of a scan:")
    print(summary(relation_errors(times, run["poses"], relations), "laser odometry"))
    odometry = np.array([scan.odometry for scan in scans])
    print(summary(relation_errors(times, odometry, relations), "raw odometry"))
    if args.gmapping.exists():
        reference = np.loadtxt(args.gmapping, ndmin=2)
        print(summary(relation_errors(reference[:, 0], reference[:, 1:4], relations),
                      "GMapping poses"))


if __name__ == "__main__":
    main()
