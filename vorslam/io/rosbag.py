"""Reading ROS 1 and ROS 2 bags of ``sensor_msgs/LaserScan`` (and ``nav_msgs/Odometry``,
``sensor_msgs/NavSatFix``).

What reads, and how:

ROS 1 bags, format 2.0 (``#ROSBAG V2.0``)
    through rosbags' reader (:mod:`rosbags.rosbag1`). When that reader fails on a bag, the
    bag's records are walked here instead (``backend = "records"``): the connection and
    chunk-info records of the index section (at the bag header's ``index_pos``) give the
    topics and the chunk positions; each chunk (``none``, ``bz2`` or ``lz4``) is
    decompressed alone and its connection (op 0x07) and message (op 0x02) records are read
    in file order. The index-data records (op 0x04) are not needed, which is what makes the
    shared ``laser_scan_matcher_demo.bag`` readable: their data-length field says 20 bytes
    per entry while the entries have the standard 12, and rosbags 0.11.9 stops on an
    assertion. Without a readable index section (a bag whose recording was cut short, or a
    damaged index) the top-level records are walked from the start of the file.
ROS 1 bags, format 1.2 (``#ROSRECORD V1.2``, before ROS C-Turtle)
    by walking their records: message definitions (op 0x01: topic, md5, type) and message
    data (op 0x02: topic, type, time) one after the other, no chunks.
ROS 2 bags
    through :mod:`rosbags.rosbag2`: a folder with ``metadata.yaml`` and its sqlite3 ``.db3``
    or ``.mcap`` files, a folder holding a single ``.db3``/``.mcap`` file without
    ``metadata.yaml``, or a ``.db3``/``.mcap`` file on its own.

Messages are deserialised with rosbags' typestore: ROS 1 ones with the ROS 1 Noetic types
(a connection whose md5 differs from Noetic's ``LaserScan`` / ``Odometry`` is refused: its
layout would be misread), ROS 2 ones with the Humble types (both messages have the same
layout in every ROS 2 distribution). rosbags is the optional dependency ``bag``; without it
opening a bag raises :class:`~vorslam.errors.MissingDependencyError`.

A ``LaserScan`` becomes a :class:`~vorslam.scan.Scan`: beam ``i`` at ``angle_min + i *
angle_increment``; ``ranges`` as recorded (float32 widened to float64; NaN and inf, ROS's
codes for no return, stored as 0); ``valid`` where the range is finite, positive and within
``[range_min, max_range)`` with ``max_range`` = ``LogOptions.max_range`` if given, else the
message's ``range_max``; ``max_range`` / ``min_range`` accordingly; ``sensor`` ``"urg04lx"``
for the Hokuyo beam spacing (360°/1024) or a scan spanning more than 200° from first to last
beam, else ``"sick"`` (:func:`vorslam.io.carmen.sensor_from_layout`); the laser pose
``LogOptions.laser_pose`` or identity — **tf is not read**, so a laser mounted off the robot's
centre needs ``--laser-pose``. ``timestamp`` is the header stamp in seconds, or the bag's
receive time when the header stamp is zero; ``stamp`` writes that instant with all its
digits, ``"%d.%09d" % (sec, nanosec)``.

Topics: ``LogOptions.scan_topic`` names the ``LaserScan`` topic; by default the bag's only
one (several are an error that lists them). ``LogOptions.odom_topic`` names a
``nav_msgs/Odometry`` topic whose poses (x, y, and the yaw of the quaternion) are
interpolated at each scan's time, as the CARMEN reader does for ``RAWLASER`` + ``ODOM``;
by default the bag's only ``Odometry`` topic (said in ``meta.notes``), none when it has
several or none or for ``"none"``, and then ``Scan.odometry`` is None. Names match with or
without the leading ``/`` (ROS 1.2 bags record ``scan`` for ``/scan``).

GPS fixes: ``LogOptions.fix_topic`` names a ``sensor_msgs/NavSatFix`` topic, by default the
bag's only one (``"none"``: none). Its messages are fixes, not scans: collected while reading
(:attr:`RosbagReader.fixes`, complete after the last scan) or read alone by
:func:`read_rosbag_fixes`, as metres east and north of the first fix
(:func:`vorslam.fixes.local_east_north`), timed by the header stamp. A fix's sigma is the
square root of the larger of the east and north variances of ``position_covariance`` when
``position_covariance_type`` says it is known (1-3), else :data:`NAVSAT_SIGMA_BY_STATUS` of
its status. Messages with no fix (status below 0, ``STATUS_NO_FIX``) are skipped and
counted; the ROS 1 connection's md5 is checked as for the other two types.

Statistics (:class:`~vorslam.io.logs.LogStats`) count messages where text logs count lines:
``lines`` is the number of messages read (all topics), ``skipped`` the messages of other
topics per topic, ``used`` the odometry messages used, ``bad_lines`` the malformed messages
(and damaged chunks) skipped in lenient mode. Strict by default: a malformed message raises
:class:`~vorslam.errors.LogFormatError` ``(path, k, reason)`` where ``k`` is the message's
1-based position among all messages of the bag in the order they are read (rosbags: receive
time; the record walk: file order; the two agree for bags written by ``rosbag record``);
damage that is not one message (a chunk that does not decompress) is reported with the
position of the next message. Problems with the bag as a whole (unreadable, no such topic)
raise with line 0 when the reader is opened.

Streaming: messages are read one at a time (one decompressed ROS 1 chunk, typically 768 KB,
at a time); scans waiting for a later odometry message are held in a buffer of at most
:data:`~vorslam.io.carmen.MAX_PENDING_SCANS`.
"""

from __future__ import annotations

