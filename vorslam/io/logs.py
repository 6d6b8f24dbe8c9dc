"""Opening a laser log of any supported format, and what reading it found.

:func:`open_log` detects the format of a log (CARMEN by its message keywords, a URG-04LX
"mines" log by a first line of 707 numbers, a ROS bag by its magic bytes or its
directory layout) and returns a :class:`LogReader`: an iterable of :class:`~vorslam.scan.Scan`
that streams the file (constant memory in the log's length) and fills, while it reads,
:attr:`LogReader.stats` (a :class:`LogStats`: lines, scans, malformed lines, skipped
messages, timestamp problems) and :attr:`LogReader.meta` (a :class:`LogMeta`: format,
sensor, whether our simulator wrote the log). :func:`log_info` reads a whole log and
returns the ``vorslam info`` summary of docs/method.md section 5.

Every reader is strict by default: the first malformed line raises
:class:`~vorslam.errors.LogFormatError` naming ``path:line`` and the reason. With
``LogOptions(lenient=True)`` malformed lines are skipped and counted instead
(``stats.bad_lines``, the first :data:`MAX_BAD_LINE_REASONS` reasons kept).
"""

from __future__ import annotations

import gzip
import math
import re
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from vorslam.errors import LogFormatError
from vorslam.io.options import LogOptions
from vorslam.scan import Scan

MAX_BAD_LINE_REASONS = 10
"""How many reasons for malformed lines a lenient read keeps (the count is always exact)."""

MAX_SKIPPED_KINDS = 64
"""Distinct message names counted one by one; further unknown names share ``(other)``, so a
file of random garbage cannot grow the counts without bound."""

GZIP_MAGIC = b"\x1f\x8b"
ROSBAG1_MAGIC = b"#ROSBAG"
ROSRECORD_MAGIC = b"#ROSRECORD"
"""Magic of the old ROS 1 bag format (``#ROSRECORD V1.2``)."""
SIMULATOR_HEADER = "# vorslam simulate"
"""First line of every log written by ``vorslam simulate``."""

COMMENT = "(comment)"
EMPTY = "(empty)"
OTHER = "(other)"

_NUMBER_CHARS = re.compile(r"[0-9eE+\-. ]*")
_NON_FINITE_WORDS = frozenset(
    s + w for s in ("", "+", "-") for w in ("nan", "inf", "infinity")
)


# --------------------------------------------------------------------------- statistics


@dataclass
class LogStats:
    """What reading a log found. Filled while a reader iterates; complete after the last scan.

    Every line read falls in exactly one of: a scan (``scans``), a malformed line
    (``bad_lines``), a skipped message (``skipped``, per message type: known-but-ignored
    messages, comments, empty lines, unknown messages) or a message that was used without
    being a scan (``used``: a ``PARAM`` that was read, ``ODOM`` messages that gave scans
    their odometry).

    Attributes:
        lines: lines read.
        scans: scans delivered.
        bad_lines: malformed lines (only non-zero in lenient mode: strict mode raises).
        bad_line_reasons: ``"path:line: reason"`` of the first malformed lines.
        skipped: count of skipped lines per message type (``"(comment)"``, ``"(empty)"``
            for comment and empty lines).
        used: count of non-scan lines that were used, per message type.
        nonincreasing_timestamps: scans whose log timestamp is not greater than the
            previous scan's (counted, never reordered).
        first_timestamp: log timestamp of the first scan, s (None before the first scan).
        last_timestamp: log timestamp of the last scan read, s.
        timestamps_vary: True once two scans with different log timestamps were read.
        odometry_interpolated: scans whose odometry was interpolated from ``ODOM`` messages.
    """

    lines: int = 0
    scans: int = 0
    bad_lines: int = 0
    bad_line_reasons: list[str] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    used: dict[str, int] = field(default_factory=dict)
    nonincreasing_timestamps: int = 0
    first_timestamp: float | None = None
    last_timestamp: float | None = None
    timestamps_vary: bool = False
    odometry_interpolated: int = 0

    @property
    def constant_timestamps(self) -> bool:
        """True when the log has at least two scans and all their timestamps are equal."""
        return self.scans >= 2 and not self.timestamps_vary

    def skip(self, kind: str) -> None:
        """Count one skipped line of message type ``kind``."""
        if kind not in self.skipped and len(self.skipped) >= MAX_SKIPPED_KINDS:
            kind = OTHER
        self.skipped[kind] = self.skipped.get(kind, 0) + 1

    def use(self, kind: str) -> None:
        """Count one used non-scan line of message type ``kind``."""
        self.used[kind] = self.used.get(kind, 0) + 1

    def bad(self, error: LogFormatError) -> None:
        """Count one malformed line (lenient mode) and keep its reason if among the first."""
        self.bad_lines += 1
        if len(self.bad_line_reasons) < MAX_BAD_LINE_REASONS:
            self.bad_line_reasons.append(str(error))

    def scan_timestamp(self, timestamp: float) -> None:
        """Record the log timestamp (s) of the next delivered scan."""
        if self.first_timestamp is None:
            self.first_timestamp = timestamp
        elif self.last_timestamp is not None:
            if not timestamp > self.last_timestamp:
                self.nonincreasing_timestamps += 1
            if timestamp != self.first_timestamp:
                self.timestamps_vary = True
        self.last_timestamp = timestamp
        self.scans += 1

    def as_dict(self) -> dict[str, Any]:
        """The statistics as a JSON-ready dictionary."""
        return {
            "lines": self.lines,
            "scans": self.scans,
            "bad_lines": self.bad_lines,
            "bad_line_reasons": list(self.bad_line_reasons),
            "skipped": dict(sorted(self.skipped.items())),
            "used": dict(sorted(self.used.items())),
            "nonincreasing_timestamps": self.nonincreasing_timestamps,
            "constant_timestamps": self.constant_timestamps,
            "odometry_interpolated": self.odometry_interpolated,
        }


