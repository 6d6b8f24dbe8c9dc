"""ROS bag reader: the shared demo bags against an independent decoding of their raw bytes,
round trips through rosbags' own writers (ROS 1 with every chunk compression, ROS 2 sqlite3
and mcap; LaserScan + Odometry, odometry interpolated at the scan times against the
analytic motion; NavSatFix fixes to local metres with their sigmas), both ROS 1 back ends
agreeing, topic choice and its errors, strict and
lenient handling of malformed messages, the missing-dependency error, byte-mutation
fuzzing (only ``LogFormatError``), and ``vorslam info`` on the demo bag."""

from __future__ import annotations

import json
import math
import re
import struct
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vorslam.cli.main import main
from vorslam.errors import LogFormatError, MissingDependencyError
from vorslam.fixes import local_east_north
from vorslam.geometry import wrap_angle
from vorslam.io import LogOptions, detect_format, open_log
from vorslam.io.fixes import read_log_fixes
from vorslam.io.logs import log_info
from vorslam.io.rosbag import NAVSAT_SIGMA_BY_STATUS, RosbagReader, read_rosbag_fixes

rosbags = pytest.importorskip("rosbags", reason="ROS bags need the optional package rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

DEMO = "ccny-scan-tools-bags/laser_scan_matcher_demo.bag"
SPARSIFIER = "ccny-scan-tools-bags/laser_scan_sparsifier_demo.bag"
SCAN = "sensor_msgs/msg/LaserScan"
ODOM = "nav_msgs/msg/Odometry"
STRING = "std_msgs/msg/String"
NAVSAT = "sensor_msgs/msg/NavSatFix"
NS = 1_000_000_000

TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)

T0 = 1000  # s: start of the synthetic bags
SCAN_OFFSET = 0.013  # s: scans are not in step with the odometry
SCAN_DELAY_NS = 20_000_000  # receive time after the header stamp
ODOM_DELAY_NS = 5_000_000
ODOM_RATE = 50.0
NUM_SCANS = 10
NUM_BEAMS = 24
ZERO_STAMP_SCAN = 4  # this scan's header stamp is zero: the receive time stands in


def motion(t: float) -> np.ndarray:
    """The robot's analytic odometry pose at time ``t`` (s): constant velocities, so the
    reader's linear interpolation is exact; the heading crosses +-pi at t = T0 + 0.38."""
    tau = t - T0
    return np.array([0.5 * tau, 1.0 - 0.2 * tau, wrap_angle(2.8 + 0.9 * tau)])


# --------------------------------------------------------------------------- writing bags


def _time(ts, t_ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=t_ns // NS, nanosec=t_ns % NS)


def _header(ts, t_ns: int, frame: str):
    fields = {"stamp": _time(ts, t_ns), "frame_id": frame}
    if ts is TS1:
        fields["seq"] = 0
    return ts.types["std_msgs/msg/Header"](**fields)


def scan_message(ts, stamp_ns: int, ranges: np.ndarray, angle_min: float = -1.2,
                 step: float = 0.1, range_min: float = 0.1, range_max: float = 10.0):
    return ts.types[SCAN](
        header=_header(ts, stamp_ns, "laser"), angle_min=angle_min,
        angle_max=angle_min + step * (len(ranges) - 1), angle_increment=step,
        time_increment=0.0, scan_time=0.1, range_min=range_min, range_max=range_max,
        ranges=np.asarray(ranges, dtype=np.float32), intensities=np.zeros(0, np.float32))


def odom_message(ts, stamp_ns: int, pose: np.ndarray):
    t = ts.types
    vector = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return t[ODOM](
        header=_header(ts, stamp_ns, "odom"), child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=pose[0], y=pose[1], z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=math.sin(pose[2] / 2), w=math.cos(pose[2] / 2))),
            covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=vector, angular=vector),
            covariance=np.zeros(36)))


def scan_ranges(k: int) -> np.ndarray:
    """Scan k's ranges: fixed edge cases first (below range_min, at range_max, just under
    it, inf, NaN), then seeded random ranges."""
    rng = np.random.default_rng(100 + k)
    ranges = rng.uniform(0.2, 9.0, NUM_BEAMS)
    ranges[:5] = [0.05, 10.0, 9.99, np.inf, np.nan]
    return ranges.astype(np.float32)


