"""Readers of a run directory and of a simulation directory: what ``vorslam plot`` and
``vorslam eval`` load, so that plots and the evaluation need no parsing of their own.

* a run (``vorslam run``): ``features.csv``, ``trajectory.tum`` (the run's final answer),
  ``trajectory_online.tum`` (each scan's pose as estimated at that scan, when written),
  ``pose_covariance.csv``, ``associations.csv``, ``local_maps.npz``, ``cells.geojson``;
* a simulation (``vorslam simulate``): ``groundtruth.tum``, ``corners.csv``;
* benchmark files: Kümmerle et al. (2009) relations and reference trajectories.

Malformed files raise :class:`~vorslam.errors.LogFormatError` naming file and line; a
missing required file raises it with line 0 and says what the file is.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.geometry import transform_points
from vorslam.io.logs import iter_lines
from vorslam.io.maps import read_cells_geojson, read_local_maps_npz
from vorslam.io.results import (
    SegmentRow,
    read_csv_columns,
    read_pose_covariance,
    read_segments_csv,
)
from vorslam.io.tum import Trajectory, read_pose_file, read_tum

TRAJECTORY = "trajectory.tum"
"""The run's final answer: every scan's pose after the last solve."""
ONLINE_TRAJECTORY = "trajectory_online.tum"
"""Each scan's pose as estimated at that scan (causal)."""
SESSIONS_TRAJECTORY = "trajectory_sessions.tum"
"""A continued map's (``--map``) every session, this log's last: every scan's pose after
the last solve."""


@dataclass(frozen=True)
class FeatureTable:
    """Features read from ``features.csv`` (or true corners from ``corners.csv``).

    Attributes:
        ids: ``(n,)`` int64 feature ids.
        features_world: ``(n, 3)`` ``(x, y, phi)``, world frame (m, rad).
        kinds: ``n`` strings ``concave`` / ``convex``.
        angles: ``(n,)`` opening angles, rad.
        sigmas: ``(n, 3)`` marginal standard deviations ``sx, sy, sphi`` (NaN if absent).
    """

    ids: np.ndarray
    features_world: np.ndarray
    kinds: list[str]
    angles: np.ndarray
    sigmas: np.ndarray


def _read_csv_rows(path: Path, required: tuple[str, ...]) -> list[tuple[int, dict[str, str]]]:
    try:
        handle = open(path, newline="", encoding="utf-8")  # noqa: SIM115 - closed below
    except OSError as error:
        raise LogFormatError(str(path), 0, f"cannot read: {error.strerror or error}") from error
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise LogFormatError(str(path), 1, "empty file: expected a header line")
        header = [h.strip() for h in header]
        missing = [c for c in required if c not in header]
        if missing:
            raise LogFormatError(str(path), 1, f"header lacks column(s) {', '.join(missing)}")
        rows = []
        for number, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) < len(header):
                raise LogFormatError(str(path), number,
                                     f"expected {len(header)} fields, got {len(row)}")
            rows.append((number, dict(zip(header, (c.strip() for c in row), strict=False))))
    return rows


def _number(path: Path, line: int, row: dict[str, str], column: str,
            default: float | None = None) -> float:
    text = row.get(column, "")
    if text == "" and default is not None:
        return default
    try:
        value = float(text)
    except ValueError:
        raise LogFormatError(str(path), line, f"column {column}: not a number: {text!r}") from None
    if not math.isfinite(value) and default is None:
        raise LogFormatError(str(path), line, f"column {column}: not finite: {text!r}")
    return value


