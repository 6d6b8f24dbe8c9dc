"""One CARMEN log mapped in two sessions against the same log mapped in one run.

The log is split before its ``--split``-th scan (default: half way) as two sessions of one
robot record it (:func:`vorslam.io.carmen_writer.split_carmen_log`); the first part is
mapped with ``--save``, the second continues that map (``run_log(..., map_state=...)``,
the CLI's ``--map``), and the whole log is mapped once more in one run. Printed, against
a Kümmerle et al. (2009) relations file: the relations error of the one run's
``trajectory.tum``, of the continued map's ``trajectory_sessions.tum`` (both sessions from
the final solve) and, for comparison, of the two sessions' own ``trajectory.tum`` files put
together (the first session's poses as it wrote them); then how far the merged map's
features lie from the one run's nearest (median, share within 5 cm).

    OPENBLAS_NUM_THREADS=1 python examples/two_sessions.py \
        $DATA/intel/intel-910scans-odom.clf --relations $DATA/intel/intel.relations \
        --out /tmp/sessions
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from vorslam.config import Config
from vorslam.evaluate.run import evaluate_relations
from vorslam.io.carmen_writer import split_carmen_log
from vorslam.io.results import read_csv_columns
from vorslam.io.runs import read_relations
from vorslam.io.tum import read_tum
from vorslam.runner import run_log


def relations_row(label: str, stamps: list[str], poses: np.ndarray,
                  relations: np.ndarray) -> str:
    """One table row: the relations error of ``poses`` ``(K, 3)`` (world frame) at
    ``stamps``, translational m and rotational degrees, mean ± std."""
    error = evaluate_relations(np.array([float(s) for s in stamps]), poses, relations)
    t, r = error.translational, np.rad2deg(error.rotational)
    return (f"| {label} | {error.used} | {t.mean():.4f} ± {t.std():.4f} | "
            f"{r.mean():.3f} ± {r.std():.3f} |")


def feature_xy(run_dir: Path) -> np.ndarray:
    """The run's final features ``(n, 2)`` (world frame, m)."""
    table = read_csv_columns(run_dir / "features.csv")
    return np.column_stack((np.asarray(table["x"], dtype=float),
                            np.asarray(table["y"], dtype=float)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("log", type=Path, help="a CARMEN log (.gz read as gzip)")
    parser.add_argument("--relations", type=Path, required=True,
                        help="the log's relations file")
    parser.add_argument("--split", type=int, default=None,
                        help="the first scan of the second session (default: half way)")
    parser.add_argument("--out", type=Path, required=True, help="a working folder")
    args = parser.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    suffix = ".clf.gz" if args.log.suffix == ".gz" else ".clf"
    first_log, second_log = out / f"first{suffix}", out / f"second{suffix}"
    split = args.split
    if split is None:
        total = sum(split_carmen_log(args.log, 10**9, first_log, second_log))
        split = total // 2
    scans = split_carmen_log(args.log, split, first_log, second_log)
    print(f"{args.log}: sessions of {scans[0]} and {scans[1]} scans")
    config = Config()
    run_log(args.log, out / "one_run", config, handle_sigterm=False)
    state = out / "first.npz"
    run_log(first_log, out / "first", config, save=state, handle_sigterm=False)
    second = run_log(second_log, out / "second", config, map_state=state,
                     handle_sigterm=False)
    relations = read_relations(args.relations)
    one = read_tum(out / "one_run" / "trajectory.tum")
    both = read_tum(out / "second" / "trajectory_sessions.tum")
    own = [read_tum(out / name / "trajectory.tum") for name in ("first", "second")]
    print("| trajectory | relations | translational m | rotational ° |")
    print("|---|---|---|---|")
    print(relations_row("one run, trajectory.tum", one.stamps, one.poses, relations))
    print(relations_row("two sessions, trajectory_sessions.tum", both.stamps, both.poses,
                        relations))
    print(relations_row("two sessions, their own trajectory.tum put together",
                        own[0].stamps + own[1].stamps,
                        np.concatenate((own[0].poses, own[1].poses)), relations))
    segments = (out / "second" / "segments.csv").read_text().splitlines()[1:]
    print("segments (second session):", "; ".join(segments))
    reference = cKDTree(feature_xy(out / "one_run"))
    for label, run_dir in (("merged map", out / "second"), ("first session", out / "first")):
        distance, _ = reference.query(feature_xy(run_dir))
        print(f"{label}: {len(distance)} features, median {np.median(distance):.3f} m from "
              f"the one run's nearest, {np.mean(distance < 0.05):.0%} within 5 cm")
    print(f"second session: {second.summary['scans']} scans, "
          f"{second.summary['segments']['joined']} segment(s) joined")


if __name__ == "__main__":
    main()
