"""Writing CARMEN logs: ``ROBOTLASER1`` scans (with their own start angle, field of view,
resolution and maximum range, which ``FLASER`` cannot express for a 240° laser), ``ODOM``,
``PARAM`` and comment lines. Numbers are written in their shortest exact form, so reading
a written log gives back exactly the numbers that were written."""

from __future__ import annotations

import gzip
import io
from pathlib import Path
from types import TracebackType

import numpy as np

from vorslam.geometry import compose
from vorslam.scan import Scan

HOSTNAME = "vorslam"


def _num(value: float) -> str:
    """Shortest text that reads back as exactly ``value`` (``repr`` of a float, no ``.0`` noise)."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


class CarmenWriter:
    """Streams messages to a CARMEN log (``.gz`` names are gzip-compressed)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.suffix == ".gz":
            self._file: io.TextIOBase = gzip.open(self.path, "wt", encoding="ascii")
        else:
            self._file = open(self.path, "w", encoding="ascii")  # noqa: SIM115 - closed in close()

    def __enter__(self) -> CarmenWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Flush and close the file."""
        self._file.close()

    def comment(self, text: str) -> None:
        """Write ``# text`` (one comment line per line of ``text``)."""
        for line in text.splitlines() or [""]:
            self._file.write(f"# {line}\n")

    def param(self, name: str, value: str | float, timestamp: float = 0.0) -> None:
        """Write ``PARAM name value ipc_ts host logger_ts``."""
        value_text = value if isinstance(value, str) else _num(value)
        ts = _num(timestamp)
        self._file.write(f"PARAM {name} {value_text} {ts} {HOSTNAME} {ts}\n")

    def odom(self, pose: np.ndarray, timestamp: float, tv: float = 0.0, rv: float = 0.0) -> None:
        """Write ``ODOM x y theta tv rv accel ipc_ts host logger_ts`` (odometry-frame pose)."""
        ts = _num(timestamp)
        x, y, th = (_num(v) for v in pose)
        self._file.write(f"ODOM {x} {y} {th} {_num(tv)} {_num(rv)} 0 {ts} {HOSTNAME} {ts}\n")

    def robotlaser1(self, scan: Scan, no_return: float = 0.0) -> None:
        """Write one scan as ``ROBOTLASER1``; invalid beams are written as ``no_return``.

        The scan's beam angles must be evenly spaced. The robot pose is ``scan.odometry``
        (zero when absent) and the laser pose written is ``robot ⊕ scan.laser_pose``.
        """
        angles = np.asarray(scan.angles, dtype=float)
        n = len(angles)
        resolution = float(angles[1] - angles[0]) if n > 1 else 0.0
        fov = resolution * (n - 1)
        ranges = np.where(scan.valid, scan.ranges, no_return)
        robot = np.zeros(3) if scan.odometry is None else np.asarray(scan.odometry, dtype=float)
        laser = compose(robot, scan.laser_pose)
        ts = scan.stamp if scan.stamp else _num(scan.timestamp)
        fields = [
            "ROBOTLASER1", "0", _num(angles[0]) if n else "0", _num(fov), _num(resolution),
            _num(scan.max_range), "0.01", "0", str(n),
            *(_num(r) for r in ranges),
            "0",
            *(_num(v) for v in laser), *(_num(v) for v in robot),
            "0", "0", "0", "0", "0",
            ts, HOSTNAME, ts,
        ]
        self._file.write(" ".join(fields) + "\n")


def split_carmen_log(path: str | Path, scans: int, first_out: str | Path,
                     second_out: str | Path, laser: str = "front") -> tuple[int, int]:
    """Split the CARMEN log ``path`` (``.gz`` read and written as gzip) before its
    ``scans``-th laser scan (``FLASER`` / ``ROBOTLASER1`` / ``RAWLASER1``; ``laser="rear"``
    counts the rear ones) into two logs, as two sessions of one robot record them: the
    header (comments and ``PARAM`` lines before the first scan) and the messages between the
    two parts' scans go to both, every other line to the part of the scan it follows;
    odometry stays in the log's frame. Returns the scans in each part."""
    from vorslam.io.carmen import FRONT_MESSAGES, REAR_MESSAGES

    if laser not in ("front", "rear"):
        raise ValueError(f"laser must be 'front' or 'rear', not {laser!r}")
    messages = FRONT_MESSAGES if laser == "front" else REAR_MESSAGES
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    counts = [0, 0]
    with opener(path, "rt", encoding="ascii", errors="surrogateescape") as source, \
            _open_text(first_out) as first, _open_text(second_out) as second:
        seen = 0
        for line in source:
            keyword = line.split(maxsplit=1)[0] if line.strip() else ""
            if keyword in messages:
                seen += 1
                counts[seen > scans] += 1
            header = seen == 0 and (keyword.startswith("#") or keyword == "PARAM"
                                    or not keyword)
            # Odometry and other messages between the two parts' scans: both sessions
            # recorded them (the second's first scan is interpolated from them).
            between = seen == scans and keyword not in messages
            if header or between:
                first.write(line)
                second.write(line)
            else:
                (first if seen <= scans else second).write(line)
    return counts[0], counts[1]


def _open_text(path: str | Path) -> io.TextIOBase:
    """A text file for writing a log (gzip for ``.gz`` names), keeping undecodable bytes."""
    path = Path(path)
    if path.suffix == ".gz":
        return gzip.open(path, "wt", encoding="ascii", errors="surrogateescape")
    return open(path, "w", encoding="ascii", errors="surrogateescape")  # noqa: SIM115
