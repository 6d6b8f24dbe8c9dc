"""Reading the URG-04LX "mines" logs (Paris Mines Tech, the ``exp1.dat`` BreezySLAM ships).

One scan per line, 707 whitespace-separated numbers:

- field 0: timestamp, microseconds (integer);
- fields 2 and 3: left and right wheel encoder ticks (integers, cumulative);
- fields 24 to 705: 682 ranges in millimetres (integers; 0 and the URG error codes
  1-19 mm are no return);
- the other fields (other sensors, some of them decimals) are checked to be numbers and
  otherwise ignored.

Beam ``i`` (0-based) of the 682 is at ``(i - 340.5) * pi / 512`` rad: the URG-04LX
resolution, the beams centred on the laser's x axis, counter-clockwise (first beam
-119.6°, last +119.6°, 239.3° from first to last). The sensor reports ranges up to about
5.6 m but is specified to 4 m (the paper's laser model: 20-4000 mm), so readings at or
above :data:`MAX_RANGE` are no return unless ``LogOptions.max_range`` says otherwise.

Odometry is integrated from the wheel ticks as a differential drive: a wheel turns
``ticks / ticks_per_degree`` degrees, travels ``radius * angle``; the robot advances by the
mean of the two wheels' travel and turns by their difference over the axle
(``2 * half_axle``), integrated at the midpoint heading; the first scan is at the origin.
Wheel radius, half axle and ticks per wheel degree come from :class:`LogOptions`
(defaults 0.077 m, 0.165 m, 2000/180). The log does not give the laser's place on the
robot: the laser pose is identity unless ``LogOptions.laser_pose`` is given.

``Scan.timestamp`` is the timestamp in seconds; ``Scan.stamp`` writes the same instant in
seconds with all six decimals of the microsecond integer (``212387282`` ->
``"212.387282"``), so outputs keep every digit of the log.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from vorslam.errors import ConfigError, LogFormatError
from vorslam.geometry import wrap_angle
from vorslam.io.logs import (
    COMMENT,
    EMPTY,
    LogReader,
    count_line_starts,
    frozen,
    iter_lines,
    parse_floats,
)
from vorslam.io.options import LogOptions
from vorslam.scan import Scan

NUM_FIELDS = 707
TIMESTAMP_FIELD = 0
LEFT_TICKS_FIELD = 2
RIGHT_TICKS_FIELD = 3
FIRST_RANGE_FIELD = 24
NUM_BEAMS = 682
BEAM_STEP = np.pi / 512.0
"""rad: angular step of the URG-04LX."""
MAX_RANGE = 4.0
"""m: specified maximum range of the URG-04LX; readings at or above it are no return."""
MIN_RANGE = 0.02
"""m: specified minimum range of the URG-04LX (shorter readings are its error codes)."""

_INTEGER = re.compile(r"[+-]?[0-9]+")
_NON_NEGATIVE_INTEGERS = re.compile(r"[0-9]+( [0-9]+)*")
_NUMERIC_LINE = re.compile(r"[0-9eE+\-. ]*")


def mines_angles() -> np.ndarray:
    """The ``(682,)`` beam angles of a mines scan, rad, laser frame (centred on 0)."""
    return (np.arange(NUM_BEAMS) - 0.5 * (NUM_BEAMS - 1)) * BEAM_STEP


def looks_like_mines_line(tokens: list[str]) -> bool:
    """True when a line's tokens are 707 numbers (the first line of a mines log)."""
    return len(tokens) == NUM_FIELDS and _NUMERIC_LINE.fullmatch(" ".join(tokens)) is not None


def micros_to_stamp(micros: int) -> str:
    """Microseconds as seconds with exactly six decimals, e.g. ``212387282 -> '212.387282'``."""
    sign = "-" if micros < 0 else ""
    seconds, rest = divmod(abs(micros), 1_000_000)
    return f"{sign}{seconds}.{rest:06d}"


def wheel_odometry_increment(d_left: float, d_right: float, half_axle: float,
                             heading: float) -> np.ndarray:
    """``(dx, dy, dtheta)`` in the odometry frame of a differential drive whose wheels travel
    ``d_left``, ``d_right`` (m) from a pose of heading ``heading`` (rad); midpoint heading."""
    d_center = 0.5 * (d_left + d_right)
    d_theta = (d_right - d_left) / (2.0 * half_axle)
    mid = heading + 0.5 * d_theta
    return np.array([d_center * np.cos(mid), d_center * np.sin(mid), d_theta])