@dataclass
class LogMeta:
    """What a log is.

    Attributes:
        format: ``"carmen"`` or ``"mines"``.
        path: the log's path as given.
        compressed: True for a gzip-compressed file (detected by its magic bytes).
        simulated: True when ``vorslam simulate`` wrote the log (its first line is
            ``# vorslam simulate ...``), so the pipeline can choose simulated-log defaults.
        sensor: ``"sick"`` or ``"urg04lx"``, from the first scan (None before it is known).
        scan_message: the message that carries the scans (``"FLASER"``, ``"ROBOTLASER1"``,
            ``"RAWLASER1"``, ...; ``"mines"`` for mines logs), None before it is known.
        params: the CARMEN ``PARAM`` values that were read (name -> value).
        notes: choices the reader made that a user should hear of (e.g. which odometry
            topic of a bag it read).
    """

    format: str
    path: str
    compressed: bool = False
    simulated: bool = False
    sensor: str | None = None
    scan_message: str | None = None
    params: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- readers


class LogReader:
    """Base of every log reader: an iterable of :class:`~vorslam.scan.Scan`.

    Each iteration reads the file from its start (a fresh :attr:`stats`; iterate one pass
    at a time); scans are produced one at a time from a generator, so memory does not
    grow with the log.
    ``Scan.index`` is the 0-based index of the scan among the scans of the log.
    """

    format_name: ClassVar[str] = ""

    def __init__(self, path: str | Path, options: LogOptions | None = None) -> None:
        self.path = Path(path)
        self.options = options if options is not None else LogOptions()
        self.stats = LogStats()
        self.meta = LogMeta(format=self.format_name, path=str(path),
                            compressed=is_gzip(self.path))
        self._inspect_head()

    def __iter__(self) -> Iterator[Scan]:
        self.stats = LogStats()
        return self._scans()

    def _scans(self) -> Iterator[Scan]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _inspect_head(self) -> None:
        """Fill :attr:`meta` from the first lines (cheap: reads only the head of the file)."""

    def expected_scans(self) -> int | None:
        """How many scans the log holds, counted without parsing them (an upper bound when
        malformed lines are skipped), or None when that is not known cheaply."""
        return None

    # helpers shared by the readers -------------------------------------------------

    def _error(self, line: int, reason: str) -> LogFormatError:
        return LogFormatError(str(self.path), line, reason)

    def _stamp(self, index: int, timestamp: float, stamp: str) -> tuple[float, str]:
        """The scan's ``(timestamp, stamp)``: the log's, or ``index * time_from_index``."""
        period = self.options.time_from_index
        if period is None:
            return timestamp, stamp
        text = repr(round(index * float(period), 9))
        return float(text), text