def synthetic_messages(ts, extra_topics: bool = False) -> list[tuple[str, str, int, object]]:
    """``(topic, type, receive_ns, message)`` of a bag with ``/scan`` at 10 Hz and ``/odom``
    at 50 Hz (the motion above), sorted by receive time; optionally ``/scan_rear`` and a
    ``/chatter`` string topic too."""
    out = []
    for j in range(int(ODOM_RATE) + 1):
        stamp = T0 * NS + j * NS // int(ODOM_RATE)
        out.append(("/odom", ODOM, stamp + ODOM_DELAY_NS,
                    odom_message(ts, stamp, motion(stamp / NS))))
    for k in range(NUM_SCANS):
        stamp = T0 * NS + round((SCAN_OFFSET + 0.1 * k) * NS)
        header = 0 if k == ZERO_STAMP_SCAN else stamp
        out.append(("/scan", SCAN, stamp + SCAN_DELAY_NS, scan_message(ts, header,
                                                                       scan_ranges(k))))
        if extra_topics:
            out.append(("/scan_rear", SCAN, stamp + SCAN_DELAY_NS + 1,
                        scan_message(ts, stamp, scan_ranges(k)[::-1].copy())))
            out.append(("/chatter", STRING, stamp + SCAN_DELAY_NS + 2,
                        ts.types[STRING](data=f"hello {k}")))
    return sorted(out, key=lambda m: m[2])


def write_ros1(path: Path, messages, compression: str = "none",
               raw: dict[int, bytes] | None = None) -> Path:
    """A ROS 1 bag (format 2.0) by rosbags' writer; ``raw`` replaces the bytes of the
    messages at those 0-based positions."""
    writer = Writer1(path)
    if compression != "none":
        writer.set_compression(getattr(Writer1.CompressionFormat, compression.upper()))
    with writer:
        connections = {}
        for k, (topic, msgtype, receive_ns, message) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=TS1)
            data = (raw or {}).get(k)
            if data is None:
                data = TS1.serialize_ros1(message, msgtype)
            writer.write(connections[topic], receive_ns, data)
    return path


