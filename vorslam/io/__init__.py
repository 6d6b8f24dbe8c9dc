"""Log readers and writers, result files (the only core-adjacent package that touches files).

``open_log(path, options)`` detects a log's format and streams its scans; ``log_info``
summarises a log (``vorslam info``); ``read_tum`` / ``write_tum`` / ``read_pose_file``
read and write trajectories; ``read_fixes`` / ``read_carmen_fixes`` read absolute position
fixes (GPS, RTK).
"""

from vorslam.io.options import LogOptions  # noqa: I001 - LogOptions first: the readers use it
from vorslam.io.logs import LogMeta, LogReader, LogStats, detect_format, log_info, open_log
from vorslam.io.carmen import CarmenReader, read_carmen_fixes
from vorslam.io.fixes import read_fixes, write_fixes
from vorslam.io.mines import MinesReader
from vorslam.io.rosbag import RosbagReader
from vorslam.io.tum import Trajectory, read_pose_file, read_tum, write_tum

__all__ = [
    "CarmenReader",
    "LogMeta",
    "LogOptions",
    "LogReader",
    "LogStats",
    "MinesReader",
    "RosbagReader",
    "Trajectory",
    "detect_format",
    "log_info",
    "open_log",
    "read_carmen_fixes",
    "read_fixes",
    "read_pose_file",
    "read_tum",
    "write_fixes",
    "write_tum",
]