def is_gzip(path: Path) -> bool:
    """True when the file starts with the gzip magic bytes (whatever its name)."""
    try:
        with open(path, "rb") as raw:
            return raw.read(2) == GZIP_MAGIC
    except OSError:
        return False


def iter_lines(path: Path) -> Iterator[tuple[int, str]]:
    """``(line_number, text)`` for every line of a text file, gzip or not, 1-based.

    Streams the file. Bytes that are not UTF-8 are replaced (the line then fails to
    parse and is reported, instead of the whole file failing to decode). A missing or
    unreadable file, and a compressed stream that ends early, raise
    :class:`~vorslam.errors.LogFormatError`.
    """
    number = 0
    try:
        opener = gzip.open if is_gzip(path) else open
        with opener(path, "rb") as stream:
            for number, raw in enumerate(stream, start=1):  # noqa: B007 - used after the loop
                yield number, raw.decode("utf-8", errors="replace")
    except FileNotFoundError:
        raise LogFormatError(str(path), 0, "no such file") from None
    except IsADirectoryError:
        raise LogFormatError(str(path), 0, "is a directory, not a log file") from None
    except (EOFError, gzip.BadGzipFile, zlib.error) as error:
        raise LogFormatError(
            str(path), number + 1,
            f"the compressed file is damaged or truncated after line {number} ({error})",
        ) from None
    except OSError as error:
        raise LogFormatError(str(path), number, f"cannot read the file: {error}") from None


def count_line_starts(path: Path, word: str | None = None) -> int:
    """Lines of a text file (gzip or not) that start with ``word`` followed by a space, or
    every line that holds more than white space (``word`` None); bytes, not text: fast."""
    needle = b"\n" + word.encode("ascii") + b" " if word else None
    count = 0
    opener = gzip.open if is_gzip(path) else open
    try:
        with opener(path, "rb") as stream:
            tail = b"\n"
            while chunk := stream.read(1 << 20):
                block = tail + chunk
                if needle is None:
                    count += sum(1 for line in block.split(b"\n")[1:-1] if line.strip())
                    tail = b"\n" + block.rsplit(b"\n", 1)[-1]
                else:
                    count += block.count(needle)
                    tail = block[-len(needle) + 1:]
            if needle is None and tail.strip():
                count += 1
    except (OSError, EOFError, zlib.error):
        return count
    return count


def timestamp_warnings(stats: LogStats, restamped: bool = False) -> list[str]:
    """Warnings about the scans' log timestamps once a log was read (``vorslam run``):
    all equal, or not increasing; none when ``restamped`` (``--time-from-index``)."""
    if restamped or stats.scans < 2:
        return []
    if stats.constant_timestamps:
        return [f"all {stats.scans} scans have the same timestamp: durations and real-time "
                "factors are meaningless; use --time-from-index PERIOD"]
    bad = stats.nonincreasing_timestamps
    if bad:
        return [f"{bad} of {stats.scans - 1} scan timestamps do not increase (kept in "
                "order, not reordered); consider --time-from-index PERIOD"]
    return []


def token_problem(token: str) -> str:
    """Why ``token`` is not a finite number (for error messages)."""
    if token.lower() in _NON_FINITE_WORDS:
        return f"'{token}' is not a finite number"
    return f"'{token}' is not a number"


def parse_floats(tokens: list[str], start: int, stop: int, what: str) -> np.ndarray:
    """``tokens[start:stop]`` as a float64 array; raises ``ValueError(reason)`` if any is not
    a finite number (NaN, inf, underscores and non-ASCII digits are refused)."""
    chunk = tokens[start:stop]
    if _NUMBER_CHARS.fullmatch(" ".join(chunk)) is not None:
        try:
            values = np.array(chunk, dtype=float)
        except ValueError:
            values = None
        if values is not None and (values.size == 0 or np.isfinite(values).all()):
            return values
    for k, token in enumerate(chunk):
        ok = _NUMBER_CHARS.fullmatch(token) is not None
        if ok:
            try:
                ok = math.isfinite(float(token))
            except ValueError:
                ok = False
        if not ok:
            raise ValueError(f"{what} (field {start + k + 1}): {token_problem(token)}")
    raise ValueError(f"{what}: not numbers")  # pragma: no cover - unreachable


