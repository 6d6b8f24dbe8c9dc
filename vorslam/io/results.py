"""The result files of a run (docs/method.md section 5): written as they are produced, so an
interrupted run keeps everything it finished, and read back for evaluation and plots."""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.geometry import yaw_to_quaternion

ASSOCIATION_COLUMNS = ("step", "timestamp", "obs", "x", "y", "phi", "nn", "chosen", "vs", "vb",
                       "decision")
# Columns after the eleven of the contract (docs/method.md section 5 allows further columns).
ASSOCIATION_EXTRA = ("kind", "angle", "d2", "check", "icp_outlier", "icp_shift", "icp_d2",
                     "refined", "rx", "ry", "rphi", "reason")
POSE_COVARIANCE_COLUMNS = ("timestamp", "cxx", "cxy", "cxth", "cyy", "cyth", "cthth")
FEATURE_COLUMNS = ("id", "x", "y", "phi", "kind", "angle", "sx", "sy", "sphi")


def number(value: float) -> str:
    """A float as the shortest text that reads back exactly; NaN as an empty field."""
    value = float(value)
    if math.isnan(value):
        return ""
    text = repr(value)
    return text[:-2] if text.endswith(".0") else text


def default_file_mode() -> int:
    """The mode ``open()`` gives a new file: 0666 less the process's umask (``mkstemp``
    files are 0600 whatever the umask, so atomic writes set this mode themselves)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write a whole text file atomically (a temporary file renamed over the target),
    with the mode a plain ``open()`` would give it (the user's umask)."""
    path = Path(path)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(handle, default_file_mode())
        with os.fdopen(handle, "w", encoding="utf-8") as out:
            out.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically (NaN and infinities as null)."""
    atomic_write_text(path, json.dumps(_json_safe(data), indent=2, sort_keys=False) + "\n")


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.bool_):
        return bool(value)
    return value


class StepFiles:
    """The per-scan files of a run, appended step by step and flushed regularly.

    ``trajectory_online.tum`` (each scan's pose as estimated at that scan: ``timestamp x y
    z qx qy qz qw``, timestamp verbatim from the log), ``pose_covariance.csv`` and
    ``associations.csv``; the run's final ``trajectory.tum`` is written at the end.
    """

    def __init__(self, out_dir: str | Path, append: bool = False, flush_every: int = 50) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        mode = "a" if append else "w"
        self._trajectory = open(self.dir / "trajectory_online.tum", mode, encoding="utf-8")  # noqa: SIM115
        self._covariance = open(self.dir / "pose_covariance.csv", mode, encoding="utf-8",  # noqa: SIM115
                                newline="")
        self._associations = open(self.dir / "associations.csv", mode, encoding="utf-8",  # noqa: SIM115
                                  newline="")
        self._cov_csv = csv.writer(self._covariance, lineterminator="\n")
        self._assoc_csv = csv.writer(self._associations, lineterminator="\n")
        if not append:
            self._cov_csv.writerow(POSE_COVARIANCE_COLUMNS)
            self._assoc_csv.writerow(ASSOCIATION_COLUMNS + ASSOCIATION_EXTRA)
        self._flush_every = max(int(flush_every), 1)
        self._since_flush = 0

    def write(self, record: Any) -> None:
        """Append one :class:`vorslam.pipeline.StepRecord`."""
        x, y, th = (float(v) for v in record.pose)
        qx, qy, qz, qw = yaw_to_quaternion(th)
        self._trajectory.write(
            f"{record.stamp} {number(x)} {number(y)} 0 {number(qx)} {number(qy)} "
            f"{number(qz)} {number(qw)}\n")
        self._cov_csv.writerow(pose_covariance_row(record.stamp, record.pose_covariance))
        for row in record.associations:
            extra = row.extra
            self._assoc_csv.writerow([
                record.index, record.stamp, row.obs, number(row.z[0]), number(row.z[1]),
                number(row.z[2]), row.nn, row.chosen, number(row.vs), number(row.vb),
                row.decision, row.kind, number(row.angle), number(row.d2), row.check,
                number(extra.get("icp_outlier", float("nan"))),
                number(extra.get("icp_shift", float("nan"))),
                number(extra.get("icp_d2", float("nan"))),
                "" if "refined" not in extra else int(bool(extra["refined"])),
                *(number(v) for v in extra.get("refined_z", (np.nan,) * 3)),
                row.reason,
            ])
        self._since_flush += 1
        if self._since_flush >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        """Push what was written to the operating system."""
        for handle in (self._trajectory, self._covariance, self._associations):
            handle.flush()
        self._since_flush = 0

    def close(self) -> None:
        """Flush and close the files."""
        for handle in (self._trajectory, self._covariance, self._associations):
            handle.close()


def pose_covariance_row(stamp: str, c: np.ndarray) -> list[str]:
    """One ``pose_covariance.csv`` row: the stamp and the upper triangle of ``c`` ``(3, 3)``."""
    return [stamp] + [number(v) for v in (c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2],
                                          c[2, 2])]


def write_pose_covariance_csv(path: str | Path, stamps: list[str],
                              covariances: np.ndarray) -> None:
    """``pose_covariance.csv`` for poses with timestamp texts ``stamps`` ``(K,)`` and
    world-frame covariances ``(K, 3, 3)``, written atomically."""
    import io

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(POSE_COVARIANCE_COLUMNS)
    for stamp, c in zip(stamps, covariances, strict=True):
        writer.writerow(pose_covariance_row(stamp, c))
    atomic_write_text(path, buffer.getvalue())


def mark_retracted(path: str | Path, pairs: Iterable[tuple[int, int]], at_step: int) -> int:
    """Mark the ``associations.csv`` rows of ``pairs`` ``(step, feature id)``, rewriting the
    file atomically; returns how many rows changed. A matched row becomes ``retracted``
    (reason ``retracted_at:STEP``); a ``new`` row stays ``new`` — the feature it made still
    exists, only its first observation's factor went — with reason
    ``first_observation_retracted_at:STEP`` (marked ``retracted`` it would hide which
    observation made the feature, and an evaluation would count every later match to it as
    wrong)."""
    import io

    wanted = {(int(a), int(b)) for a, b in pairs}
    if not wanted:
        return 0
    with open(path, encoding="utf-8", newline="") as handle:
        rows = list(csv.reader(handle))
    header = rows[0]
    step, chosen = header.index("step"), header.index("chosen")
    decision, reason = header.index("decision"), header.index("reason")
    changed = 0
    for row in rows[1:]:
        if row[decision] in ("matched", "new") and (int(row[step]), int(row[chosen])) in wanted:
            if row[decision] == "new":
                row[reason] = f"first_observation_retracted_at:{at_step}"
            else:
                row[decision] = "retracted"
                row[reason] = f"retracted_at:{at_step}"
            changed += 1
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    atomic_write_text(path, buffer.getvalue())
    return changed


def mark_fused(path: str | Path, fused: dict[int, int]) -> int:
    """Mark the ``associations.csv`` rows of every fused feature ``dup -> survivor``
    (decisions unchanged: the observations were made and used), rewriting the file
    atomically: ``fused_into:SURVIVOR`` is added to their reason (after a ``;`` when it
    has one). Returns how many rows changed."""
    import io

    if not fused:
        return 0
    with open(path, encoding="utf-8", newline="") as handle:
        rows = list(csv.reader(handle))
    header = rows[0]
    chosen, reason = header.index("chosen"), header.index("reason")
    changed = 0
    for row in rows[1:]:
        try:
            fid = int(row[chosen])
        except ValueError:
            continue
        if fid in fused:
            note = f"fused_into:{fused[fid]}"
            row[reason] = f"{row[reason]};{note}" if row[reason] else note
            changed += 1
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    atomic_write_text(path, buffer.getvalue())
    return changed


def write_features_csv(path: str | Path, table: dict[str, np.ndarray]) -> None:
    """``features.csv``: ``id,x,y,phi,kind,angle,sx,sy,sphi`` (world frame, marginal stds)."""
    lines = [",".join(FEATURE_COLUMNS)]
    for k, fid in enumerate(table["ids"]):
        x, y, phi = table["features"][k]
        sx, sy, sphi = table["std"][k]
        lines.append(",".join([str(int(fid)), number(x), number(y), number(phi),
                               str(table["kind"][k]), number(table["angle"][k]),
                               number(sx), number(sy), number(sphi)]))
    atomic_write_text(path, "\n".join(lines) + "\n")


SEGMENT_COLUMNS = ("segment", "first_scan", "last_scan", "ended", "joined_by", "joined_at",
                   "joined_to", "fixes", "component")
"""``segments.csv``'s columns (:meth:`vorslam.recovery.SegmentTracker.rows`)."""