import bz2
import io
import math
import struct
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from vorslam.errors import LogFormatError, MissingDependencyError
from vorslam.fixes import Fixes
from vorslam.io.carmen import (
    MAX_PENDING_SCANS,
    fixes_from_gga,
    interpolate_odometry,
    sensor_from_layout,
)
from vorslam.io.logs import ROSBAG1_MAGIC, ROSRECORD_MAGIC, LogReader, frozen
from vorslam.io.options import LogOptions
from vorslam.scan import Scan

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOM_TYPE = "nav_msgs/msg/Odometry"
FIX_TYPE = "sensor_msgs/msg/NavSatFix"
NAVSAT_SIGMA_BY_STATUS = {0: 3.0, 1: 1.0, 2: 1.0}
"""m: standard deviation of a ``NavSatFix`` whose covariance is unknown, by its status (0 a
plain fix, 1 satellite-based augmentation, 2 ground-based augmentation: DGPS-grade, since
RTK drivers also report 2 only when told so): the CARMEN reader's values for GGA qualities
1 and 2 at HDOP 1 (:data:`vorslam.io.carmen.UERE_BY_QUALITY`)."""
BAG_V20_MAGIC = b"#ROSBAG V2.0\n"
RECORD_V12_MAGIC = b"#ROSRECORD V1.2\n"
ROS2_SUFFIXES = (".db3", ".mcap")
BACKENDS = ("rosbags", "records")
"""ROS 1 v2.0 bags: rosbags' reader, or the record walk of this module."""

CONVERT_HINT = (
    "with ROS 1 tools, 'rosbag reindex BAG' (an unindexed or damaged index) or 'rosbag fix "
    "BAG OUT.bag' (old formats) rewrites it; 'rosbags-convert --src BAG --dst DIR' converts a "
    "readable ROS 1 bag to ROS 2"
)

_OP_MSG_DEF = 0x01  # format 1.2 only
_OP_MSG_DATA = 0x02
_OP_BAG_HEADER = 0x03
_OP_INDEX_DATA = 0x04
_OP_CHUNK = 0x05
_OP_CHUNK_INFO = 0x06
_OP_CONNECTION = 0x07
_NS_PER_S = 1_000_000_000
_MAX_LISTED_TOPICS = 20
_ANGLE_CACHE_SIZE = 64
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_TIME = struct.Struct("<II")


# --------------------------------------------------------------------------- bag contents


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag.

    Attributes:
        name: the topic as the bag records it (``"/scan"``; ``"scan"`` in format 1.2).
        msgtype: the message type in ROS 2 spelling (``"sensor_msgs/msg/LaserScan"``).
        count: messages on the topic according to the bag's index, None when unknown.
        digest: the ROS 1 md5 of the message definition (None for ROS 2 bags).
    """

    name: str
    msgtype: str
    count: int | None = None
    digest: str | None = None


@dataclass(frozen=True)
class _Message:
    """One serialised message as a source reads it."""

    topic: str
    receive_ns: int
    data: bytes


@dataclass(frozen=True)
class _Damage:
    """Something a source could not read. ``message``: it was one message (it takes a
    message number); else a larger piece (a chunk, the rest of the bag)."""

    reason: str
    message: bool = False


class _RecordError(ValueError):
    """A ROS 1 record cannot be read (the reason says where, in bytes)."""


def _describe(error: BaseException) -> str:
    text = str(error)
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def _rosbags() -> Any:
    """The rosbags modules this reader uses, or :class:`MissingDependencyError`."""
    try:
        import rosbags.rosbag1
        import rosbags.rosbag2
        import rosbags.typesys
    except ImportError:
        raise MissingDependencyError("rosbags", "bag", "reading ROS bags") from None
    return rosbags


def normalise_msgtype(name: str) -> str:
    """A message type in ROS 2 spelling: ``"sensor_msgs/LaserScan"`` ->
    ``"sensor_msgs/msg/LaserScan"`` (names that already have three parts are kept)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _same_topic(a: str, b: str) -> bool:
    return a.strip("/") == b.strip("/")


# --------------------------------------------------------------------------- ROS 1 records


def _parse_fields(header: bytes, where: str) -> dict[str, bytes]:
    """``name=value`` fields of a record header (each prefixed by its uint32 length)."""
    fields: dict[str, bytes] = {}
    i = 0
    size = len(header)
    while i < size:
        if size - i < 4:
            raise _RecordError(f"{where}: the header ends inside a field length")
        (length,) = _U32.unpack_from(header, i)
        i += 4
        if length > size - i:
            raise _RecordError(f"{where}: a header field of {length} bytes runs past the "
                               f"header's end ({size - i} bytes left)")
        name, sep, value = header[i:i + length].partition(b"=")
        if not sep:
            raise _RecordError(f"{where}: a header field has no '='")
        try:
            key = name.decode("ascii")
        except UnicodeDecodeError:
            raise _RecordError(f"{where}: a header field name is not ASCII") from None
        fields[key] = value
        i += length
    return fields


def _read_record(stream: BinaryIO, end: int, what: str) -> tuple[dict[str, bytes], int, int]:
    """Read the header of the record at the stream's position (``end``: where the file or
    chunk ends). Returns ``(fields, data_pos, data_len)`` with the stream at ``data_pos``."""
    pos = stream.tell()
    where = f"{what} record at byte {pos}"
    if end - pos < 8:
        raise _RecordError(f"{where}: {end - pos} stray bytes where a record should start")
    (header_len,) = _U32.unpack(stream.read(4))
    if header_len > end - pos - 8:
        raise _RecordError(f"{where}: its header length {header_len} runs past the end "
                           f"({end - pos - 8} bytes left)")
    fields = _parse_fields(stream.read(header_len), where)
    (data_len,) = _U32.unpack(stream.read(4))
    data_pos = pos + 8 + header_len
    if data_len > end - data_pos:
        raise _RecordError(f"{where}: its data length {data_len} runs past the end "
                           f"({end - data_pos} bytes left)")
    return fields, data_pos, data_len


def _op(fields: dict[str, bytes], where: str) -> int:
    value = fields.get("op")
    if value is None or len(value) != 1:
        raise _RecordError(f"{where}: the record has no one-byte 'op' field")
    return value[0]


def _uint(fields: dict[str, bytes], name: str, where: str, size: int = 4) -> int:
    value = fields.get(name)
    if value is None or len(value) != size:
        raise _RecordError(f"{where}: field '{name}' missing or not {size} bytes")
    return int.from_bytes(value, "little")