def parse_float(token: str, what: str, position: int) -> float:
    """One finite number; ``position`` is the 0-based field index (reported 1-based)."""
    if not _ok_number(token):
        raise ValueError(f"{what} (field {position + 1}): {token_problem(token)}")
    return float(token)


def parse_count(token: str, what: str, position: int) -> int:
    """A non-negative integer count field (digits only)."""
    if token.isascii() and token.isdigit():
        if len(token) > 15:
            raise ValueError(
                f"{what} (field {position + 1}) is implausibly large: '{token[:20]}...'")
        return int(token)
    raise ValueError(
        f"{what} (field {position + 1}) must be a non-negative integer, got '{token}'")


def _ok_number(token: str) -> bool:
    if _NUMBER_CHARS.fullmatch(token) is None:
        return False
    try:
        return math.isfinite(float(token))
    except ValueError:
        return False


def frozen(array: np.ndarray) -> np.ndarray:
    """``array`` made read-only (beam angles are shared between the scans of a layout)."""
    array.flags.writeable = False
    return array


# --------------------------------------------------------------------------- dispatch


_ROS2_SUFFIXES = (".db3", ".mcap")
_DETECT_LINES = 1000
_MINES_DETECT_LINES = 5


def detect_format(path: str | Path) -> str:
    """``"carmen"``, ``"mines"``, ``"rosbag1"`` (a file starting ``#ROSBAG`` or ``#ROSRECORD``)
    or ``"rosbag2"`` (a folder with ``metadata.yaml`` or ``.db3`` / ``.mcap`` files, or such a
    file); raises :class:`LogFormatError` for missing files and files that are none of the
    supported formats."""
    path = Path(path)
    if path.is_dir():
        if (path / "metadata.yaml").is_file() or any(
                p.suffix in _ROS2_SUFFIXES for p in path.iterdir()):
            return "rosbag2"
        raise LogFormatError(str(path), 0, "is a directory, not a log file")
    if not path.exists():
        raise LogFormatError(str(path), 0, "no such file")
    if path.suffix in _ROS2_SUFFIXES:
        return "rosbag2"
    try:
        with open(path, "rb") as raw:
            head = raw.read(len(ROSRECORD_MAGIC))
    except OSError as error:
        raise LogFormatError(str(path), 0, f"cannot read the file: {error}") from None
    if head.startswith(ROSBAG1_MAGIC) or head.startswith(ROSRECORD_MAGIC):
        return "rosbag1"

    from vorslam.io.carmen import is_carmen_keyword
    from vorslam.io.mines import looks_like_mines_line

    first_content: tuple[int, str] | None = None
    content_lines = 0
    for number, text in iter_lines(path):
        tokens = text.split()
        if not tokens:
            continue
        content_lines += 1
        if first_content is None:
            first_content = (number, tokens[0])
        if is_carmen_keyword(tokens[0]):
            return "carmen"
        # a mines log by one of its first lines, so a damaged first line is reported by
        # the reader with its line number instead of making the file unrecognisable
        if content_lines <= _MINES_DETECT_LINES and looks_like_mines_line(tokens):
            return "mines"
        if number >= _DETECT_LINES:
            break
    if first_content is None:
        raise LogFormatError(str(path), 0, "the file is empty: no laser scans")
    number, token = first_content
    raise LogFormatError(
        str(path), number,
        "not a recognised laser log: expected CARMEN messages (FLASER, ROBOTLASER1, "
        "RAWLASER1, ODOM, PARAM ...), a URG-04LX 'mines' line of 707 numbers, or a ROS bag; "
        f"the first line starts with '{token[:40]}'",
    )


def open_log(path: str | Path, options: LogOptions | None = None) -> LogReader:
    """A streaming reader for the log at ``path``, whatever its supported format.

    Args:
        path: a CARMEN log (``.clf``, ``.log``, ``.gfs.log``, gzip-compressed or not,
            recognised by content, not by name), a URG-04LX "mines" ``.dat`` log, or a ROS
            bag (ROS 1 ``.bag``, a ROS 2 bag folder or ``.db3`` / ``.mcap`` file; see
            :mod:`vorslam.io.rosbag`).
        options: how to read it (strict by default; see :class:`LogOptions`).

    Returns:
        A :class:`LogReader`; iterate it for the scans, then look at ``stats``.

    Raises:
        LogFormatError: the file is missing or not a supported log; for a ROS bag also an
            unreadable bag or topics that are missing or ambiguous. Malformed lines (bag
            messages) raise while iterating (strict mode).
        MissingDependencyError: a ROS bag without the optional package ``rosbags``.
    """
    options = options if options is not None else LogOptions()
    kind = detect_format(path)
    if kind in ("rosbag1", "rosbag2"):
        from vorslam.io.rosbag import RosbagReader

        return RosbagReader(path, options)
    if kind == "mines":
        from vorslam.io.mines import MinesReader

        return MinesReader(path, options)
    from vorslam.io.carmen import CarmenReader

    return CarmenReader(path, options)


