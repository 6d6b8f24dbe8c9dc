"""Trajectory files: TUM ``timestamp x y z qx qy qz qw`` (the format ``evo`` reads) and the
planar ``t x y theta`` pose files (e.g. ``intel-910scans-gmapping-poses.txt``).

Poses are planar ``(x, y, theta)`` in metres and radians; in TUM files ``z = 0`` and the
orientation is the quaternion of a rotation by ``theta`` about z. Numbers are written in
their shortest exact form (reading a written file gives back the same floats; the heading
goes through a quaternion, so it comes back within 1e-15 rad). A timestamp given as text
is written verbatim, so a log's ``ipc_timestamp`` keeps every digit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.geometry import quaternion_to_yaw, wrap_angle, yaw_to_quaternion
from vorslam.io.logs import iter_lines, parse_floats

QUATERNION_NORM_TOLERANCE = 1e-3
"""How far from 1 a TUM quaternion's norm may be (files written with 4 decimals are within
2e-4); anything further is not a rotation but a damaged file."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timestamped planar poses read from a file.

    Attributes:
        stamps: the timestamps as written in the file, one per pose.
        timestamps: ``(N,)`` the timestamps as floats, s.
        poses: ``(N, 3)`` poses ``(x, y, theta)`` in the file's world frame (m, rad),
            theta wrapped to ``(-pi, pi]``.
    """

    stamps: tuple[str, ...]
    timestamps: np.ndarray
    poses: np.ndarray

    def __len__(self) -> int:
        return len(self.stamps)


def _number_text(value: float) -> str:
    """Shortest text that reads back as exactly ``value``, without a trailing ``.0``."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def _stamp_text(stamp: str | float, row: int) -> str:
    if isinstance(stamp, str):
        if not stamp or len(stamp.split()) != 1:
            raise ValueError(f"timestamp of row {row} must be one token, got {stamp!r}")
        return stamp
    value = float(stamp)
    if not np.isfinite(value):
        raise ValueError(f"timestamp of row {row} is not finite: {stamp!r}")
    return _number_text(value)


def write_tum(path: str | Path, stamps: Sequence[str | float], poses: np.ndarray,
              header: str | None = None) -> None:
    """Write planar poses as a TUM trajectory ``timestamp x y z qx qy qz qw`` (z = 0).

    Args:
        path: the file to write.
        stamps: one timestamp per pose (s); text is written verbatim (keep the log's digits).
        poses: ``(N, 3)`` poses ``(x, y, theta)``, m and rad.
        header: optional comment written first as ``# header`` lines (``evo`` skips them).

    Raises:
        ValueError: the lengths differ, a pose is not finite or a stamp is not one token.
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} timestamps for {len(poses)} poses")
    if not np.isfinite(poses).all():
        raise ValueError("poses must be finite")
    quaternions = yaw_to_quaternion(poses[:, 2])
    with open(path, "w", encoding="ascii") as out:
        for line in (header.splitlines() if header else []):
            out.write(f"# {line}\n")
        for row, (stamp, pose, q) in enumerate(zip(stamps, poses, quaternions, strict=True)):
            fields = [_stamp_text(stamp, row), _number_text(pose[0]), _number_text(pose[1]), "0",
                      *(_number_text(v) for v in q)]
            out.write(" ".join(fields) + "\n")


def _read_columns(path: str | Path, columns: int, layout: str) -> tuple[list[str], np.ndarray]:
    """The first column (verbatim) and all columns as floats ``(N, columns)`` of a table file;
    ``#`` comments and empty lines are skipped; anything else malformed raises."""
    path = Path(path)
    stamps: list[str] = []
    rows: list[np.ndarray] = []
    for number, text in iter_lines(path):
        tokens = text.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) != columns:
            raise LogFormatError(str(path), number,
                                 f"expected {columns} columns ({layout}), found {len(tokens)}")
        try:
            rows.append(parse_floats(tokens, 0, columns, "column"))
        except ValueError as problem:
            raise LogFormatError(str(path), number, str(problem)) from None
        stamps.append(tokens[0])
    values = np.array(rows, dtype=float).reshape(-1, columns)
    return stamps, values


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory ``timestamp x y z qx qy qz qw`` as planar poses.

    The heading is the yaw of the quaternion; z, roll and pitch are dropped.

    Raises:
        LogFormatError: ``path:line`` of a line without 8 finite numbers or whose
            quaternion is not of unit norm (within :data:`QUATERNION_NORM_TOLERANCE`).
    """
    stamps, values = _read_columns(path, 8, "timestamp x y z qx qy qz qw")
    norms = np.linalg.norm(values[:, 4:8], axis=1)
    if len(norms) and not (norms > 1e-9).all():
        bad = int(np.argmin(norms > 1e-9))
        raise LogFormatError(str(path), _data_line(path, bad),
                             "the quaternion is zero (no orientation)")
    off = np.abs(norms - 1.0) > QUATERNION_NORM_TOLERANCE
    if off.any():
        bad = int(np.argmax(off))
        raise LogFormatError(str(path), _data_line(path, bad),
                             f"the quaternion qx qy qz qw has norm {norms[bad]:.6g}, not 1: "
                             "not a rotation (a damaged or hand-edited trajectory?)")
    quaternions = values[:, 4:8] / norms[:, None] if len(norms) else values[:, 4:8]
    poses = np.column_stack((values[:, 1], values[:, 2], quaternion_to_yaw(quaternions)))
    return Trajectory(stamps=tuple(stamps), timestamps=values[:, 0].copy(),
                      poses=poses.reshape(-1, 3))


def read_pose_file(path: str | Path) -> Trajectory:
    """Read a planar pose file ``t x y theta`` (s, m, m, rad), one pose per line.

    Raises:
        LogFormatError: ``path:line`` of a line without 4 finite numbers.
    """
    stamps, values = _read_columns(path, 4, "t x y theta")
    poses = values[:, 1:4].copy()
    poses[:, 2] = wrap_angle(poses[:, 2])
    return Trajectory(stamps=tuple(stamps), timestamps=values[:, 0].copy(), poses=poses)


def _data_line(path: str | Path, row: int) -> int:
    """The 1-based line number of the ``row``-th data line (0-based) of a table file."""
    seen = -1
    for number, text in iter_lines(Path(path)):
        tokens = text.split()
        if tokens and not tokens[0].startswith("#"):
            seen += 1
            if seen == row:
                return number
    return 0