def _text(fields: dict[str, bytes], name: str, where: str) -> str:
    value = fields.get(name)
    if value is None:
        raise _RecordError(f"{where}: field '{name}' missing")
    try:
        return value.decode("utf-8")
    except UnicodeDecodeError:
        raise _RecordError(f"{where}: field '{name}' is not UTF-8 text") from None


def _time_ns(value: bytes | None, where: str) -> int:
    if value is None or len(value) != 8:
        raise _RecordError(f"{where}: its 'time' field is missing or not 8 bytes")
    sec, nsec = _TIME.unpack(value)
    return sec * _NS_PER_S + nsec


def _decompress(compression: str, data: bytes, size: int, where: str) -> bytes:
    """A chunk's records, ``size`` bytes once decompressed (the bound keeps a damaged chunk
    from inflating without limit)."""
    try:
        if compression == "none":
            out = data
        elif compression == "bz2":
            out = bz2.BZ2Decompressor().decompress(data, max_length=size)
        elif compression == "lz4":
            import lz4.frame  # a dependency of rosbags

            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size)
        else:
            raise _RecordError(f"{where}: compression '{compression[:20]}' is not supported "
                               "(none, bz2 and lz4 are)")
    except _RecordError:
        raise
    except Exception as error:  # any failure of a decompressor on bad bytes
        raise _RecordError(f"{where}: the {compression} data do not decompress "
                           f"({_describe(error)})") from None
    if len(out) != size:
        raise _RecordError(f"{where}: the chunk holds {len(out)} bytes, its header says {size}")
    return out


@dataclass
class _Connection:
    topic: str
    msgtype: str
    digest: str | None


def _connection(fields: dict[str, bytes], data: bytes, where: str) -> tuple[int, _Connection]:
    """``(conn id, connection)`` of a connection record (op 0x07) and its data."""
    conn = _uint(fields, "conn", where)
    topic = _text(fields, "topic", where)
    details = _parse_fields(data, f"{where} (its data)")
    msgtype = normalise_msgtype(_text(details, "type", where))
    digest = _text(details, "md5sum", where) if "md5sum" in details else None
    return conn, _Connection(topic, msgtype, digest)


def _topics_of(connections: dict[int, _Connection],
               counts: dict[int, int] | None) -> dict[str, BagTopic]:
    topics: dict[str, BagTopic] = {}
    for conn, c in connections.items():
        count = None if counts is None else counts.get(conn, 0)
        known = topics.get(c.topic)
        if known is not None:
            # several connections (publishers) of one topic: add up their messages
            total = None if count is None or known.count is None else known.count + count
            msgtype = known.msgtype if known.msgtype == c.msgtype else "(several types)"
            topics[c.topic] = BagTopic(c.topic, msgtype, total, known.digest)
        else:
            topics[c.topic] = BagTopic(c.topic, c.msgtype, count, c.digest)
    return topics