def read_feature_table(path: str | Path) -> FeatureTable:
    """Read ``features.csv`` (``id,x,y,phi,kind,angle,sx,sy,sphi``) or ``corners.csv``
    (``id,x,y,phi,kind,angle``)."""
    path = Path(path)
    rows = _read_csv_rows(path, ("id", "x", "y", "phi"))
    ids, features, kinds, angles, sigmas = [], [], [], [], []
    for line, row in rows:
        try:
            ids.append(int(row["id"]))
        except ValueError:
            raise LogFormatError(str(path), line, f"column id: not an integer: "
                                                  f"{row['id']!r}") from None
        features.append([_number(path, line, row, c) for c in ("x", "y", "phi")])
        kind = row.get("kind", "")
        if kind not in ("concave", "convex", ""):
            raise LogFormatError(str(path), line, f"column kind: expected concave or convex, "
                                                  f"got {kind!r}")
        kinds.append(kind)
        angles.append(_number(path, line, row, "angle", math.nan))
        sigmas.append([_number(path, line, row, c, math.nan) for c in ("sx", "sy", "sphi")])
    if len(set(ids)) != len(ids):
        raise LogFormatError(str(path), 0, "feature ids are not unique")
    return FeatureTable(np.asarray(ids, dtype=np.int64),
                        np.asarray(features, dtype=float).reshape(-1, 3), kinds,
                        np.asarray(angles, dtype=float), np.asarray(sigmas, float).reshape(-1, 3))


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is a file, else a :class:`LogFormatError` saying what is missing."""
    if not path.is_file():
        raise LogFormatError(str(path), 0, f"not found ({what})")
    return path


@dataclass(frozen=True)
class RunMaps:
    """What ``vorslam plot`` draws from a run directory.

    Attributes:
        features: the final features (``features.csv``).
        trajectory: ``(T, 3)`` the run's final robot poses (``trajectory.tum``), world frame.
        local_maps: feature id -> ``(N, 2)`` points in that feature's frame (empty if the
            run has no ``local_maps.npz``).
        cells: feature id -> ``(K, 2)`` cell outline (world frame), or None without
            ``cells.geojson``.
        missing: names of the optional files that were absent.
        segments: the map segments (``segments.csv``), or None without it.
    """

    features: FeatureTable
    trajectory: np.ndarray
    local_maps: dict[int, np.ndarray]
    cells: dict[int, np.ndarray] | None
    missing: tuple[str, ...]
    segments: list[SegmentRow] | None = None

    def local_points_world(self) -> dict[int, np.ndarray]:
        """Feature id -> ``(N, 2)`` its local-map points in the world frame."""
        poses = dict(zip(self.features.ids.tolist(), self.features.features_world, strict=True))
        return {fid: transform_points(poses[fid], points)
                for fid, points in self.local_maps.items() if fid in poses}


def read_run_maps(run_dir: str | Path) -> RunMaps:
    """Read ``features.csv`` and ``trajectory.tum`` (required) and ``local_maps.npz``,
    ``cells.geojson``, ``segments.csv`` (optional) from a run directory."""
    run = Path(run_dir)
    if not run.is_dir():
        raise LogFormatError(str(run), 0, "run directory not found")
    for name in ("features.csv", TRAJECTORY):
        require_file(run / name, "is this a 'vorslam run' output directory?")
    features = read_feature_table(run / "features.csv")
    trajectory = read_tum(run / TRAJECTORY).poses
    missing = []
    local_maps: dict[int, np.ndarray] = {}
    if (run / "local_maps.npz").is_file():
        local_maps = read_local_maps_npz(run / "local_maps.npz")
    else:
        missing.append("local_maps.npz")
    cells = None
    if (run / "cells.geojson").is_file():
        cells = read_cells_geojson(run / "cells.geojson")
    else:
        missing.append("cells.geojson")
    segments = None
    if (run / "segments.csv").is_file():
        segments = read_segments_csv(run / "segments.csv")
    return RunMaps(features, trajectory, local_maps, cells, tuple(missing), segments)


@dataclass(frozen=True)
class SimTruth:
    """Ground truth of a simulation directory.

    Attributes:
        poses: ``(T, 3)`` true robot poses (``groundtruth.tum``), world frame.
        corners: the true corners (``corners.csv``), or None without that file.
        trajectory: the poses with their timestamps.
    """

    poses: np.ndarray
    corners: FeatureTable | None
    trajectory: Trajectory | None = None


def read_sim_truth(sim_dir: str | Path) -> SimTruth:
    """Read ``groundtruth.tum`` (required) and ``corners.csv`` (optional) of ``vorslam
    simulate``'s output directory."""
    sim = Path(sim_dir)
    truth = read_tum(require_file(sim / "groundtruth.tum",
                              "is this a 'vorslam simulate' output directory?"))
    corners = read_feature_table(sim / "corners.csv") if (sim / "corners.csv").is_file() else None
    return SimTruth(truth.poses, corners, truth)


# ----------------------------------------------------------------------------------------
# what vorslam eval loads


@dataclass(frozen=True)
class RunEstimate:
    """One of a run's trajectories and what the evaluation reads beside it.

    Attributes:
        trajectory: the trajectory file read (``trajectory.tum``, the run's final answer,
            or ``trajectory_online.tum``, each scan's pose as estimated at that scan).
        covariances: ``(N, 3, 3)`` robot-pose covariances per scan (m², m·rad, rad²) from
            ``pose_covariance.csv``, one per scan of the log like the trajectory's rows, or
            None.
        associations: the columns of ``associations.csv`` (name -> ``(M,)`` text), or None.
    """

    trajectory: Trajectory
    covariances: np.ndarray | None
    associations: dict[str, np.ndarray] | None


def read_run_estimate(run_dir: str | Path, trajectory: str = TRAJECTORY,
                      extras: bool = True) -> RunEstimate:
    """Read a run directory for ``vorslam eval``: the ``trajectory`` file (required;
    default ``trajectory.tum``) and, with ``extras``, ``pose_covariance.csv`` and
    ``associations.csv`` (each when present)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise LogFormatError(str(run), 0, "not a run directory")
    estimate = read_tum(require_file(run / trajectory, "the run's trajectory"))
    covariances = None
    if extras and (run / "pose_covariance.csv").is_file():
        _, covariances = read_pose_covariance(run / "pose_covariance.csv")
    associations = None
    if extras and (run / "associations.csv").is_file():
        associations = read_csv_columns(run / "associations.csv")
    return RunEstimate(estimate, covariances, associations)


def read_relations(path: str | Path) -> np.ndarray:
    """A Kümmerle et al. (2009) relations file ``t1 t2 dx dy dz droll dpitch dyaw`` per line:
    ``(K, 5)`` rows ``t1, t2, dx, dy, dyaw`` (s, s, m, m, rad; dz, droll, dpitch dropped)."""
    path = Path(path)
    rows = []
    for number, line in iter_lines(path):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        tokens = text.split()
        if len(tokens) != 8:
            raise LogFormatError(str(path), number, f"expected 8 numbers (t1 t2 dx dy dz "
                                                    f"droll dpitch dyaw), got {len(tokens)}")
        try:
            values = [float(t) for t in tokens]
        except ValueError as error:
            raise LogFormatError(str(path), number, f"not a number: {error}") from error
        if not np.all(np.isfinite(values)):
            raise LogFormatError(str(path), number, "non-finite value")
        rows.append([values[0], values[1], values[2], values[3], values[7]])
    return np.asarray(rows, dtype=float).reshape(-1, 5)


def read_reference(path: str | Path) -> Trajectory:
    """A reference trajectory, TUM (8 columns) or ``t x y theta`` (4 columns), told apart by
    its first data line."""
    columns = 8
    for _, line in iter_lines(Path(path)):
        tokens = line.split()
        if tokens and not tokens[0].startswith("#"):
            columns = len(tokens)
            break
    return read_pose_file(path) if columns == 4 else read_tum(path)