def write_ros2(path: Path, messages, storage: str = "sqlite3") -> Path:
    """A ROS 2 bag folder by rosbags' writer (``storage``: ``sqlite3`` or ``mcap``)."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        connections = {}
        for topic, msgtype, receive_ns, message in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=TS2)
            writer.write(connections[topic], receive_ns, TS2.serialize_cdr(message, msgtype))
    return path


@pytest.fixture(scope="module")
def ros1_bag(tmp_path_factory) -> Path:
    return write_ros1(tmp_path_factory.mktemp("ros1") / "synthetic.bag",
                      synthetic_messages(TS1))


def navsat_message(ts, stamp_ns: int, latitude: float, longitude: float, status: int = 0,
                   covariance_type: int = 0, variances: tuple[float, float] = (0.0, 0.0)):
    covariance = np.zeros(9)
    covariance[0], covariance[4] = variances
    return ts.types[NAVSAT](
        header=_header(ts, stamp_ns, "gps"),
        status=ts.types["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
        latitude=latitude, longitude=longitude, altitude=250.0,
        position_covariance=covariance, position_covariance_type=covariance_type)


FIX_ORIGIN = (48.0123, 7.8345)  # degrees: where the synthetic fixes start
FIX_RATE = 5.0  # Hz


def fix_rows() -> list[tuple[int, float, float, int, int, tuple[float, float]]]:
    """``(stamp_ns, latitude, longitude, status, covariance_type, (var_e, var_n))`` of the
    synthetic fixes: a track north-east at about 1 m/s; every covariance type, every status
    (one no-fix, whose position is NaN as drivers write it)."""
    rows = []
    for j in range(6):
        stamp = T0 * NS + j * NS // int(FIX_RATE) + 7_000_000
        latitude = FIX_ORIGIN[0] + j * 2e-6
        longitude = FIX_ORIGIN[1] + j * 3e-6
        status, kind, variances = [(0, 2, (0.04, 0.09)), (1, 0, (0.0, 0.0)),
                                   (-1, 0, (0.0, 0.0)), (2, 3, (0.0004, 0.0001)),
                                   (0, 1, (4.0, 1.0)), (2, 0, (0.0, 0.0))][j]
        if status < 0:
            latitude = longitude = math.nan
        rows.append((stamp, latitude, longitude, status, kind, variances))
    return rows


def messages_with_fixes(ts) -> list[tuple[str, str, int, object]]:
    """:func:`synthetic_messages` with a ``/fix`` NavSatFix topic (:func:`fix_rows`)."""
    fixes = [("/fix", NAVSAT, stamp + 3_000_000,
              navsat_message(ts, stamp, lat, lon, status, kind, variances))
             for stamp, lat, lon, status, kind, variances in fix_rows()]
    return sorted(synthetic_messages(ts) + fixes, key=lambda m: m[2])


# --------------------------------------------------------------------------- independent decoding


def _fields(header: bytes) -> dict[str, bytes]:
    out, i = {}, 0
    while i < len(header):
        (n,) = struct.unpack_from("<I", header, i)
        name, _, value = header[i + 4:i + 4 + n].partition(b"=")
        out[name.decode()] = value
        i += 4 + n
    return out


def _records(buf: bytes, pos: int, end: int):
    """``(fields, data)`` of consecutive ROS bag records in ``buf[pos:end]``."""
    while pos < end:
        (hlen,) = struct.unpack_from("<I", buf, pos)
        fields = _fields(buf[pos + 4:pos + 4 + hlen])
        (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
        start = pos + 8 + hlen
        yield fields, buf[start:start + dlen]
        pos = start + dlen


def decode_laser_scan_ros1(data: bytes) -> dict:
    """A ROS 1 ``sensor_msgs/LaserScan`` decoded by hand from its wire layout (uint32 seq,
    time stamp, string frame_id, seven float32, float32[] ranges, float32[] intensities)."""
    _seq, sec, nsec, frame_len = struct.unpack_from("<IIII", data, 0)
    pos = 16 + frame_len
    (angle_min, _angle_max, step, _ti, _st, range_min, range_max) = struct.unpack_from(
        "<7f", data, pos)
    (n,) = struct.unpack_from("<I", data, pos + 28)
    ranges = np.frombuffer(data, dtype="<f4", count=n, offset=pos + 32)
    return {"sec": sec, "nsec": nsec, "angle_min": angle_min, "step": step,
            "range_min": range_min, "range_max": range_max, "ranges": ranges}


def demo_chunk_messages(path: Path) -> list[bytes]:
    """The raw LaserScan messages of the demo bag's first chunk (uncompressed), found by
    walking its records from the start of the file, without the reader or rosbags."""
    buf = path.read_bytes()
    assert buf.startswith(b"#ROSBAG V2.0\n")
    records = _records(buf, 13, len(buf))
    header, _ = next(records)
    assert header["op"] == b"\x03"
    chunk, data = next(records)
    assert chunk["op"] == b"\x05" and chunk["compression"] == b"none"
    return [d for f, d in _records(data, 0, len(data)) if f["op"] == b"\x02"]


def sparsifier_messages(path: Path) -> list[bytes]:
    """The raw message data of the format 1.2 bag, walking its records by hand."""
    buf = path.read_bytes()
    magic = b"#ROSRECORD V1.2\n"
    assert buf.startswith(magic)
    return [d for f, d in _records(buf, len(magic), len(buf)) if f["op"] == b"\x02"]


def expected_valid(decoded: dict) -> np.ndarray:
    r = decoded["ranges"].astype(float)
    with np.errstate(invalid="ignore"):
        return (np.isfinite(r) & (r > 0) & (r >= decoded["range_min"])
                & (r < decoded["range_max"]))


# --------------------------------------------------------------------------- the shared bags


@pytest.mark.data
def test_demo_bag(shared_data: Path) -> None:
    path = shared_data / DEMO
    assert detect_format(path) == "rosbag1"
    reader = open_log(path)
    assert isinstance(reader, RosbagReader)
    # rosbags 0.11.9 fails on the demo bag's index records: our record walk reads it
    assert reader.backend == "records" and reader.rosbags_problem
    scans = list(reader)
    assert len(scans) == 360 == reader.stats.scans == reader.stats.lines
    assert {s.num_beams for s in scans} == {681}
    assert all(s.odometry is None for s in scans)
    assert all(s.sensor == "urg04lx" for s in scans)
    fov = math.degrees(scans[0].angles[-1] - scans[0].angles[0])
    assert fov == pytest.approx(239.0625, abs=0.01)  # 680 steps of pi/512
    times = np.array([s.timestamp for s in scans])
    assert (np.diff(times) > 0).all()
    assert np.median(np.diff(times)) == pytest.approx(0.1, abs=0.002)
    assert [s.index for s in scans] == list(range(360))

    raw = demo_chunk_messages(path)
    assert len(raw) == 278  # the first chunk; the second holds the other 82
    for k in (0, 1, 2, 277):
        decoded = decode_laser_scan_ros1(raw[k])
        by_rosbags = TS1.deserialize_ros1(raw[k], SCAN)
        np.testing.assert_array_equal(decoded["ranges"], by_rosbags.ranges)
        scan = scans[k]
        np.testing.assert_array_equal(scan.ranges, decoded["ranges"].astype(float))
        np.testing.assert_array_equal(scan.valid, expected_valid(decoded))
        assert scan.stamp == f"{decoded['sec']}.{decoded['nsec']:09d}"
        assert scan.angles[0] == decoded["angle_min"]
        assert scan.angles[10] == decoded["angle_min"] + 10 * decoded["step"]
        assert scan.max_range == decoded["range_max"] and scan.min_range == decoded["range_min"]
    assert 0 < scans[0].valid.sum() < 681


@pytest.mark.data
def test_demo_bag_with_rosbags_alone_is_a_clear_error(shared_data: Path) -> None:
    with pytest.raises(LogFormatError, match="rosbags cannot read the bag.*rosbag reindex"):
        RosbagReader(shared_data / DEMO, backend="rosbags")


@pytest.mark.data
def test_format_1_2_bag(shared_data: Path) -> None:
    path = shared_data / SPARSIFIER
    reader = open_log(path)
    scans = list(reader)
    assert reader.meta.format == "rosbag1" and reader.scan_topic == "scan"
    assert len(scans) == 123
    raw = sparsifier_messages(path)
    assert len(raw) == 123
    for k in (0, 61, 122):
        decoded = decode_laser_scan_ros1(raw[k])
        np.testing.assert_array_equal(scans[k].ranges, decoded["ranges"].astype(float))
        np.testing.assert_array_equal(scans[k].valid, expected_valid(decoded))
        assert scans[k].stamp == f"{decoded['sec']}.{decoded['nsec']:09d}"
    assert (np.diff([s.timestamp for s in scans]) > 0).all()
    # "/scan" names the same topic as the 1.2 bag's "scan"
    assert len(list(open_log(path, LogOptions(scan_topic="/scan")))) == 123


@pytest.mark.data
def test_vorslam_info_on_the_demo_bag(shared_data: Path, capsys) -> None:
    assert main(["info", str(shared_data / DEMO), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["scans"] == 360 and info["beams"] == 681 and info["beam_counts"] == {}
    assert info["fov_deg"] == pytest.approx(239.0625, abs=0.01)
    assert info["duration_s"] / (info["scans"] - 1) == pytest.approx(0.1, abs=0.002)
    assert info["odometry"] is False and info["bad_lines"] == 0
    assert info["format"] == "rosbag1" and info["scan_message"] == "/scan"
    assert info["sensor"] == "urg04lx" and info["nonincreasing_timestamps"] == 0
    assert info["first_stamp"] == "1282836370.970876375"


# --------------------------------------------------------------------------- round trips


def check_round_trip(reader: RosbagReader, with_odometry: bool) -> None:
    """The scans of a bag of :func:`synthetic_messages`: exact ranges, times, validity and,
    with odometry, the analytic pose at each scan time."""
    scans = list(reader)
    assert len(scans) == NUM_SCANS
    for k, scan in enumerate(scans):
        stamp_ns = T0 * NS + round((SCAN_OFFSET + 0.1 * k) * NS)
        if k == ZERO_STAMP_SCAN:
            stamp_ns += SCAN_DELAY_NS  # the receive time
        sec, nsec = divmod(stamp_ns, NS)
        assert scan.stamp == f"{sec}.{nsec:09d}"
        assert scan.timestamp == float(scan.stamp)
        ranges = scan_ranges(k).astype(float)
        finite = np.isfinite(ranges)
        np.testing.assert_array_equal(scan.ranges[finite], ranges[finite])
        assert (scan.ranges[~finite] == 0).all()
        np.testing.assert_array_equal(scan.valid[:5], [False, False, True, False, False])
        with np.errstate(invalid="ignore"):
            np.testing.assert_array_equal(scan.valid[5:], (ranges[5:] >= np.float32(0.1))
                                          & (ranges[5:] < np.float32(10.0)))
        np.testing.assert_allclose(scan.angles, -1.2 + 0.1 * np.arange(NUM_BEAMS), atol=1e-6)
        assert scan.sensor == "sick" and scan.max_range == np.float32(10.0)
        if with_odometry:
            expected = motion(scan.timestamp)
            np.testing.assert_allclose(scan.odometry[:2], expected[:2], atol=1e-9)
            assert abs(wrap_angle(scan.odometry[2] - expected[2])) < 1e-9
        else:
            assert scan.odometry is None
    stats = reader.stats
    assert stats.lines == NUM_SCANS + int(ODOM_RATE) + 1
    if with_odometry:
        assert stats.used == {"/odom": int(ODOM_RATE) + 1} and stats.skipped == {}
        assert stats.odometry_interpolated == NUM_SCANS
    else:
        assert stats.skipped == {"/odom": int(ODOM_RATE) + 1} and stats.used == {}


@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_ros1_round_trip(tmp_path: Path, compression: str) -> None:
    path = write_ros1(tmp_path / "x.bag", synthetic_messages(TS1), compression)
    for backend in ("rosbags", "records"):
        options = LogOptions(odom_topic="/odom")
        reader = RosbagReader(path, options, backend=backend)
        assert reader.backend == backend and reader.meta.format == "rosbag1"
        check_round_trip(reader, with_odometry=True)
    # By default the bag's only odometry topic, and the reader says so; "none": without.
    default = open_log(path)
    assert default.odom_topic == "/odom" and "/odom" in default.meta.notes[0]
    check_round_trip(default, with_odometry=True)
    check_round_trip(open_log(path, LogOptions(odom_topic="none")), with_odometry=False)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_round_trip(tmp_path: Path, storage: str) -> None:
    folder = write_ros2(tmp_path / "bag", synthetic_messages(TS2), storage)
    assert detect_format(folder) == "rosbag2"
    reader = open_log(folder, LogOptions(odom_topic="odom"))
    assert reader.meta.format == "rosbag2" and reader.odom_topic == "/odom"
    check_round_trip(reader, with_odometry=True)
    # the storage file alone, and a folder that lost its metadata.yaml
    (storage_file,) = [p for p in folder.iterdir() if p.suffix in (".db3", ".mcap")]
    check_round_trip(open_log(storage_file, LogOptions(odom_topic="/odom")), True)
    (folder / "metadata.yaml").unlink()
    check_round_trip(open_log(folder, LogOptions(odom_topic="none")), with_odometry=False)
    check_round_trip(open_log(folder), with_odometry=True)


def check_fixes(reader: RosbagReader) -> None:
    """The fixes of :func:`messages_with_fixes` read (after the scans were): the no-fix one
    skipped, positions in metres about the first fix, sigmas from the covariance or the
    status."""
    fixes = reader.fixes
    rows = [r for r in fix_rows() if r[3] >= 0]
    assert len(fixes) == len(rows) == 5
    np.testing.assert_array_equal(fixes.timestamps, [r[0] / NS for r in rows])
    assert fixes.origin == (rows[0][1], rows[0][2])
    expected = local_east_north(np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
                                fixes.origin)
    np.testing.assert_allclose(fixes.xy, expected, atol=1e-9)
    # 2e-6 degrees of latitude are 0.22 m north, 3e-6 of longitude 0.22 m east at 48 N.
    assert fixes.xy[-1] == pytest.approx([5 * 0.2236, 5 * 0.2224], abs=2e-3)
    np.testing.assert_allclose(fixes.sigma, [0.3, NAVSAT_SIGMA_BY_STATUS[1], 0.02, 2.0,
                                             NAVSAT_SIGMA_BY_STATUS[2]])


@pytest.mark.parametrize("kind", ["ros1-rosbags", "ros1-records", "ros2"])
def test_navsatfix_topics_become_fixes(tmp_path: Path, kind: str) -> None:
    if kind == "ros2":
        path = write_ros2(tmp_path / "bag", messages_with_fixes(TS2))
        reader = open_log(path)
    else:
        path = write_ros1(tmp_path / "x.bag", messages_with_fixes(TS1), "lz4")
        reader = RosbagReader(path, backend=kind.split("-")[1])
    assert reader.fix_topic == "/fix"
    assert any("fixes from /fix" in note for note in reader.meta.notes)
    scans = list(reader)
    assert len(scans) == NUM_SCANS
    check_fixes(reader)
    assert reader.stats.used["/fix"] == 5 and reader.stats.skipped["/fix"] == 1
    # read alone (also as any log's fixes are), the same fixes
    alone = read_rosbag_fixes(path)
    np.testing.assert_array_equal(read_log_fixes(path).xy, reader.fixes.xy)
    assert log_info(path)["gps_fixes"] == 5
    np.testing.assert_array_equal(alone.xy, reader.fixes.xy)
    np.testing.assert_array_equal(alone.sigma, reader.fixes.sigma)
    # 'none': no fixes, and the messages are counted as skipped
    without = open_log(path, LogOptions(fix_topic="none"))
    assert len(list(without)) == NUM_SCANS and len(without.fixes) == 0
    assert without.stats.skipped["/fix"] == 6
    assert len(read_rosbag_fixes(path, LogOptions(fix_topic="none"))) == 0
    with pytest.raises(LogFormatError, match=r"'/odom' \(--fix-topic\) carries"):
        open_log(path, LogOptions(fix_topic="/odom"))


@pytest.mark.parametrize(("edit", "reason"), [
    ({"latitude": math.nan}, r"latitude nan and longitude .* must be finite"),
    ({"latitude": 91.0}, r"within \+-90"),
    ({"status": 3}, r"status 3 is not a NavSatStatus"),
    ({"covariance_type": 2}, r"position_covariance_type 2 says the covariance is known"),
    ({"covariance_type": 7}, r"position_covariance_type 7 is not 0-3"),
    ({"stamp_ns": T0 * NS}, r"not after the previous fix's"),
])
def test_malformed_navsatfix_messages(tmp_path: Path, edit: dict, reason: str) -> None:
    messages = messages_with_fixes(TS1)
    positions = [k for k, m in enumerate(messages) if m[0] == "/fix"]
    at = positions[3]  # a valid fix (status 2, covariance known)
    stamp, lat, lon, status, kind, variances = fix_rows()[3]
    fields = {"stamp_ns": stamp, "latitude": lat, "longitude": lon, "status": status,
              "covariance_type": kind, "variances": variances}
    if "covariance_type" in edit:
        fields["variances"] = (0.0, 0.0)
    fields.update(edit)
    messages[at] = (*messages[at][:3], navsat_message(TS1, fields.pop("stamp_ns"), **fields))
    path = write_ros1(tmp_path / "bad.bag", messages)
    for read in (lambda: list(open_log(path)), lambda: read_rosbag_fixes(path)):
        with pytest.raises(LogFormatError, match=rf"^{path}:{at + 1}: message {at + 1} of the "
                                                 rf"bag, topic /fix: .*{reason}") as caught:
            read()
        assert "\n" not in str(caught.value)
    lenient = open_log(path, LogOptions(lenient=True))
    assert len(list(lenient)) == NUM_SCANS
    assert lenient.stats.bad_lines == 1 and len(lenient.fixes) == 4
    assert len(read_rosbag_fixes(path, LogOptions(lenient=True))) == 4


def test_both_ros1_back_ends_agree(tmp_path: Path) -> None:
    path = write_ros1(tmp_path / "x.bag", synthetic_messages(TS1, extra_topics=True), "lz4")
    options = LogOptions(scan_topic="/scan_rear", odom_topic="/odom", lenient=True)
    a = RosbagReader(path, options, backend="rosbags")
    b = RosbagReader(path, options, backend="records")
    scans_a, scans_b = list(a), list(b)
    assert len(scans_a) == len(scans_b) == NUM_SCANS
    for sa, sb in zip(scans_a, scans_b, strict=True):
        assert sa.stamp == sb.stamp
        np.testing.assert_array_equal(sa.ranges, sb.ranges)
        np.testing.assert_array_equal(sa.valid, sb.valid)
        np.testing.assert_array_equal(sa.odometry, sb.odometry)
    assert a.stats.as_dict() == b.stats.as_dict()
    assert a.stats.skipped == {"/scan": NUM_SCANS, "/chatter": NUM_SCANS}


def test_unindexed_bag_is_walked_from_the_start(tmp_path: Path, ros1_bag: Path) -> None:
    data = bytearray(ros1_bag.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at:at + 8] = bytes(8)  # what a recording cut short leaves
    path = tmp_path / "unindexed.bag"
    path.write_bytes(bytes(data))
    reader = open_log(path, LogOptions(odom_topic="/odom"))
    assert reader.backend == "records" and "not indexed" in reader.rosbags_problem
    check_round_trip(reader, with_odometry=True)


def test_overrides_and_restamping(ros1_bag: Path) -> None:
    options = LogOptions(max_range=3.5, laser_pose=(0.1, -0.02, 0.05), time_from_index=0.25)
    scans = list(open_log(ros1_bag, options))
    for scan in scans:
        assert scan.max_range == 3.5
        np.testing.assert_array_equal(scan.laser_pose, [0.1, -0.02, 0.05])
        assert not scan.valid[scan.ranges >= 3.5].any()
        assert scan.valid[(scan.ranges >= 0.1) & (scan.ranges < 3.5)].all()
    assert [s.timestamp for s in scans] == [0.25 * k for k in range(NUM_SCANS)]


@pytest.mark.slow
def test_reading_streams(tmp_path: Path) -> None:
    """Memory while reading stays far below the bag's size: messages are read one at a time
    (one ROS 1 chunk at a time), not all at once."""
    def messages(ts):
        out = []
        for k in range(1200):
            stamp = T0 * NS + k * NS // 10
            out.append(("/scan", SCAN, stamp,
                        scan_message(ts, stamp, np.full(1081, 1.0 + k % 7, np.float32))))
        return out

    ros1 = write_ros1(tmp_path / "big.bag", messages(TS1))
    ros2 = write_ros2(tmp_path / "big", messages(TS2))
    size = ros1.stat().st_size
    assert size > 5_000_000
    readers = [lambda: RosbagReader(ros1, backend="rosbags"),
               lambda: RosbagReader(ros1, backend="records"), lambda: open_log(ros2)]
    for make in readers:
        tracemalloc.start()
        try:
            count = sum(1 for _ in make())
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert count == 1200
        assert peak < 0.5 * size, f"peak {peak / 1e6:.1f} MB for a {size / 1e6:.1f} MB bag"


# --------------------------------------------------------------------------- topics


def test_topic_choice(tmp_path: Path) -> None:
    path = write_ros1(tmp_path / "two.bag", synthetic_messages(TS1, extra_topics=True))
    with pytest.raises(LogFormatError, match=r"several sensor_msgs/LaserScan topics "
                                             r"\(/scan, /scan_rear\).*--scan-topic"):
        open_log(path)
    for name in ("/scan_rear", "scan_rear"):
        reader = open_log(path, LogOptions(scan_topic=name))
        scans = list(reader)
        assert reader.scan_topic == "/scan_rear" and len(scans) == NUM_SCANS
        np.testing.assert_array_equal(scans[0].ranges[::-1][:3],
                                      scan_ranges(0)[:3].astype(float))
        # the bag's only odometry topic is read by default
        assert reader.stats.skipped == {"/scan": NUM_SCANS, "/chatter": NUM_SCANS}
        assert reader.stats.used == {"/odom": int(ODOM_RATE) + 1}


def test_several_odometry_topics_are_not_guessed(tmp_path: Path) -> None:
    messages = synthetic_messages(TS1)
    messages += [("/odom_filtered", topic_type, receive + 1, message)
                 for topic, topic_type, receive, message in messages if topic == "/odom"]
    path = write_ros1(tmp_path / "two_odom.bag", sorted(messages, key=lambda m: m[2]))
    reader = open_log(path)
    assert reader.odom_topic is None
    assert "several nav_msgs/Odometry topics (/odom, /odom_filtered)" in reader.meta.notes[0]
    assert all(scan.odometry is None for scan in reader)
    assert open_log(path, LogOptions(odom_topic="/odom_filtered")).odom_topic == "/odom_filtered"


@pytest.mark.data
def test_a_cropped_hokuyo_scan_is_not_called_sick(shared_data: Path) -> None:
    """512 beams of 360°/1024 (180°) are a Hokuyo URG-04LX cropped, not a SICK."""
    reader = open_log(shared_data / "ccny-scan-tools-bags" / "laser_scan_sparsifier_demo.bag")
    scan = next(iter(reader))
    assert scan.num_beams == 512 and scan.sensor == "urg04lx"
    assert reader.meta.sensor == "urg04lx"


def test_missing_and_wrong_topics(ros1_bag: Path) -> None:
    with pytest.raises(LogFormatError, match=r"no topic '/laser'.*LaserScan topics: /scan"):
        open_log(ros1_bag, LogOptions(scan_topic="/laser"))
    with pytest.raises(LogFormatError, match=r"no topic '/wheels' in the bag \(--odom-topic\)"):
        open_log(ros1_bag, LogOptions(odom_topic="/wheels"))
    with pytest.raises(LogFormatError, match=r"'/scan' \(--odom-topic\) carries "
                                             r"sensor_msgs/msg/LaserScan, not nav_msgs/Odometry"):
        open_log(ros1_bag, LogOptions(odom_topic="/scan"))
    with pytest.raises(LogFormatError, match=r"'/odom' \(--scan-topic\) carries"):
        open_log(ros1_bag, LogOptions(scan_topic="/odom"))


def test_bag_without_laser_scans(tmp_path: Path) -> None:
    messages = [m for m in synthetic_messages(TS1) if m[0] == "/odom"]
    path = write_ros1(tmp_path / "odom.bag", messages)
    with pytest.raises(LogFormatError, match=r"no sensor_msgs/LaserScan topic; its topics: "
                                             r"/odom \(nav_msgs/msg/Odometry, 51 messages\)"):
        open_log(path)


def test_missing_dependency(monkeypatch, ros1_bag: Path) -> None:
    for name in list(sys.modules):
        if name == "rosbags" or name.startswith("rosbags."):
            monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(MissingDependencyError, match=r"reading ROS bags needs the optional "
                                                     r"package 'rosbags'.*vorslam\[bag\]"):
        open_log(ros1_bag)


# --------------------------------------------------------------------------- malformed messages


def test_malformed_messages_strict_and_lenient(tmp_path: Path) -> None:
    messages = synthetic_messages(TS1)
    positions = {topic: [k for k, m in enumerate(messages) if m[0] == topic]
                 for topic in ("/scan", "/odom")}
    truncated = positions["/scan"][2]
    inverted = positions["/scan"][6]
    zero_quaternion = positions["/odom"][20]
    topic, msgtype, receive, _ = messages[inverted]
    messages[inverted] = (topic, msgtype, receive,
                          scan_message(TS1, receive, scan_ranges(6), range_min=12.0))
    odom = odom_message(TS1, messages[zero_quaternion][2], np.zeros(3))
    odom.pose.pose.orientation.w = 0.0
    messages[zero_quaternion] = (*messages[zero_quaternion][:3], odom)
    good = TS1.serialize_ros1(messages[truncated][3], SCAN)
    path = write_ros1(tmp_path / "bad.bag", messages, raw={truncated: good[:-7]})

    with pytest.raises(LogFormatError) as caught:
        list(open_log(path))
    assert caught.value.line == truncated + 1  # 1-based position among all messages
    assert f"message {truncated + 1} of the bag, topic /scan" in caught.value.reason
    assert "cannot deserialise" in caught.value.reason

    reader = open_log(path, LogOptions(lenient=True, odom_topic="/odom"))
    scans = list(reader)
    assert len(scans) == NUM_SCANS - 2
    assert reader.stats.bad_lines == 3
    lines = [int(re.search(r"bad\.bag:(\d+): ", r).group(1))
             for r in reader.stats.bad_line_reasons]
    assert lines == sorted([truncated + 1, inverted + 1, zero_quaternion + 1])
    text = " ".join(reader.stats.bad_line_reasons)
    assert "range_min 12.0" in text and "quaternion" in text
    assert reader.stats.lines == len(messages)
    assert reader.stats.used == {"/odom": int(ODOM_RATE)}


# --------------------------------------------------------------------------- fuzzing


FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

_edit = st.tuples(st.sampled_from(["set", "delete", "insert", "truncate"]),
                  st.floats(0.0, 1.0, exclude_max=True), st.binary(min_size=1, max_size=12))


def mutate(data: bytes, edits) -> bytes:
    """``data`` with the edits applied, each at a fraction of the current length."""
    buf = bytearray(data)
    for kind, where, payload in edits:
        at = int(where * len(buf))
        if kind == "set":
            buf[at:at + len(payload)] = payload
        elif kind == "delete":
            del buf[at:at + len(payload)]
        elif kind == "insert":
            buf[at:at] = payload
        else:
            del buf[at:]
    return bytes(buf)


def read_mutated(path: Path, odom_topic: str | None = "/odom") -> None:
    """Strict: a clean read or ``LogFormatError``; lenient: ``LogFormatError`` only when
    opening, else every message accounted for."""
    try:
        for scan in open_log(path, LogOptions(odom_topic=odom_topic)):
            assert np.isfinite(scan.ranges).all() and np.isfinite(scan.angles).all()
    except LogFormatError:
        pass
    try:
        reader = open_log(path, LogOptions(odom_topic=odom_topic, lenient=True))
    except LogFormatError:
        return
    scans = list(reader)
    stats = reader.stats
    assert stats.scans == len(scans)
    assert stats.lines == (stats.scans + stats.bad_lines + sum(stats.skipped.values())
                           + sum(stats.used.values()))


@pytest.fixture(scope="module")
def small_bags(tmp_path_factory) -> dict[str, bytes]:
    folder = tmp_path_factory.mktemp("fuzz")
    messages = synthetic_messages(TS1)[:24]
    bags = {
        "ros1": write_ros1(folder / "a.bag", messages).read_bytes(),
        "ros1-lz4": write_ros1(folder / "b.bag", messages, "lz4").read_bytes(),
    }
    for storage in ("sqlite3", "mcap"):
        ros2 = write_ros2(folder / storage, synthetic_messages(TS2)[:24], storage)
        (storage_file,) = [p for p in ros2.iterdir() if p.suffix in (".db3", ".mcap")]
        bags[f"ros2{storage_file.suffix}"] = storage_file.read_bytes()
    return bags


@pytest.mark.slow
@FUZZ
@given(kind=st.sampled_from(["ros1", "ros1-lz4", "ros2.db3", "ros2.mcap"]),
       edits=st.lists(_edit, min_size=1, max_size=4))
def test_mutated_bags_raise_only_log_format_errors(tmp_path: Path, small_bags, kind,
                                                   edits) -> None:
    suffix = kind[4:] if kind.startswith("ros2") else ".bag"
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes(mutate(small_bags[kind], edits))
    read_mutated(path)


@pytest.fixture(scope="module")
def small_v12_bag(shared_data: Path) -> bytes:
    """The first twelve records of the shared format 1.2 bag (header, definition, ten
    messages; its index at the end is not needed)."""
    data = (shared_data / SPARSIFIER).read_bytes()
    pos = len(b"#ROSRECORD V1.2\n")
    for _ in range(12):
        (hlen,) = struct.unpack_from("<I", data, pos)
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        pos += 8 + hlen + dlen
    return data[:pos]


@pytest.mark.data
def test_small_format_1_2_bag(tmp_path: Path, small_v12_bag: bytes) -> None:
    reader = open_log(_write(tmp_path / "seed.bag", small_v12_bag))
    assert len(list(reader)) == 10 and reader.stats.bad_lines == 0


@pytest.mark.slow
@pytest.mark.data
@FUZZ
@given(edits=st.lists(_edit, min_size=1, max_size=4))
def test_mutated_format_1_2_bags(tmp_path: Path, small_v12_bag: bytes, edits) -> None:
    read_mutated(_write(tmp_path / "fuzz.bag", mutate(small_v12_bag, edits)),
                 odom_topic=None)


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path