class _Records20:
    """ROS 1 format 2.0 by its records (see the module docstring)."""

    kind = "rosbag1"
    encoding = "ros1"
    backend = "records"

    def __init__(self, path: Path) -> None:
        self.path = path
        self._tail_damage: str | None = None
        try:
            self.size = path.stat().st_size
            with open(path, "rb") as stream:
                self._open(stream)
        except _RecordError as error:
            raise LogFormatError(str(path), 0, str(error)) from None
        except OSError as error:
            raise LogFormatError(str(path), 0, f"cannot read the file: {error}") from None
        self.topics = _topics_of(self._connections, self._counts)

    def _open(self, stream: BinaryIO) -> None:
        if stream.read(len(BAG_V20_MAGIC)) != BAG_V20_MAGIC:
            raise _RecordError("not a ROS 1 bag of format 2.0 (no '#ROSBAG V2.0' line)")
        fields, data_pos, data_len = _read_record(stream, self.size, "bag header")
        where = f"bag header at byte {len(BAG_V20_MAGIC)}"
        if _op(fields, where) != _OP_BAG_HEADER:
            raise _RecordError(f"{where}: the first record is not the bag header")
        index_pos = _uint(fields, "index_pos", where, 8)
        conn_count = _uint(fields, "conn_count", where)
        chunk_count = _uint(fields, "chunk_count", where)
        self._first_record = data_pos + data_len
        try:
            self._read_index(stream, index_pos, conn_count, chunk_count)
            self.index_problem: str | None = None
        except _RecordError as error:
            self.index_problem = str(error)
            self._walk(stream)

    def _read_index(self, stream: BinaryIO, index_pos: int, conn_count: int,
                    chunk_count: int) -> None:
        """Connections and chunk positions from the index section at ``index_pos``."""
        if not self._first_record <= index_pos <= self.size:
            raise _RecordError(f"the bag header's index_pos {index_pos} is outside the file "
                               "(an unindexed bag)")
        stream.seek(index_pos)
        connections: dict[int, _Connection] = {}
        counts: dict[int, int] = {}
        chunks: list[int] = []
        while stream.tell() < self.size:
            fields, data_pos, data_len = _read_record(stream, self.size, "index")
            where = f"index record at byte {data_pos}"
            op = _op(fields, where)
            data = stream.read(data_len)
            if op == _OP_CONNECTION:
                conn, connection = _connection(fields, data, where)
                connections[conn] = connection
            elif op == _OP_CHUNK_INFO:
                if _uint(fields, "ver", where) != 1:
                    raise _RecordError(f"{where}: chunk-info version is not 1")
                chunk_pos = _uint(fields, "chunk_pos", where, 8)
                count = _uint(fields, "count", where)
                if not self._first_record <= chunk_pos < index_pos or data_len != 8 * count:
                    raise _RecordError(f"{where}: chunk position {chunk_pos} or its "
                                       f"{count} connection counts do not fit the bag")
                for k in range(count):
                    conn, n = struct.unpack_from("<II", data, 8 * k)
                    counts[conn] = counts.get(conn, 0) + n
                chunks.append(chunk_pos)
            else:
                raise _RecordError(f"{where}: op {op:#04x} in the index section")
        if len(connections) != conn_count or len(chunks) != chunk_count:
            raise _RecordError(
                f"the index section has {len(connections)} connections and {len(chunks)} "
                f"chunk infos, the bag header says {conn_count} and {chunk_count}")
        self._connections, self._counts, self._chunks = connections, counts, chunks

    def _walk(self, stream: BinaryIO) -> None:
        """Connections and chunk positions by walking the top-level records from the start
        (an unindexed bag); damage stops the walk and is reported after the last chunk."""
        connections: dict[int, _Connection] = {}
        chunks: list[int] = []
        stream.seek(self._first_record)
        try:
            while stream.tell() < self.size:
                pos = stream.tell()
                fields, data_pos, data_len = _read_record(stream, self.size, "top-level")
                where = f"record at byte {pos}"
                op = _op(fields, where)
                if op == _OP_CHUNK:
                    stream.seek(pos)
                    for inner, data, inner_where in self._chunk_records(stream):
                        if _op(inner, inner_where) == _OP_CONNECTION:
                            conn, connection = _connection(inner, data, inner_where)
                            connections[conn] = connection
                    chunks.append(pos)
                elif op == _OP_CONNECTION:
                    conn, connection = _connection(fields, stream.read(data_len), where)
                    connections[conn] = connection
                elif op in (_OP_INDEX_DATA, _OP_CHUNK_INFO):
                    pass
                else:
                    raise _RecordError(f"{where}: op {op:#04x} between chunks")
                stream.seek(data_pos + data_len)
        except _RecordError as error:
            if not chunks:
                raise _RecordError(f"{self.index_problem}; walking the records from the start "
                                   f"instead: {error}") from None
            self._tail_damage = f"{error} (the rest of the bag is lost)"
        self._connections, self._counts, self._chunks = connections, None, chunks

    def _chunk_records(self, stream: BinaryIO) -> Iterator[tuple[dict[str, bytes], bytes, str]]:
        """``(fields, data, where)`` of the records inside the chunk at the stream's position."""
        pos = stream.tell()
        fields, data_pos, data_len = _read_record(stream, self.size, "chunk")
        where = f"chunk at byte {pos}"
        if _op(fields, where) != _OP_CHUNK:
            raise _RecordError(f"{where}: not a chunk record")
        size = _uint(fields, "size", where)
        compression = _text(fields, "compression", where)
        records = _decompress(compression, stream.read(data_len), size, where)
        inner = io.BytesIO(records)
        while inner.tell() < size:
            at = inner.tell()
            record, inner_pos, inner_len = _read_record(inner, size, f"{where}: inner")
            yield record, records[inner_pos:inner_pos + inner_len], f"{where}, offset {at}"
            inner.seek(inner_pos + inner_len)

    def messages(self) -> Iterator[_Message | _Damage]:
        """The messages of every chunk, in file order."""
        connections = dict(self._connections)
        try:
            stream = open(self.path, "rb")
        except OSError as error:
            yield _Damage(f"cannot read the file: {error}")
            return
        with stream:
            for chunk_pos in self._chunks:
                stream.seek(chunk_pos)
                records = self._chunk_records(stream)
                while True:
                    try:
                        fields, data, where = next(records)
                        op = _op(fields, where)
                    except StopIteration:
                        break
                    except _RecordError as error:
                        yield _Damage(f"{error} (the rest of this chunk is lost)")
                        break
                    try:
                        if op == _OP_CONNECTION:
                            conn, connection = _connection(fields, data, where)
                            connections[conn] = connection
                        elif op == _OP_MSG_DATA:
                            conn = _uint(fields, "conn", where)
                            time_ns = _time_ns(fields.get("time"), where)
                            if conn not in connections:
                                raise _RecordError(f"{where}: message of unknown connection "
                                                   f"{conn}")
                            yield _Message(connections[conn].topic, time_ns, data)
                        else:
                            yield _Damage(f"{where}: op {op:#04x} inside a chunk (skipped)")
                    except _RecordError as error:
                        yield _Damage(str(error), message=op == _OP_MSG_DATA)
        if self._tail_damage is not None:
            yield _Damage(self._tail_damage)


class _Records12:
    """ROS 1 format 1.2 (``#ROSRECORD V1.2``) by its records."""

    kind = "rosbag1"
    encoding = "ros1"
    backend = "records"

    def __init__(self, path: Path) -> None:
        self.path = path
        self._tail_damage: str | None = None
        try:
            self.size = path.stat().st_size
            with open(path, "rb") as stream:
                self.topics = self._discover(stream)
        except _RecordError as error:
            raise LogFormatError(str(path), 0, str(error)) from None
        except OSError as error:
            raise LogFormatError(str(path), 0, f"cannot read the file: {error}") from None

    def _discover(self, stream: BinaryIO) -> dict[str, BagTopic]:
        """Topics and their message counts from the record headers (the data are skipped)."""
        if stream.read(len(RECORD_V12_MAGIC)) != RECORD_V12_MAGIC:
            raise _RecordError("not a ROS 1 bag of format 1.2 (no '#ROSRECORD V1.2' line)")
        types: dict[str, tuple[str, str | None]] = {}
        counts: dict[str, int] = {}
        records = 0
        try:
            while stream.tell() < self.size:
                where = f"record at byte {stream.tell()}"
                fields, data_pos, data_len = _read_record(stream, self.size, "top-level")
                op = _op(fields, where)
                records += 1
                if op in (_OP_MSG_DEF, _OP_MSG_DATA):
                    topic = _text(fields, "topic", where)
                    if "type" in fields:
                        digest = _text(fields, "md5", where) if "md5" in fields else None
                        types[topic] = (normalise_msgtype(_text(fields, "type", where)), digest)
                    if op == _OP_MSG_DATA:
                        counts[topic] = counts.get(topic, 0) + 1
                elif op not in (_OP_BAG_HEADER, _OP_INDEX_DATA):
                    raise _RecordError(f"{where}: op {op:#04x} is not a format 1.2 record")
                stream.seek(data_pos + data_len)
        except _RecordError as error:
            if records == 0:
                raise
            self._tail_damage = f"{error} (the rest of the bag is lost)"
        return {name: BagTopic(name, types[name][0] if name in types else "(unknown type)",
                               counts.get(name, 0), types[name][1] if name in types else None)
                for name in sorted(set(types) | set(counts))}

    def messages(self) -> Iterator[_Message | _Damage]:
        """The message-data records in file order."""
        try:
            stream = open(self.path, "rb")
        except OSError as error:
            yield _Damage(f"cannot read the file: {error}")
            return
        with stream:
            stream.seek(len(RECORD_V12_MAGIC))
            while stream.tell() < self.size:
                where = f"record at byte {stream.tell()}"
                try:
                    fields, data_pos, data_len = _read_record(stream, self.size, "top-level")
                    op = _op(fields, where)
                except _RecordError:
                    break  # the damage found when the bag was opened, reported below
                if op == _OP_MSG_DATA:
                    try:
                        topic = _text(fields, "topic", where)
                        sec = _uint(fields, "sec", where)
                        nsec = _uint(fields, "nsec", where)
                    except _RecordError as error:
                        yield _Damage(str(error), message=True)
                    else:
                        yield _Message(topic, sec * _NS_PER_S + nsec, stream.read(data_len))
                stream.seek(data_pos + data_len)
        if self._tail_damage is not None:
            yield _Damage(self._tail_damage)