def write_segments_csv(path: str | Path, rows: list[dict]) -> None:
    """``segments.csv``: per map segment its first and last scan (log indices), how it
    ended (a tracking-loss reason, ``end_of_session`` or ``end_of_log``), how, at which scan
    and to which earlier segment it was first joined (``relocalised``, ``loop``, ``map``,
    ``fixes``, ``odometry``; ``not_joined``, -1, -1), its fix factors and ``component``: the
    smallest segment it is tied to at the end."""
    lines = [",".join(SEGMENT_COLUMNS)]
    for row in rows:
        lines.append(",".join(str(row[k]) for k in (
            "id", "first_scan", "last_scan", "ended", "joined_by", "joined_at", "joined_to",
            "fixes", "component")))
    atomic_write_text(path, "\n".join(lines) + "\n")

# ---------------------------------------------------------------------- readers
@dataclass(frozen=True)
class SegmentRow:
    """One row of ``segments.csv`` (scan indices are log indices; -1: none)."""

    segment: int
    first_scan: int
    last_scan: int
    ended: str
    joined_by: str
    joined_at: int


def read_segments_csv(path: str | Path) -> list[SegmentRow]:
    """``segments.csv`` as rows; a malformed row is a :class:`LogFormatError` naming the
    file and line."""
    cols = read_csv_columns(path)
    missing = [c for c in ("segment", "first_scan", "last_scan", "ended", "joined_by",
                           "joined_at") if c not in cols]
    if missing:
        raise LogFormatError(str(path), 1, f"missing column(s) {', '.join(missing)}")
    rows = []
    for k in range(len(cols["segment"])):
        try:
            rows.append(SegmentRow(int(cols["segment"][k]), int(cols["first_scan"][k]),
                                   int(cols["last_scan"][k]), str(cols["ended"][k]),
                                   str(cols["joined_by"][k]), int(cols["joined_at"][k])))
        except ValueError as exc:
            raise LogFormatError(str(path), k + 2, f"not a segment row ({exc})") from None
    return rows