class MinesReader(LogReader):
    """Streaming reader of a URG-04LX "mines" log (see the module docstring)."""

    format_name = "mines"

    def __init__(self, path: str | Path, options: LogOptions | None = None) -> None:
        options = options if options is not None else LogOptions()
        for key in ("wheel_radius", "half_axle", "ticks_per_degree"):
            value = getattr(options, key)
            if not (isinstance(value, (int, float)) and value > 0 and np.isfinite(value)):
                raise ConfigError(key, f"must be a positive number, got {value!r}")
        super().__init__(path, options)
        self._angles = frozen(mines_angles())

    def _inspect_head(self) -> None:
        self.meta.sensor = "urg04lx"
        self.meta.scan_message = "mines"

    def expected_scans(self) -> int | None:
        """Non-empty lines of the log (:meth:`LogReader.expected_scans`)."""
        return count_line_starts(self.path)

    def _scans(self) -> Iterator[Scan]:
        stats = self.stats
        options = self.options
        lenient = options.lenient
        metres_per_tick = np.deg2rad(1.0 / options.ticks_per_degree) * options.wheel_radius
        max_range = float(options.max_range) if options.max_range is not None else MAX_RANGE
        override_pose = options.laser_pose_array()
        pose = np.zeros(3)
        previous_ticks: tuple[int, int] | None = None
        index = 0
        lines = iter_lines(self.path)
        while True:
            try:
                number, text = next(lines)
            except StopIteration:
                break
            except LogFormatError as error:
                if not lenient or error.line == 0:
                    raise
                stats.bad(error)
                break
            stats.lines += 1
            tokens = text.split()
            if not tokens:
                stats.skip(EMPTY)
                continue
            if tokens[0].startswith("#"):
                stats.skip(COMMENT)
                continue
            try:
                micros, ticks, ranges_mm = _parse_line(tokens)
            except ValueError as problem:
                error = LogFormatError(str(self.path), number, str(problem))
                if not lenient:
                    raise error from None
                stats.bad(error)
                continue
            if previous_ticks is not None:
                d_left = (ticks[0] - previous_ticks[0]) * metres_per_tick
                d_right = (ticks[1] - previous_ticks[1]) * metres_per_tick
                step = wheel_odometry_increment(d_left, d_right, options.half_axle, pose[2])
                pose = np.array([pose[0] + step[0], pose[1] + step[1],
                                 wrap_angle(pose[2] + step[2])])
            previous_ticks = ticks
            ranges = ranges_mm / 1000.0  # correctly rounded: the same float as "1.152"
            valid = (ranges > 0.0) & (ranges >= MIN_RANGE) & (ranges < max_range)
            log_timestamp = micros * 1e-6
            stats.scan_timestamp(log_timestamp)
            timestamp, stamp = self._stamp(index, log_timestamp, micros_to_stamp(micros))
            yield Scan(
                index=index, timestamp=timestamp, stamp=stamp, angles=self._angles,
                ranges=ranges, valid=valid, odometry=pose.copy(),
                laser_pose=np.zeros(3) if override_pose is None else override_pose,
                max_range=max_range, min_range=MIN_RANGE, sensor="urg04lx",
            )
            index += 1


def _parse_line(tokens: list[str]) -> tuple[int, tuple[int, int], np.ndarray]:
    """Timestamp (µs), wheel ticks (left, right) and the ``(682,)`` ranges (mm) of a line."""
    if len(tokens) != NUM_FIELDS:
        hint = "the line is truncated" if len(tokens) < NUM_FIELDS else "extra fields"
        raise ValueError(
            f"a mines scan line has {NUM_FIELDS} fields (timestamp, odometry, "
            f"{NUM_BEAMS} ranges), found {len(tokens)} ({hint})")
    parse_floats(tokens, 0, NUM_FIELDS, "field")
    for position, what in ((TIMESTAMP_FIELD, "timestamp (µs)"),
                           (LEFT_TICKS_FIELD, "left wheel ticks"),
                           (RIGHT_TICKS_FIELD, "right wheel ticks")):
        if _INTEGER.fullmatch(tokens[position]) is None:
            raise ValueError(
                f"{what} (field {position + 1}) must be an integer, got '{tokens[position]}'")
    range_tokens = tokens[FIRST_RANGE_FIELD:FIRST_RANGE_FIELD + NUM_BEAMS]
    if _NON_NEGATIVE_INTEGERS.fullmatch(" ".join(range_tokens)) is None:
        for k, token in enumerate(range_tokens):
            if not (token.isascii() and token.isdigit()):
                raise ValueError(
                    f"range (field {FIRST_RANGE_FIELD + k + 1}) must be a non-negative "
                    f"integer number of millimetres, got '{token}'")
    ranges_mm = np.array(range_tokens, dtype=float)
    ticks = (int(tokens[LEFT_TICKS_FIELD]), int(tokens[RIGHT_TICKS_FIELD]))
    return int(tokens[TIMESTAMP_FIELD]), ticks, ranges_mm