# --------------------------------------------------------------------------- rosbags sources


class _RosbagsSource:
    """A bag read through one of rosbags' readers (``module``: ``rosbag1`` or ``rosbag2``)."""

    kind = ""
    encoding = ""
    backend = "rosbags"
    module = ""
    with_digest = False

    def __init__(self, path: Path) -> None:
        self.path = path
        reader = self._reader_class()(path)
        reader.open()
        try:
            self.topics = _rosbags_topics(reader, with_digest=self.with_digest)
        finally:
            reader.close()

    def _reader_class(self) -> Any:
        return getattr(_rosbags(), self.module).Reader

    def messages(self) -> Iterator[_Message | _Damage]:
        yield from _rosbags_messages(self._reader_class(), self.path)


class _Rosbags1(_RosbagsSource):
    """ROS 1 format 2.0 through :class:`rosbags.rosbag1.Reader`."""

    kind = "rosbag1"
    encoding = "ros1"
    module = "rosbag1"
    with_digest = True


class _Rosbags2(_RosbagsSource):
    """ROS 2 bags through :class:`rosbags.rosbag2.Reader`."""

    kind = "rosbag2"
    encoding = "cdr"
    module = "rosbag2"


def _rosbags_topics(reader: Any, with_digest: bool) -> dict[str, BagTopic]:
    """The topics of an open rosbags reader (``with_digest``: keep the ROS 1 md5)."""
    topics: dict[str, BagTopic] = {}
    for name, info in reader.topics.items():
        digest = info.connections[0].digest if with_digest and info.connections else None
        topics[name] = BagTopic(name, info.msgtype or "(several types)", int(info.msgcount),
                                digest or None)
    return topics


def _rosbags_messages(make_reader: Any, path: Path) -> Iterator[_Message | _Damage]:
    """Every message of a bag through a rosbags reader; a failure ends the stream with a
    :class:`_Damage` (rosbags cannot resume after one)."""
    try:
        reader = make_reader(path)
        reader.open()
    except Exception as error:  # rosbags raises many types on damaged bags
        yield _Damage(f"rosbags cannot open the bag again: {_describe(error)}")
        return
    try:
        messages = reader.messages()
        while True:
            try:
                connection, time_ns, data = next(messages)
            except StopIteration:
                return
            except Exception as error:  # as above, while reading
                yield _Damage(f"rosbags stops reading the bag here: {_describe(error)} "
                              "(the rest of the bag is lost)")
                return
            yield _Message(connection.topic, int(time_ns), bytes(data))
    finally:
        try:
            reader.close()
        except Exception:  # closing a reader that failed: nothing to add
            pass


def _open_source(path: Path, backend: str | None) -> Any:
    """The source that reads the bag at ``path`` (raises :class:`LogFormatError` with line 0
    when none can)."""
    if backend not in (None, *BACKENDS):
        raise ValueError(f"backend must be one of {BACKENDS} or None, got {backend!r}")
    _rosbags()
    if path.is_dir() or path.suffix in ROS2_SUFFIXES:
        return _open_ros2(path)
    try:
        with open(path, "rb") as raw:
            head = raw.read(len(RECORD_V12_MAGIC))
    except FileNotFoundError:
        raise LogFormatError(str(path), 0, "no such file") from None
    except OSError as error:
        raise LogFormatError(str(path), 0, f"cannot read the file: {error}") from None
    if head.startswith(RECORD_V12_MAGIC):
        return _Records12(path)
    if head.startswith(ROSRECORD_MAGIC):
        version = head[len(ROSRECORD_MAGIC):].split(b"\n")[0].decode("ascii", "replace")
        raise LogFormatError(str(path), 0, f"a ROS 1 bag of format '{version.strip()}', "
                                           f"which is not read (1.2 and 2.0 are); {CONVERT_HINT}")
    if not head.startswith(BAG_V20_MAGIC):
        first = head.split(b"\n")[0].decode("ascii", "replace")
        if head.startswith(ROSBAG1_MAGIC):
            raise LogFormatError(str(path), 0, f"a ROS 1 bag of format '{first[1:]}', which "
                                               f"is not read (1.2 and 2.0 are); {CONVERT_HINT}")
        raise LogFormatError(str(path), 0, "not a ROS bag: no '#ROSBAG V2.0' or "
                                           "'#ROSRECORD V1.2' line")
    if backend == "records":
        return _Records20(path)
    try:
        return _Rosbags1(path)
    except Exception as error:  # rosbags fails with many types (even asserts)
        if backend == "rosbags":
            raise LogFormatError(str(path), 0, f"rosbags cannot read the bag: "
                                               f"{_describe(error)}; {CONVERT_HINT}") from None
        primary = _describe(error)
    try:
        source = _Records20(path)
    except LogFormatError as own:
        raise LogFormatError(
            str(path), 0, f"rosbags cannot read the bag ({primary}) and neither can walking "
                          f"its records ({own.reason}); {CONVERT_HINT}") from None
    source.rosbags_problem = primary
    return source