def read_csv_columns(path: str | Path) -> dict[str, np.ndarray]:
    """A CSV file with a header as ``{column: (N,) array of str}``."""
    with open(path, encoding="utf-8", newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, [])
        rows = list(reader)
    columns = {name: np.array([r[k] if k < len(r) else "" for r in rows], dtype=object)
               for k, name in enumerate(header)}
    return columns


def floats(column: Iterable[str]) -> np.ndarray:
    """Parse a CSV column as floats, empty fields as NaN."""
    return np.array([float(v) if v not in ("", None) else np.nan for v in column], dtype=float)


def ints(column: Iterable[str]) -> np.ndarray:
    """Parse a CSV column as ints."""
    return np.array([int(v) for v in column], dtype=int)


def read_pose_covariance(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``pose_covariance.csv`` as stamps and ``(N, 3, 3)`` covariances."""
    cols = read_csv_columns(path)
    n = len(cols.get("timestamp", []))
    cov = np.zeros((n, 3, 3))
    names = {(0, 0): "cxx", (0, 1): "cxy", (0, 2): "cxth", (1, 1): "cyy", (1, 2): "cyth",
             (2, 2): "cthth"}
    for (i, j), name in names.items():
        values = floats(cols[name])
        cov[:, i, j] = values
        cov[:, j, i] = values
    return [str(s) for s in cols.get("timestamp", [])], cov
