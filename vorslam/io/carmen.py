"""Reading CARMEN laser logs (``.clf``, ``.log``, ``.gfs.log``; gzip-compressed or not).

One message per line. The reader streams the file (a generator over its lines, memory
constant in the log's length) and delivers one :class:`~vorslam.scan.Scan` per laser
message of the chosen laser:

``FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_ts host logger_ts``
    A 180° scan (``RLASER``: the rear laser, same layout). Beam ``i`` is at
    ``-pi/2 + i * step`` with ``step = pi/n`` for even ``n`` and ``pi/(n - 1)`` for odd
    ``n``: 180/181 beams give 1° steps (last beam at +89° / +90°), 360/361 beams 0.5°
    steps. Odometry is ``(odom_x, odom_y, odom_theta)``; the laser pose on the robot is
    ``(robot_frontlaser_offset, 0, 0)`` from ``PARAM`` (``robot_rearlaser_offset`` and a
    heading of pi for ``RLASER``), else identity. The ``x y theta`` fields are not used.
``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r1..rn
n_rem [rem...] laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv fwd_safety
side_safety turn_axis ipc_ts host logger_ts``
    Beam ``i`` at ``start_angle + i * resolution``, the message's own maximum range;
    odometry is the robot pose, the laser pose on the robot is ``⊖robot ⊕ laser``.
``RAWLASER1 type start_angle fov resolution max_range accuracy remission_mode n r1..rn
n_rem [rem...] ipc_ts host logger_ts``
    No odometry: each scan gets the odometry interpolated at its time from the ``ODOM
    x y theta tv rv accel ipc_ts host logger_ts`` messages around it (a scan waits in a
    small buffer until an ``ODOM`` at or after its time arrives; if none follows, the
    last one is used). When scans carry their own odometry, ``ODOM`` lines are skipped.

``NMEAGGA`` / ``GPSNMEA`` (one NMEA GGA sentence: ``gpsnr utc latitude lat_orient longitude
long_orient gps_quality num_satellites hdop sea_level altitude geo_sea_level geo_sep
data_age ipc_ts host logger_ts``, latitude and longitude as NMEA ``ddmm.mmmm``)
    GPS fixes, not scans: collected while reading (:attr:`CarmenReader.fixes`, complete
    after the last scan) or read alone by :func:`read_carmen_fixes`, in metres east and
    north of the first fix (:func:`vorslam.fixes.local_east_north`). Quality-0 lines (no
    fix) are skipped and counted.

The front laser is read by default (``FLASER``, ``ROBOTLASER1``, ``RAWLASER1``);
``laser="rear"`` reads ``RLASER``, ``ROBOTLASER2``, ``RAWLASER2`` instead. A log has one
scan message: the first of these that occurs (CARMEN loggers write the same scans as
several messages); the others, the other laser's messages, ``SYNC``, ``NEFF``,
``TRUEPOS``, ``#`` comments, empty lines, ``PARAM`` lines that are not read and unknown
messages are skipped and counted per message type (they are not malformed lines).

"No return". A reading is no return (``valid=False``, never a point) when it is
``<= 0``, below the minimum range (:data:`MIN_RANGE`) or at or above the maximum range.
The maximum range is, first that applies: ``LogOptions.max_range``; the ``max_range``
field of ``ROBOTLASER1`` / ``RAWLASER`` messages; for ``FLASER``, the ``PARAM``
``robot_front_laser_max`` (or ``laser_front_laser_max_range``-like names), else
:data:`FLASER_DEFAULT_MAX_RANGE` (50 m). ``FLASER`` cannot state its maximum, and its
logs code "no return" as a value at or a little below the sensor's limit — SICK LMS in
80 m mode writes 81.83-81.91 m (Intel, CSAIL, Freiburg), converted logs clamp at 50 m
(ACES) or write about 51.1 m (MIT infinite corridor) — so for ``FLASER`` readings at or
above :data:`NO_RETURN_FRACTION` (0.999) of that maximum are no return, and the 50 m
default, above every genuine indoor return of those logs (the largest is 49.9 m in
ACES), catches all those codes. A simulated log (``ROBOTLASER1`` from ``vorslam
simulate``) writes no return as 0.

Strict by default: a malformed line (wrong number of fields, a count that disagrees with
the data, a non-numeric, NaN or infinite value, a line that does not start with a
message name) raises :class:`~vorslam.errors.LogFormatError` ``path:line: reason``;
``LogOptions(lenient=True)`` skips and counts it.
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.fixes import Fixes, degrees_from_nmea, local_east_north
from vorslam.geometry import relative, wrap_angle
from vorslam.io.logs import (
    COMMENT,
    EMPTY,
    SIMULATOR_HEADER,
    LogReader,
    count_line_starts,
    frozen,
    iter_lines,
    parse_count,
    parse_float,
    parse_floats,
)
from vorslam.io.options import LogOptions
from vorslam.scan import Scan

FLASER_DEFAULT_MAX_RANGE = 50.0
"""m: maximum range of ``FLASER`` logs that state none (see the module docstring)."""

NO_RETURN_FRACTION = 0.999
"""``FLASER`` readings at or above this fraction of the maximum range are no return."""

MIN_RANGE = 0.02
"""m: readings below this are no return (URG-04LX error codes are 0-19 mm; no SICK return
is that short)."""

URG_MIN_FOV = math.radians(200.0)
"""A scan spanning more than this is from a Hokuyo URG-04LX (240°), else from a SICK (180°)."""

HOKUYO_STEP = 2.0 * math.pi / 1024.0
"""The beam spacing of the Hokuyo URG/UBG scanners (0.3516°: 1024 steps a turn); no SICK
scanner has it (1°, 0.5°, 0.25°, 0.1667°), so a scan cropped to 180° is still a Hokuyo."""


def sensor_from_layout(step: float, beams: int) -> str:
    """The noise model a beam layout implies: ``"urg04lx"`` for the Hokuyo beam spacing or
    a scan spanning more than :data:`URG_MIN_FOV`, else ``"sick"`` (``step`` rad)."""
    step = abs(float(step))
    if abs(step - HOKUYO_STEP) <= 0.01 * HOKUYO_STEP:
        return "urg04lx"
    return "urg04lx" if step * max(beams - 1, 0) > URG_MIN_FOV else "sick"

FRONT_MESSAGES = ("FLASER", "ROBOTLASER1", "RAWLASER1")
REAR_MESSAGES = ("RLASER", "ROBOTLASER2", "RAWLASER2")
ODOM = "ODOM"
PARAM = "PARAM"
KNOWN_MESSAGES = frozenset({
    *FRONT_MESSAGES, *REAR_MESSAGES, ODOM, PARAM, "SYNC", "NEFF", "TRUEPOS",
    "RAWLASER3", "RAWLASER4", "ROBOTLASER0", "ROBOTLASER3", "ROBOTLASER4", "LASER3", "LASER4",
    "REMISSIONFLASER", "REMISSIONRLASER", "GPSNMEA", "GPSNMEAGGA", "GPSNMEARMC", "NMEAGGA",
    "NMEARMC", "NMEAHDT", "SONAR",
    "BUMPER", "SCANMARK", "POSITIONLASER", "IMU", "VECTORMOVE", "ROBOTVELOCITY",
})
"""Message names that make a file a CARMEN log."""

GGA_MESSAGES = frozenset({"NMEAGGA", "GPSNMEA", "GPSNMEAGGA"})
"""GPS fix messages, one NMEA GGA sentence each: ``NMEAGGA`` (the CARMEN-LCAD logger),
``GPSNMEA`` (the CARMEN logger's ``writelog.c``); the same fields, see :func:`parse_gga`."""

GGA_FIELDS = 18
"""Tokens of a GGA line: the name, 14 GGA fields, ipc_timestamp, host, logger_timestamp."""

UERE_BY_QUALITY = {1: 3.0, 2: 1.0, 3: 3.0, 4: 0.02, 5: 0.5, 6: 10.0, 7: 1.0, 8: 1.0}
"""m: standard deviation of a fix per unit of HDOP, by GGA quality (1 GPS, 2 DGPS, 3 PPS,
4 RTK fixed, 5 RTK float, 6 dead reckoning, 7 manual, 8 simulation); a fix's sigma is this
times its HDOP (HDOP 1 when not stated). Quality 0 (no fix) lines give no fix."""

FRONT_OFFSET_PARAMS = frozenset({"robot_frontlaser_offset"})
REAR_OFFSET_PARAMS = frozenset({"robot_rearlaser_offset"})
FRONT_MAX_PARAMS = frozenset({
    "robot_front_laser_max", "robot_frontlaser_max", "laser_front_laser_max_range",
    "laser_front_laser_maxrange", "laser_front_laser_max",
})
REAR_MAX_PARAMS = frozenset({
    "robot_rear_laser_max", "robot_rearlaser_max", "laser_rear_laser_max_range",
    "laser_rear_laser_maxrange", "laser_rear_laser_max",
})

MAX_PENDING_SCANS = 32
"""Scans waiting for an ``ODOM`` message at most; beyond, the oldest takes the last odometry."""

_MESSAGE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_HEAD_LINES = 2000
_ANGLE_CACHE_SIZE = 64
_FLASER_TRAILER = 9  # x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp
_ROBOTLASER_FIXED = 24  # fields of ROBOTLASER1 besides the readings and the remissions
_RAWLASER_FIXED = 13


def is_carmen_keyword(token: str) -> bool:
    """True when ``token`` is the name of a CARMEN message (``FLASER``, ``ODOM``, ...)."""
    return token in KNOWN_MESSAGES


def flaser_angles(num_beams: int) -> np.ndarray:
    """Beam angles ``(n,)`` (rad, laser frame) of a 180° ``FLASER`` scan of ``n`` beams.

    The first beam is at -pi/2; the step is ``pi / n`` for even ``n`` (180 -> 1°, 360 -> 0.5°,
    the last beam one step short of +pi/2) and ``pi / (n - 1)`` for odd ``n`` (181 -> 1°,
    361 -> 0.5°, the last beam at +pi/2).
    """
    if num_beams <= 1:
        return np.full(num_beams, -0.5 * np.pi)
    step = np.pi / num_beams if num_beams % 2 == 0 else np.pi / (num_beams - 1)
    return -0.5 * np.pi + step * np.arange(num_beams)


def _count_mismatch(message: str, n: int, expected: int, found: int, what: str) -> str:
    hint = ("the line is truncated or the count is too large" if found < expected
            else "the count is too small or the line has extra fields")
    return (f"{message} with {what} needs {expected} fields, found {found} ({hint})")


@dataclass
class _Pending:
    """A scan parsed from its line, not yet given an index (it may wait for odometry)."""

    line: int
    timestamp: float
    stamp: str
    angles: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    laser_pose: np.ndarray
    max_range: float
    sensor: str
    odometry: np.ndarray | None
    needs_odometry: bool


class CarmenReader(LogReader):
    """Streaming reader of a CARMEN log (see the module docstring for the messages read).

    Args:
        path: the log (gzip-compressed or not; detected by the magic bytes).
        options: strict/lenient, restamping, laser-pose and max-range overrides.
        laser: ``"front"`` (default) or ``"rear"``: which laser's messages become scans.
    """

    format_name = "carmen"

    def __init__(self, path: str | Path, options: LogOptions | None = None,
                 laser: str = "front") -> None:
        if laser not in ("front", "rear"):
            raise ValueError(f"laser must be 'front' or 'rear', got {laser!r}")
        self.laser = laser
        self._scan_messages = FRONT_MESSAGES if laser == "front" else REAR_MESSAGES
        super().__init__(path, options)

    @property
    def fixes(self) -> Fixes:
        """The GPS fixes read so far (complete after the last scan), in the local
        east-north frame about the first fix (see :func:`fixes_from_gga`)."""
        return fixes_from_gga(getattr(self, "_fixes", []), str(self.path))

    # ------------------------------------------------------------------ head and meta

    def _inspect_head(self) -> None:
        try:
            for number, text in iter_lines(self.path):
                if number == 1:
                    self.meta.simulated = text.startswith(SIMULATOR_HEADER)
                tokens = text.split()
                if tokens and tokens[0] in self._scan_messages:
                    self.meta.scan_message = tokens[0]
                    self.meta.sensor = _sensor_guess(tokens)
                    return
                if number >= _HEAD_LINES:
                    return
        except LogFormatError:
            return  # reported, with its line, when the scans are read

    def expected_scans(self) -> int | None:
        """Lines of the log's scan message (:meth:`LogReader.expected_scans`)."""
        if self.meta.scan_message is None:
            return None
        return count_line_starts(self.path, self.meta.scan_message)

    # ------------------------------------------------------------------ reading

    def _scans(self) -> Iterator[Scan]:
        stats = self.stats
        lenient = self.options.lenient
        self._params: dict[str, float] = {}
        self._odometry: deque[tuple[float, np.ndarray]] = deque(maxlen=2)
        self._pending: deque[_Pending] = deque()
        self._angle_cache: dict[tuple, np.ndarray] = {}
        self._next_index = 0
        self._fixes = []
        chosen: str | None = None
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
            name = tokens[0]
            if name.startswith("#"):
                stats.skip(COMMENT)
                continue
            try:
                if _MESSAGE_NAME.fullmatch(name) is None:
                    raise ValueError(
                        "not a CARMEN message: a line must start with a message name such "
                        f"as FLASER or ODOM, found '{name[:40]}'")
                if name in self._scan_messages and (chosen is None or name == chosen):
                    pending = self._parse_scan(number, name, tokens)
                    if chosen is None:
                        chosen = name
                        self.meta.scan_message = name
                        self.meta.sensor = pending.sensor
                    yield from self._queue(pending)
                elif name == ODOM:
                    timestamp, pose = self._parse_odom(tokens)
                    stats.use(ODOM)
                    yield from self._odometry_arrived(timestamp, pose)
                elif name in GGA_MESSAGES:
                    fix = parse_gga(tokens)
                    if fix is None:
                        stats.skip(name)
                    else:
                        _check_fix_order(fix, self._fixes)
                        self._fixes.append(fix)
                        stats.use(name)
                elif name == PARAM:
                    if self._parse_param(tokens):
                        stats.use(PARAM)
                    else:
                        stats.skip(PARAM)
                else:
                    stats.skip(name)
            except ValueError as problem:
                error = LogFormatError(str(self.path), number, f"{name[:40]}: {problem}")
                if not lenient:
                    raise error from None
                stats.bad(error)
        while self._pending:
            yield self._emit_pending(self._pending.popleft())
        if stats.odometry_interpolated == 0 and ODOM in stats.used:
            # the scans carry their own odometry: the ODOM lines were merely skipped
            stats.skipped[ODOM] = stats.skipped.get(ODOM, 0) + stats.used.pop(ODOM)

    # ------------------------------------------------------------------ messages

    def _parse_scan(self, line: int, name: str, tokens: list[str]) -> _Pending:
        if name in ("FLASER", "RLASER"):
            return self._parse_flaser(line, name, tokens)
        if name.startswith("ROBOTLASER"):
            return self._parse_robotlaser(line, name, tokens)
        return self._parse_rawlaser(line, name, tokens)

    def _parse_flaser(self, line: int, name: str, tokens: list[str]) -> _Pending:
        if len(tokens) < 2:
            raise ValueError("the line ends after the message name (expected num_readings)")
        n = parse_count(tokens[1], "num_readings", 1)
        expected = 2 + n + _FLASER_TRAILER
        if len(tokens) != expected:
            raise ValueError(_count_mismatch(name, n, expected, len(tokens),
                                             f"num_readings={n}"))
        ranges = parse_floats(tokens, 2, 2 + n, "range reading")
        poses = parse_floats(tokens, 2 + n, 8 + n, "pose")
        timestamp = parse_float(tokens[8 + n], "ipc_timestamp", 8 + n)
        parse_float(tokens[10 + n], "logger_timestamp", 10 + n)
        angles = self._angles(("flaser", n), lambda: flaser_angles(n))
        rear = name == "RLASER"
        max_range, fraction = self._flaser_max_range(rear)
        return _Pending(
            line=line, timestamp=timestamp, stamp=tokens[8 + n], angles=angles,
            ranges=ranges, valid=_valid(ranges, max_range, fraction), sensor="sick",
            laser_pose=self._laser_pose_from_params(rear), max_range=max_range,
            odometry=poses[3:6].copy(), needs_odometry=False,
        )

    def _parse_robotlaser(self, line: int, name: str, tokens: list[str]) -> _Pending:
        if len(tokens) < 9:
            raise ValueError(f"{name} needs at least {_ROBOTLASER_FIXED} fields, found "
                             f"{len(tokens)} (the line is truncated)")
        header = parse_floats(tokens, 1, 8, "header field")
        n = parse_count(tokens[8], "num_readings", 8)
        if len(tokens) < _ROBOTLASER_FIXED + n:
            raise ValueError(_count_mismatch(name, n, _ROBOTLASER_FIXED + n, len(tokens),
                                             f"num_readings={n} and no remissions"))
        try:
            n_rem = parse_count(tokens[9 + n], "num_remissions", 9 + n)
        except ValueError as problem:
            raise ValueError(f"{problem} (does num_readings={n} match the readings?)") from None
        expected = _ROBOTLASER_FIXED + n + n_rem
        if len(tokens) != expected:
            raise ValueError(_count_mismatch(name, n, expected, len(tokens),
                                             f"num_readings={n}, num_remissions={n_rem}"))
        ranges = parse_floats(tokens, 9, 9 + n, "range reading")
        parse_floats(tokens, 10 + n, 10 + n + n_rem, "remission value")
        tail_start = 10 + n + n_rem
        tail = parse_floats(tokens, tail_start, tail_start + 11, "pose or velocity")
        timestamp = parse_float(tokens[tail_start + 11], "ipc_timestamp", tail_start + 11)
        parse_float(tokens[tail_start + 13], "logger_timestamp", tail_start + 13)
        laser_world, robot = tail[0:3], tail[3:6]
        laser_pose = self._override_pose()
        if laser_pose is None:
            laser_pose = relative(robot, laser_world)
        max_range, sensor, angles = self._beam_layout(header, n)
        return _Pending(
            line=line, timestamp=timestamp, stamp=tokens[tail_start + 11], angles=angles,
            ranges=ranges, valid=_valid(ranges, max_range, 1.0), sensor=sensor,
            laser_pose=laser_pose, max_range=max_range, odometry=robot.copy(),
            needs_odometry=False,
        )

    def _parse_rawlaser(self, line: int, name: str, tokens: list[str]) -> _Pending:
        if len(tokens) < 9:
            raise ValueError(f"{name} needs at least {_RAWLASER_FIXED} fields, found "
                             f"{len(tokens)} (the line is truncated)")
        header = parse_floats(tokens, 1, 8, "header field")
        n = parse_count(tokens[8], "num_readings", 8)
        if len(tokens) < _RAWLASER_FIXED + n:
            raise ValueError(_count_mismatch(name, n, _RAWLASER_FIXED + n, len(tokens),
                                             f"num_readings={n} and no remissions"))
        try:
            n_rem = parse_count(tokens[9 + n], "num_remissions", 9 + n)
        except ValueError as problem:
            raise ValueError(f"{problem} (does num_readings={n} match the readings?)") from None
        expected = _RAWLASER_FIXED + n + n_rem
        if len(tokens) != expected:
            raise ValueError(_count_mismatch(name, n, expected, len(tokens),
                                             f"num_readings={n}, num_remissions={n_rem}"))
        ranges = parse_floats(tokens, 9, 9 + n, "range reading")
        parse_floats(tokens, 10 + n, 10 + n + n_rem, "remission value")
        ts_at = 10 + n + n_rem
        timestamp = parse_float(tokens[ts_at], "ipc_timestamp", ts_at)
        parse_float(tokens[ts_at + 2], "logger_timestamp", ts_at + 2)
        max_range, sensor, angles = self._beam_layout(header, n)
        return _Pending(
            line=line, timestamp=timestamp, stamp=tokens[ts_at], angles=angles,
            ranges=ranges, valid=_valid(ranges, max_range, 1.0), sensor=sensor,
            laser_pose=self._laser_pose_from_params(name.endswith("2")),
            max_range=max_range, odometry=None, needs_odometry=True,
        )

    def _beam_layout(self, header: np.ndarray, n: int) -> tuple[float, str, np.ndarray]:
        """Max range, sensor and beam angles of a ROBOTLASER / RAWLASER message."""
        start, resolution, log_max = float(header[1]), float(header[3]), float(header[4])
        if n > 1 and resolution == 0.0:
            raise ValueError(f"angular resolution (field 5) is 0 for {n} beams")
        if self.options.max_range is not None:
            max_range = float(self.options.max_range)
        elif log_max > 0.0:
            max_range = log_max
        else:
            raise ValueError(f"max_range (field 6) must be positive, got {log_max!r}")
        sensor = sensor_from_layout(resolution, n)
        angles = self._angles((start, resolution, n), lambda: start + resolution * np.arange(n))
        return max_range, sensor, angles

    def _parse_odom(self, tokens: list[str]) -> tuple[float, np.ndarray]:
        if len(tokens) != 10:
            raise ValueError(
                f"ODOM needs 10 fields (ODOM x y theta tv rv accel ipc_timestamp hostname "
                f"logger_timestamp), found {len(tokens)}")
        values = parse_floats(tokens, 1, 8, "odometry field")
        parse_float(tokens[9], "logger_timestamp", 9)
        return float(values[6]), values[0:3].copy()

    def _parse_param(self, tokens: list[str]) -> bool:
        """Read a PARAM this reader uses; False for the others (skipped and counted)."""
        if len(tokens) < 3:
            raise ValueError("PARAM needs a name and a value")
        name = tokens[1]
        if name in FRONT_OFFSET_PARAMS or name in REAR_OFFSET_PARAMS:
            value = parse_float(tokens[2], f"value of {name}", 2)
        elif name in FRONT_MAX_PARAMS or name in REAR_MAX_PARAMS:
            value = parse_float(tokens[2], f"value of {name}", 2)
            if value <= 0.0:
                raise ValueError(f"value of {name} must be a positive range (m), got {tokens[2]}")
        else:
            return False
        self._params[name] = value
        self.meta.params[name] = value
        return True

    # ------------------------------------------------------------------ parameters

    def _override_pose(self) -> np.ndarray | None:
        return self.options.laser_pose_array()

    def _laser_pose_from_params(self, rear: bool) -> np.ndarray:
        override = self._override_pose()
        if override is not None:
            return override
        names = REAR_OFFSET_PARAMS if rear else FRONT_OFFSET_PARAMS
        offset = next((self._params[k] for k in names if k in self._params), 0.0)
        return np.array([offset, 0.0, np.pi if rear else 0.0])

    def _flaser_max_range(self, rear: bool) -> tuple[float, float]:
        """``(max_range, fraction)``: readings ``>= fraction * max_range`` are no return."""
        if self.options.max_range is not None:
            return float(self.options.max_range), 1.0
        names = REAR_MAX_PARAMS if rear else FRONT_MAX_PARAMS
        stated = next((self._params[k] for k in names if k in self._params), None)
        return (FLASER_DEFAULT_MAX_RANGE if stated is None else stated), NO_RETURN_FRACTION

    def _angles(self, key: tuple, make) -> np.ndarray:
        angles = self._angle_cache.get(key)
        if angles is None:
            if len(self._angle_cache) >= _ANGLE_CACHE_SIZE:
                self._angle_cache.clear()
            angles = frozen(np.asarray(make(), dtype=float))
            self._angle_cache[key] = angles
        return angles

    # ------------------------------------------------------------------ odometry pairing

    def _queue(self, pending: _Pending) -> Iterator[Scan]:
        if not pending.needs_odometry and not self._pending:
            yield self._emit(pending)
            return
        if (pending.needs_odometry and not self._pending and self._odometry
                and pending.timestamp <= self._odometry[-1][0]):
            yield self._emit_pending(pending)
            return
        self._pending.append(pending)
        while len(self._pending) > MAX_PENDING_SCANS:
            yield self._emit_pending(self._pending.popleft())

    def _odometry_arrived(self, timestamp: float, pose: np.ndarray) -> Iterator[Scan]:
        self._odometry.append((timestamp, pose))
        while self._pending and (not self._pending[0].needs_odometry
                                 or self._pending[0].timestamp <= timestamp):
            yield self._emit_pending(self._pending.popleft())

    def _emit_pending(self, pending: _Pending) -> Scan:
        if pending.needs_odometry and self._odometry:
            pending.odometry = interpolate_odometry(pending.timestamp, self._odometry)
            self.stats.odometry_interpolated += 1
        return self._emit(pending)

    def _emit(self, pending: _Pending) -> Scan:
        index = self._next_index
        self._next_index += 1
        self.stats.scan_timestamp(pending.timestamp)
        timestamp, stamp = self._stamp(index, pending.timestamp, pending.stamp)
        if self.meta.sensor is None:
            self.meta.sensor = pending.sensor
        return Scan(
            index=index, timestamp=timestamp, stamp=stamp, angles=pending.angles,
            ranges=pending.ranges, valid=pending.valid, odometry=pending.odometry,
            laser_pose=pending.laser_pose, max_range=pending.max_range, min_range=MIN_RANGE,
            sensor=pending.sensor,
        )


def parse_gga(tokens: list[str]) -> tuple[float, float, float, float] | None:
    """``(timestamp, latitude, longitude, sigma)`` (s, degrees, degrees, m) of a CARMEN GGA
    line ``NAME gpsnr utc latitude lat_orient longitude long_orient gps_quality
    num_satellites hdop sea_level altitude geo_sea_level geo_sep data_age ipc_timestamp host
    logger_timestamp``, or None for a quality-0 line (no fix). Latitude and longitude are
    NMEA ``ddmm.mmmm``/``dddmm.mmmm`` with ``N``/``S`` and ``E``/``W``; sigma is
    :data:`UERE_BY_QUALITY` times the HDOP. Raises ``ValueError(reason)`` when malformed."""
    if len(tokens) != GGA_FIELDS:
        raise ValueError(
            f"{tokens[0]} needs {GGA_FIELDS} fields (name gpsnr utc latitude lat_orient "
            "longitude long_orient gps_quality num_satellites hdop sea_level altitude "
            "geo_sea_level geo_sep data_age ipc_timestamp hostname logger_timestamp), found "
            f"{len(tokens)}")
    quality = parse_count(tokens[7], "gps_quality", 7)
    timestamp = parse_float(tokens[15], "ipc_timestamp", 15)
    parse_float(tokens[17], "logger_timestamp", 17)
    if quality == 0:
        return None
    if quality not in UERE_BY_QUALITY:
        raise ValueError(f"gps_quality (field 8) must be 0-8, got {tokens[7]}")
    latitude = _nmea_angle(tokens, 3, 90.0, "NS", "latitude")
    longitude = _nmea_angle(tokens, 5, 180.0, "EW", "longitude")
    hdop = parse_float(tokens[9], "hdop", 9)
    sigma = UERE_BY_QUALITY[quality] * (hdop if hdop > 0 else 1.0)
    return timestamp, latitude, longitude, sigma


def _nmea_angle(tokens: list[str], at: int, limit: float, hemispheres: str, what: str) -> float:
    raw = parse_float(tokens[at], what, at)
    hemisphere = tokens[at + 1].upper()
    if hemisphere not in hemispheres:
        raise ValueError(f"{what} hemisphere (field {at + 2}) must be {hemispheres[0]} or "
                         f"{hemispheres[1]}, got '{tokens[at + 1][:10]}'")
    if raw < 0:
        raise ValueError(f"{what} (field {at + 1}) must be >= 0 (the hemisphere gives the "
                         f"sign), got {tokens[at]}")
    try:
        degrees = degrees_from_nmea(raw)
    except ValueError as problem:
        raise ValueError(f"{what} (field {at + 1}): {problem}") from None
    if degrees > limit:
        raise ValueError(f"{what} (field {at + 1}) beyond {limit:g} degrees: {tokens[at]}")
    return -degrees if hemisphere == hemispheres[1] else degrees


def _check_fix_order(fix: tuple[float, float, float, float], fixes: list) -> None:
    if fixes and not fix[0] > fixes[-1][0]:
        raise ValueError(f"ipc_timestamp {fix[0]!r} is not after the previous fix's "
                         f"{fixes[-1][0]!r} (fixes must be in time order)")


def fixes_from_gga(fixes: list[tuple[float, float, float, float]], source: str = "") -> Fixes:
    """Fixes ``(timestamp, latitude, longitude, sigma)`` as :class:`~vorslam.fixes.Fixes` in
    metres: east and north in the plane tangent to WGS-84 at the first fix."""
    if not fixes:
        return Fixes(np.zeros(0), np.zeros((0, 2)), np.zeros(0), source=source)
    table = np.array(fixes, dtype=float)
    origin = (float(table[0, 1]), float(table[0, 2]))
    xy = local_east_north(table[:, 1], table[:, 2], origin)
    return Fixes(table[:, 0], xy, table[:, 3], origin=origin, source=source)


def read_carmen_fixes(path: str | Path, options: LogOptions | None = None) -> Fixes:
    """The GPS fixes of a CARMEN log (its GGA lines only, read in one cheap pass over the
    file; every other line is ignored), as :func:`fixes_from_gga` gives them.

    Raises:
        LogFormatError: ``path:line: reason`` for a malformed GGA line (lenient options skip
            it).
    """
    path = Path(path)
    lenient = options is not None and options.lenient
    fixes: list[tuple[float, float, float, float]] = []
    for number, text in iter_lines(path):
        tokens = text.split()
        if not tokens or tokens[0] not in GGA_MESSAGES:
            continue
        try:
            fix = parse_gga(tokens)
            if fix is not None:
                _check_fix_order(fix, fixes)
                fixes.append(fix)
        except ValueError as problem:
            if not lenient:
                raise LogFormatError(str(path), number, f"{tokens[0]}: {problem}") from None
    return fixes_from_gga(fixes, str(path))


def _valid(ranges: np.ndarray, max_range: float, fraction: float) -> np.ndarray:
    """Beams that returned a point: ``MIN_RANGE <= r < fraction * max_range`` and ``r > 0``."""
    return (ranges > 0.0) & (ranges >= MIN_RANGE) & (ranges < fraction * max_range)


def interpolate_odometry(timestamp: float, odometry: deque[tuple[float, np.ndarray]]) -> np.ndarray:
    """Odometry pose at ``timestamp`` from the last one or two ``(time, pose)`` messages,
    linear in x, y and in the wrapped heading difference, clamped to their time span."""
    t_b, pose_b = odometry[-1]
    if len(odometry) < 2:
        return pose_b.copy()
    t_a, pose_a = odometry[0]
    if not t_b > t_a:
        return pose_b.copy()
    f = min(max((timestamp - t_a) / (t_b - t_a), 0.0), 1.0)
    xy = pose_a[:2] + f * (pose_b[:2] - pose_a[:2])
    theta = wrap_angle(pose_a[2] + f * wrap_angle(pose_b[2] - pose_a[2]))
    return np.array([xy[0], xy[1], theta])


def _sensor_guess(tokens: list[str]) -> str | None:
    """The sensor a scan line implies, without validating the line (None if unreadable)."""
    if tokens[0] in ("FLASER", "RLASER"):
        return "sick"
    try:
        resolution = float(tokens[4])
        n = int(tokens[8])
    except (IndexError, ValueError):
        return None
    if not math.isfinite(resolution):
        return None
    return sensor_from_layout(resolution, n)