def _open_ros2(path: Path) -> _Rosbags2:
    target = path
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        storage = sorted(p for p in path.iterdir() if p.suffix in ROS2_SUFFIXES)
        if len(storage) != 1:
            found = ", ".join(p.name for p in storage) or "none"
            raise LogFormatError(str(path), 0, "a ROS 2 bag folder needs its metadata.yaml, "
                                               "or a single .db3/.mcap file to read alone; "
                                               f"storage files found: {found}")
        target = storage[0]
    try:
        return _Rosbags2(target)
    except FileNotFoundError:
        raise LogFormatError(str(path), 0, "no such file") from None
    except Exception as error:  # rosbags, sqlite3 and yaml errors alike
        raise LogFormatError(str(path), 0,
                             f"cannot read the ROS 2 bag: {_describe(error)}") from None


# --------------------------------------------------------------------------- the reader


@dataclass
class _Pending:
    """A scan parsed from its message, waiting for its index (and maybe its odometry)."""

    number: int
    timestamp: float
    stamp: str
    angles: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    max_range: float
    min_range: float
    sensor: str
    odometry: np.ndarray | None = None


class RosbagReader(LogReader):
    """Streaming reader of a ROS 1 or ROS 2 bag (see the module docstring).

    Opening the reader reads the bag's topic list and chooses the scan and odometry topics:
    a bag that cannot be read, a topic that is not in the bag, or several ``LaserScan``
    topics without ``LogOptions.scan_topic`` raise :class:`~vorslam.errors.LogFormatError`
    (line 0) here, before any scan is read.

    Args:
        path: a ROS 1 ``.bag`` file, a ROS 2 bag folder, or a ``.db3`` / ``.mcap`` file.
        options: strict/lenient, topics, restamping, laser-pose and max-range overrides.
        backend: ROS 1 format 2.0 only: ``"rosbags"`` (rosbags' reader, no fallback),
            ``"records"`` (this module's record walk) or None (rosbags, and the record walk
            when rosbags fails).

    Attributes:
        topics: the bag's topics, name -> :class:`BagTopic`.
        scan_topic: the ``LaserScan`` topic read.
        odom_topic: the ``Odometry`` topic read, or None.
        fix_topic: the ``NavSatFix`` topic read, or None.
        backend: ``"rosbags"`` or ``"records"``: who reads the bag.
        rosbags_problem: why rosbags' reader was not used (None when it is).
    """

    format_name = "rosbag"

    def __init__(self, path: str | Path, options: LogOptions | None = None,
                 backend: str | None = None) -> None:
        self._backend_request = backend
        super().__init__(path, options)

    def _inspect_head(self) -> None:
        source = _open_source(self.path, self._backend_request)
        self._source = source
        self.meta.format = source.kind
        self.backend: str = source.backend
        self.rosbags_problem: str | None = getattr(source, "rosbags_problem", None)
        self.topics: dict[str, BagTopic] = dict(source.topics)
        self.scan_topic = self._choose_topic(self.options.scan_topic, SCAN_TYPE, "--scan-topic")
        self.odom_topic = self._default_topic(self.options.odom_topic, ODOM_TYPE,
                                              "--odom-topic", "odometry")
        self.fix_topic = self._default_topic(self.options.fix_topic, FIX_TYPE, "--fix-topic",
                                             "fixes")
        self._fixes: list[tuple[float, float, float, float]] = []
        self.meta.scan_message = self.scan_topic
        typesys = _rosbags().typesys
        if source.encoding == "ros1":
            self._typestore = typesys.get_typestore(typesys.Stores.ROS1_NOETIC)
            self._deserialize = self._typestore.deserialize_ros1
            for name in (self.scan_topic, self.odom_topic, self.fix_topic):
                if name is not None:
                    self._check_digest(self.topics[name])
        else:
            self._typestore = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
            self._deserialize = self._typestore.deserialize_cdr

    def expected_scans(self) -> int | None:
        """Messages on the scan topic, from the bag's index (:meth:`LogReader.expected_scans`)."""
        return self.topics[self.scan_topic].count

    # ------------------------------------------------------------------ topics

    def _default_topic(self, wanted: str | None, msgtype: str, option: str,
                       what: str) -> str | None:
        """An optional topic (odometry, fixes): the one asked for (``"none"``: without),
        else the bag's only one of ``msgtype``; the choice is told in :attr:`LogMeta.notes`."""
        if wanted is not None and wanted.lower() == "none":
            return None
        if wanted is not None:
            return self._choose_topic(wanted, msgtype, option)
        short = msgtype.replace("/msg/", "/")
        of_type = sorted(name for name, t in self.topics.items() if t.msgtype == msgtype)
        if len(of_type) == 1:
            self.meta.notes.append(f"{what} from {of_type[0]}, the bag's only {short} topic "
                                   f"({option} none: without)")
            return of_type[0]
        if of_type:
            self.meta.notes.append(f"no {what}: the bag has several {short} topics "
                                   f"({', '.join(of_type)}); choose one with {option}")
        return None

    def _topic_list(self) -> str:
        rows = [f"{t.name} ({t.msgtype}" + (f", {t.count} messages)" if t.count is not None
                                            else ")")
                for t in sorted(self.topics.values(), key=lambda t: t.name)]
        if len(rows) > _MAX_LISTED_TOPICS:
            rows = rows[:_MAX_LISTED_TOPICS] + [f"... {len(rows) - _MAX_LISTED_TOPICS} more"]
        return "; ".join(rows) if rows else "none"

    def _choose_topic(self, wanted: str | None, msgtype: str, option: str) -> str:
        of_type = sorted(name for name, t in self.topics.items() if t.msgtype == msgtype)
        short = msgtype.replace("/msg/", "/")
        if wanted is None:
            if len(of_type) == 1:
                return of_type[0]
            if not of_type:
                raise LogFormatError(str(self.path), 0, f"the bag has no {short} topic; its "
                                                        f"topics: {self._topic_list()}")
            raise LogFormatError(str(self.path), 0,
                                 f"the bag has several {short} topics ({', '.join(of_type)}): "
                                 f"choose one with {option}")
        name = wanted if wanted in self.topics else next(
            (n for n in sorted(self.topics) if _same_topic(n, wanted)), None)
        if name is None:
            raise LogFormatError(str(self.path), 0,
                                 f"no topic '{wanted}' in the bag ({option}); its {short} "
                                 f"topics: {', '.join(of_type) or 'none'}; all its topics: "
                                 f"{self._topic_list()}")
        if self.topics[name].msgtype != msgtype:
            raise LogFormatError(str(self.path), 0,
                                 f"topic '{name}' ({option}) carries "
                                 f"{self.topics[name].msgtype}, not {short}; its {short} "
                                 f"topics: {', '.join(of_type) or 'none'}")
        return name

    def _check_digest(self, topic: BagTopic) -> None:
        if topic.digest in (None, "", "*"):
            return
        expected = self._typestore.generate_msgdef(topic.msgtype)[1]
        if topic.digest != expected:
            raise LogFormatError(
                str(self.path), 0,
                f"topic '{topic.name}': its message definition (md5 {topic.digest[:40]}) is "
                f"not the {topic.msgtype.replace('/msg/', '/')} of ROS 1 (md5 {expected}), "
                "so its bytes would be misread")

    # ------------------------------------------------------------------ reading

    def _scans(self) -> Iterator[Scan]:
        stats = self.stats
        lenient = self.options.lenient
        self._odometry: deque[tuple[float, np.ndarray]] = deque(maxlen=2)
        self._pending: deque[_Pending] = deque()
        self._angle_cache: dict[tuple[float, float, int], np.ndarray] = {}
        self._next_index = 0
        number = 0
        for item in self._source.messages():
            stats.lines += 1
            try:
                if isinstance(item, _Damage):
                    number += bool(item.message)
                    raise self._damaged(number, item)
                number += 1
                if item.topic == self.scan_topic:
                    pending = self._parse_scan(number, item)
                    yield from self._queue(pending)
                elif item.topic == self.odom_topic:
                    timestamp, pose = self._parse_odometry(number, item)
                    stats.use(item.topic)
                    yield from self._odometry_arrived(timestamp, pose)
                elif item.topic == self.fix_topic:
                    self._fix_arrived(number, item)
                else:
                    stats.skip(item.topic)
            except LogFormatError as error:
                if not lenient:
                    raise
                stats.bad(error)
        while self._pending:
            yield self._emit_pending(self._pending.popleft())

    @property
    def fixes(self) -> Fixes:
        """The GPS fixes read so far (complete after the last scan), in metres east and
        north of the first fix (:func:`vorslam.io.carmen.fixes_from_gga`)."""
        return fixes_from_gga(self._fixes, str(self.path))

    def read_fixes(self) -> Fixes:
        """Read the bag for its fixes alone (no scan is parsed; strict or lenient as the
        options say; no pass at all without a fix topic) and return them as :attr:`fixes`
        does."""
        self._fixes = []
        if self.fix_topic is None:
            return self.fixes
        number = 0
        for item in self._source.messages():
            try:
                if isinstance(item, _Damage):
                    number += bool(item.message)
                    raise self._damaged(number, item)
                number += 1
                if item.topic == self.fix_topic:
                    self._fix_arrived(number, item)
            except LogFormatError:
                if not self.options.lenient:
                    raise
        return self.fixes

    def _fix_arrived(self, number: int, item: _Message) -> None:
        fix = self._parse_fix(number, item)
        if fix is None:
            self.stats.skip(item.topic)
            return
        if self._fixes and not fix[0] > self._fixes[-1][0]:
            raise self._bad(number, item, f"the fix's stamp {fix[0]!r} is not after the "
                                          f"previous fix's {self._fixes[-1][0]!r} (fixes "
                                          "must be in time order)")
        self._fixes.append(fix)
        self.stats.use(item.topic)

    def _parse_fix(self, number: int, item: _Message) -> tuple[float, float, float, float] | None:
        """``(timestamp, latitude, longitude, sigma)`` (s, degrees, degrees, m) of a
        ``NavSatFix``, or None when it has no fix (see the module docstring)."""
        msg = self._message(number, item, FIX_TYPE)
        status = int(msg.status.status)
        if status < 0:
            return None
        if status not in NAVSAT_SIGMA_BY_STATUS:
            raise self._bad(number, item, f"status {status} is not a NavSatStatus (-1 no fix, "
                                          "0 fix, 1 SBAS, 2 GBAS)")
        latitude, longitude = float(msg.latitude), float(msg.longitude)
        if not (math.isfinite(latitude) and math.isfinite(longitude)
                and abs(latitude) <= 90.0 and abs(longitude) <= 180.0):
            raise self._bad(number, item, f"latitude {latitude!r} and longitude {longitude!r} "
                                          "must be finite degrees within +-90 and +-180")
        kind = int(msg.position_covariance_type)
        if kind == 0:
            sigma = NAVSAT_SIGMA_BY_STATUS[status]
        elif kind in (1, 2, 3):
            covariance = np.asarray(msg.position_covariance, dtype=float)
            variance = max(float(covariance[0]), float(covariance[4]))
            if not (math.isfinite(variance) and variance > 0.0):
                raise self._bad(number, item, f"position_covariance_type {kind} says the "
                                              "covariance is known, but its east and north "
                                              f"variances ({covariance[0]!r}, "
                                              f"{covariance[4]!r}) are not > 0")
            sigma = math.sqrt(variance)
        else:
            raise self._bad(number, item, f"position_covariance_type {kind} is not 0-3")
        timestamp, _ = self._time(number, item, msg.header)
        return timestamp, latitude, longitude, sigma

    def _message(self, number: int, item: _Message, msgtype: str) -> Any:
        try:
            return self._deserialize(item.data, msgtype)
        except Exception as error:  # the deserialiser fails in many ways on bad bytes
            raise self._bad(number, item, f"cannot deserialise the "
                                          f"{msgtype.replace('/msg/', '/')}: "
                                          f"{_describe(error)}") from None

    def _damaged(self, number: int, item: _Damage) -> LogFormatError:
        """The error of damage found after ``number`` messages (counting the damaged one
        when it is a message)."""
        if item.message:
            return LogFormatError(str(self.path), number,
                                  f"message {number} of the bag: {item.reason}")
        return LogFormatError(str(self.path), number + 1,
                              f"before message {number + 1} of the bag: {item.reason}")

    def _bad(self, number: int, item: _Message, reason: str) -> LogFormatError:
        return LogFormatError(str(self.path), number,
                              f"message {number} of the bag, topic {item.topic}: {reason}")

    def _time(self, number: int, item: _Message, header: Any) -> tuple[float, str]:
        """``(timestamp, stamp)`` of the header stamp, or of the receive time if it is zero."""
        sec, nsec = int(header.stamp.sec), int(header.stamp.nanosec)
        if sec == 0 and nsec == 0:
            sec, nsec = divmod(item.receive_ns, _NS_PER_S)
        if sec < 0 or not 0 <= nsec < _NS_PER_S:
            raise self._bad(number, item, f"header stamp {sec} s {nsec} ns is not a time "
                                          "(negative, or nanoseconds beyond 10^9)")
        stamp = f"{sec}.{nsec:09d}"
        return float(stamp), stamp

    def _parse_scan(self, number: int, item: _Message) -> _Pending:
        msg = self._message(number, item, SCAN_TYPE)
        ranges = np.asarray(msg.ranges, dtype=float)
        n = ranges.size
        if n == 0:
            raise self._bad(number, item, "the LaserScan has no ranges")
        angle_min, step = float(msg.angle_min), float(msg.angle_increment)
        if not (math.isfinite(angle_min) and math.isfinite(step)) or (n > 1 and step == 0.0):
            raise self._bad(number, item, f"angle_min {angle_min!r} and angle_increment "
                                          f"{step!r} must be finite, the increment non-zero")
        range_min = float(msg.range_min)
        override = self.options.max_range
        max_range = float(override) if override is not None else float(msg.range_max)
        if not (math.isfinite(max_range) and math.isfinite(range_min)
                and 0.0 <= range_min < max_range):
            raise self._bad(number, item, f"range_min {range_min!r} and range_max "
                                          f"{max_range!r} must be finite with "
                                          "0 <= range_min < range_max (or use --max-range)")
        timestamp, stamp = self._time(number, item, msg.header)
        finite = np.isfinite(ranges)
        valid = finite & (ranges > 0.0) & (ranges >= range_min) & (ranges < max_range)
        ranges = np.where(finite, ranges, 0.0)
        key = (angle_min, step, n)
        angles = self._angle_cache.get(key)
        if angles is None:
            if len(self._angle_cache) >= _ANGLE_CACHE_SIZE:
                self._angle_cache.clear()
            angles = frozen(angle_min + step * np.arange(n, dtype=float))
            self._angle_cache[key] = angles
        sensor = sensor_from_layout(step, n)
        return _Pending(number=number, timestamp=timestamp, stamp=stamp, angles=angles,
                        ranges=ranges, valid=valid, max_range=max_range, min_range=range_min,
                        sensor=sensor)

    def _parse_odometry(self, number: int, item: _Message) -> tuple[float, np.ndarray]:
        msg = self._message(number, item, ODOM_TYPE)
        position, q = msg.pose.pose.position, msg.pose.pose.orientation
        x, y = float(position.x), float(position.y)
        qx, qy, qz, qw = float(q.x), float(q.y), float(q.z), float(q.w)
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(norm) and norm > 1e-9):
            raise self._bad(number, item, f"the pose ({x!r}, {y!r}) or its quaternion "
                                          f"({qx!r}, {qy!r}, {qz!r}, {qw!r}) is not finite "
                                          "and non-zero")
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        timestamp, _ = self._time(number, item, msg.header)
        return timestamp, np.array([x, y, yaw])

    # ------------------------------------------------------------------ odometry pairing

    def _queue(self, pending: _Pending) -> Iterator[Scan]:
        if self.odom_topic is None:
            yield self._emit(pending)
            return
        if not self._pending and self._odometry and pending.timestamp <= self._odometry[-1][0]:
            yield self._emit_pending(pending)
            return
        self._pending.append(pending)
        while len(self._pending) > MAX_PENDING_SCANS:
            yield self._emit_pending(self._pending.popleft())

    def _odometry_arrived(self, timestamp: float, pose: np.ndarray) -> Iterator[Scan]:
        self._odometry.append((timestamp, pose))
        while self._pending and self._pending[0].timestamp <= timestamp:
            yield self._emit_pending(self._pending.popleft())

    def _emit_pending(self, pending: _Pending) -> Scan:
        if self._odometry:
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
        laser_pose = self.options.laser_pose_array()
        return Scan(
            index=index, timestamp=timestamp, stamp=stamp, angles=pending.angles,
            ranges=pending.ranges, valid=pending.valid, odometry=pending.odometry,
            laser_pose=np.zeros(3) if laser_pose is None else laser_pose,
            max_range=pending.max_range, min_range=pending.min_range, sensor=pending.sensor,
        )


def read_rosbag_fixes(path: str | Path, options: LogOptions | None = None) -> Fixes:
    """The GPS fixes of a ROS bag's ``NavSatFix`` topic (one pass that parses nothing else),
    in metres east and north of the first fix; empty when the bag has no such topic.

    Raises:
        LogFormatError: as :class:`RosbagReader` (a malformed fix message is ``path:k:
            reason``; lenient options skip it).
    """
    return RosbagReader(path, options).read_fixes()