def log_info(path: str | Path, options: LogOptions | None = None) -> dict[str, Any]:
    """Read a whole log and summarise it (the ``vorslam info`` keys of docs/method.md section 5).

    Returns a JSON-ready dictionary with: ``scans``; ``beams``, the most common beam
    count; ``beam_counts``, the other beam counts as ``{count: scans}`` (keys are strings);
    ``fov_deg``, first to last beam of the most common layout, ``(n - 1) * resolution``,
    degrees; ``resolution_deg``; ``duration_s``, last minus first scan timestamp (after
    ``time_from_index`` restamping, if asked); ``odometry``, True when scans carry odometry;
    ``bad_lines`` (malformed lines skipped under ``lenient``); and the extras ``format``,
    ``path``, ``sensor``, ``simulated``, ``scan_message``, ``max_range``, ``min_range``,
    ``laser_pose`` (of the first scan, m, m, rad), ``nonincreasing_timestamps``,
    ``constant_timestamps``, ``first_stamp``, ``last_stamp``, ``skipped`` (lines per
    message type), ``used``, ``lines``, ``bad_line_reasons``, ``params``,
    ``odometry_interpolated``, ``gps_fixes`` (the GPS fixes read: CARMEN GGA lines, a ROS
    bag's NavSatFix topic).
    """
    reader = open_log(path, options)
    beams: Counter[int] = Counter()
    span_rad: dict[int, float] = {}
    first: Scan | None = None
    last: Scan | None = None
    with_odometry = 0
    for scan in reader:
        n = scan.num_beams
        beams[n] += 1
        if n not in span_rad:
            span_rad[n] = float(abs(scan.angles[-1] - scan.angles[0])) if n > 1 else 0.0
        if first is None:
            first = scan
        last = scan
        with_odometry += scan.odometry is not None
    stats = reader.stats
    most_common = beams.most_common(1)[0][0] if beams else 0
    fov = span_rad.get(most_common, 0.0)
    info: dict[str, Any] = {
        "path": str(path),
        "format": reader.meta.format,
        "scan_message": reader.meta.scan_message,
        "sensor": reader.meta.sensor,
        "simulated": reader.meta.simulated,
        "scans": stats.scans,
        "beams": most_common,
        "beam_counts": {str(n): c for n, c in sorted(beams.items()) if n != most_common},
        "fov_deg": round(math.degrees(fov), 6),
        "resolution_deg": round(math.degrees(fov / (most_common - 1)), 9)
        if most_common > 1 else 0.0,
        "duration_s": round(last.timestamp - first.timestamp, 9) if first and last else 0.0,
        "odometry": with_odometry > 0,
        "scans_with_odometry": with_odometry,
        "bad_lines": stats.bad_lines,
        "max_range": first.max_range if first else None,
        "min_range": first.min_range if first else None,
        "laser_pose": [float(v) for v in first.laser_pose] if first else None,
        "nonincreasing_timestamps": stats.nonincreasing_timestamps,
        "constant_timestamps": stats.constant_timestamps,
        "first_stamp": first.stamp if first else None,
        "last_stamp": last.stamp if last else None,
        "lines": stats.lines,
        "skipped": dict(sorted(stats.skipped.items())),
        "used": dict(sorted(stats.used.items())),
        "odometry_interpolated": stats.odometry_interpolated,
        "params": dict(reader.meta.params),
        "bad_line_reasons": list(stats.bad_line_reasons),
        # CARMEN GGA lines and ROS NavSatFix messages, read with the scans
        "gps_fixes": len(reader.fixes) if hasattr(reader, "fixes") else 0,
    }
    return info
