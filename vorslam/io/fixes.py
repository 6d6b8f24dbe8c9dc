"""Fix files: absolute positions ``t x y [sigma]`` (``vorslam run --fixes FILE``, and the
``fixes.txt`` that ``vorslam simulate --fixes`` writes), and the fixes a log carries itself
(:func:`read_log_fixes`).

One fix per line, whitespace-separated: ``t x y`` or ``t x y sigma`` (s, m, m, m: sigma
is the standard deviation of each coordinate), or a TUM trajectory line ``t x y z qx qy
qz qw`` (z and the orientation are ignored), so a ground-truth or GPS track exported as
TUM can be used as it is. ``#`` starts a comment line; empty lines are skipped. Lines
without a sigma get ``default_sigma``. Timestamps must increase strictly.

A malformed line raises :class:`~vorslam.errors.LogFormatError` ``path:line: reason``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.fixes import Fixes
from vorslam.io.logs import detect_format, iter_lines, parse_floats
from vorslam.io.options import LogOptions

DEFAULT_SIGMA = 1.0
"""m: standard deviation given to fixes whose line states none (a code-phase GPS fix)."""

_LAYOUTS = {3: "t x y", 4: "t x y sigma", 8: "TUM t x y z qx qy qz qw"}


def read_fixes(path: str | Path, default_sigma: float = DEFAULT_SIGMA) -> Fixes:
    """Read a fix file (see the module docstring); positions in the file's frame, m.

    Raises:
        LogFormatError: ``path:line: reason`` for a line with another number of columns, a
            value that is not a finite number, a sigma that is not > 0, or a timestamp not
            after the previous one; ``path: reason`` for a missing file.
    """
    if not default_sigma > 0:
        raise ValueError(f"default_sigma must be > 0 m, got {default_sigma!r}")
    path = Path(path)
    stamps: list[str] = []
    rows: list[tuple[float, float, float, float]] = []
    for number, text in iter_lines(path):
        tokens = text.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) not in _LAYOUTS:
            raise LogFormatError(str(path), number,
                                 f"expected 3 columns (t x y), 4 (t x y sigma) or 8 (TUM t x y "
                                 f"z qx qy qz qw), found {len(tokens)}")
        try:
            values = parse_floats(tokens, 0, len(tokens), "column")
        except ValueError as problem:
            raise LogFormatError(str(path), number, str(problem)) from None
        sigma = float(values[3]) if len(tokens) == 4 else default_sigma
        if not sigma > 0:
            raise LogFormatError(str(path), number,
                                 f"sigma (column 4) must be > 0 m, got {tokens[3]}")
        if rows and not values[0] > rows[-1][0]:
            raise LogFormatError(str(path), number,
                                 f"timestamp {tokens[0]} is not after the previous fix's "
                                 f"{stamps[-1]} (fixes must be in time order)")
        rows.append((float(values[0]), float(values[1]), float(values[2]), sigma))
        stamps.append(tokens[0])
    table = np.array(rows, dtype=float).reshape(-1, 4)
    return Fixes(timestamps=table[:, 0], xy=table[:, 1:3], sigma=table[:, 3], source=str(path),
                 stamps=tuple(stamps))


def read_log_fixes(path: str | Path, options: LogOptions | None = None) -> Fixes:
    """The GPS fixes a log carries, in metres east and north of its first fix: a CARMEN
    log's ``NMEAGGA`` / ``GPSNMEA`` lines (:func:`vorslam.io.carmen.read_carmen_fixes`), a
    ROS bag's ``sensor_msgs/NavSatFix`` topic (:func:`vorslam.io.rosbag.read_rosbag_fixes`);
    empty for a log without (and for the "mines" format, which has none).

    Raises:
        LogFormatError: ``path:line: reason`` for a malformed fix (lenient options skip it).
    """
    kind = detect_format(path)
    if kind in ("rosbag1", "rosbag2"):
        from vorslam.io.rosbag import read_rosbag_fixes

        return read_rosbag_fixes(path, options)
    if kind == "carmen":
        from vorslam.io.carmen import read_carmen_fixes

        return read_carmen_fixes(path, options)
    return Fixes(np.zeros(0), np.zeros((0, 2)), np.zeros(0), source=str(path))


def write_fixes(path: str | Path, fixes: Fixes, header: str | None = None) -> None:
    """Write ``fixes`` as ``t x y sigma`` lines (shortest exact numbers), after optional
    ``# header`` comment lines; :func:`read_fixes` reads back the same numbers."""
    stamps = fixes.stamps if len(fixes.stamps) == len(fixes) else tuple(
        _num(t) for t in fixes.timestamps)
    with open(path, "w", encoding="ascii") as out:
        for line in (header.splitlines() if header else []):
            out.write(f"# {line}\n")
        for stamp, (x, y), sigma in zip(stamps, fixes.xy, fixes.sigma, strict=True):
            out.write(f"{stamp} {_num(x)} {_num(y)} {_num(sigma)}\n")


def _num(value: float) -> str:
    text = repr(float(value))
    if text == "-0.0":
        return "0"
    return text[:-2] if text.endswith(".0") else text
