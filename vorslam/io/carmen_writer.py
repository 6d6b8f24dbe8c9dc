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
