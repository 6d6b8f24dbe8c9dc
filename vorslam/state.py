"""Saved SLAM states (``vorslam run --save / --resume / --localize``).

A state file is one ``.npz`` archive (no pickles) written atomically: a format name and
version, the configuration the run used (TOML), the filter's whole state
(:meth:`vorslam.pipeline.SLAM.state_dict`), the log it came from (path, size and a digest
of its first scans, so a resume on another log is refused), and the per-scan result
files written so far, so that a resumed run's outputs cover the whole log.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vorslam.errors import StateFormatError
from vorslam.io.results import default_file_mode

FORMAT = "vorslam-state"
VERSION = 1
RUN_FILES = ("trajectory_online.tum", "pose_covariance.csv", "associations.csv")
DIGEST_SCANS = 20
"""Scans of the log that go into its digest: enough to tell two logs apart, cheap to read."""


@dataclass
class SavedState:
    """What a state file holds."""

    config_toml: str
    slam: dict[str, np.ndarray]
    log: str
    files: dict[str, str]  # per-scan result files: name -> text
    identity: dict[str, str | int] = field(default_factory=dict)  # empty: older state


def _log_size(path: Path) -> int:
    """Bytes of a log file, or of every file of a log folder (ROS 2 bags)."""
    if path.is_dir():
        return sum(p.stat().st_size for p in sorted(path.rglob("*")) if p.is_file())
    return path.stat().st_size


def log_identity(reader) -> dict[str, str | int]:
    """What identifies a log: its path, size (bytes) and a SHA-256 of the timestamps,
    ranges and odometry of its first :data:`DIGEST_SCANS` scans (``reader`` is an
    :class:`vorslam.io.logs.LogReader`; it is iterated from the start)."""
    digest = hashlib.sha256()
    for scan in reader:
        if scan.index >= DIGEST_SCANS:
            break
        digest.update(scan.stamp.encode("utf-8"))
        digest.update(np.ascontiguousarray(scan.ranges, dtype=np.float64).tobytes())
        if scan.odometry is not None:
            digest.update(np.ascontiguousarray(scan.odometry, dtype=np.float64).tobytes())
    return {"path": str(reader.path), "size": _log_size(Path(reader.path)),
            "digest": digest.hexdigest()}


def check_same_log(saved: SavedState, identity: dict[str, str | int], state_path: str) -> None:
    """Raise :class:`StateFormatError` when the log of ``identity`` is not the one the state
    was saved from (size or digest of the first scans differ; the path may differ)."""
    known = saved.identity
    if not known:  # a state written before logs were recorded: nothing to compare
        return
    if known.get("digest") != identity["digest"] or int(known.get("size", -1)) != int(
            identity["size"]):
        raise StateFormatError(
            f"{state_path}: saved from the log {known.get('path')} "
            f"({known.get('size')} bytes); {identity['path']} ({identity['size']} bytes) is "
            f"another log (its first {DIGEST_SCANS} scans differ): resume on the log the "
            "state was saved from")


def save_state(path: str | Path, slam, config_toml: str, log: str, run_dir: Path,
               identity: dict[str, str | int] | None = None) -> Path:
    """Write the state of ``slam`` (and the run's per-scan files in ``run_dir``) to ``path``;
    ``identity`` is the log's :func:`log_identity`."""
    path = Path(path)
    arrays = {f"slam/{k}": np.asarray(v) for k, v in slam.state_dict().items()}
    arrays["meta/format"] = np.array(FORMAT)
    arrays["meta/version"] = np.array(VERSION)
    arrays["meta/config"] = np.array(config_toml)
    arrays["meta/log"] = np.array(str(log))
    if identity is not None:
        arrays["meta/log_path"] = np.array(str(identity["path"]))
        arrays["meta/log_size"] = np.array(int(identity["size"]), dtype=np.int64)
        arrays["meta/log_digest"] = np.array(str(identity["digest"]))
    for name in RUN_FILES:
        file = Path(run_dir) / name
        text = file.read_text(encoding="utf-8") if file.is_file() else ""
        arrays[f"files/{name}"] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(handle, default_file_mode())
        with os.fdopen(handle, "wb") as out:
            np.savez_compressed(out, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_state(path: str | Path) -> SavedState:
    """Read a state file; :class:`StateFormatError` says why one cannot be used."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {k: archive[k] for k in archive.files}
    except FileNotFoundError:
        raise StateFormatError(f"{path}: no such state file") from None
    except IsADirectoryError:
        raise StateFormatError(f"{path}: is a directory, not a state file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error, KeyError,
            NotImplementedError) as error:
        # zlib / CRC errors: bytes damaged inside an archive that still opens
        raise StateFormatError(f"{path}: not a VorSLAM state file or damaged ({error})"
                               ) from None
    if str(arrays.get("meta/format", "")) != FORMAT:
        raise StateFormatError(f"{path}: not a VorSLAM state file (no '{FORMAT}' marker)")
    try:
        version = int(arrays["meta/version"])
        if version != VERSION:
            raise StateFormatError(f"{path}: state format version {version}; this VorSLAM "
                                   f"reads version {VERSION}")
        files = {name: bytes(arrays.get(f"files/{name}", np.zeros(0, np.uint8))
                             ).decode("utf-8") for name in RUN_FILES}
        identity: dict[str, str | int] = {}
        if "meta/log_digest" in arrays:
            identity = {"path": str(arrays["meta/log_path"]),
                        "size": int(arrays["meta/log_size"]),
                        "digest": str(arrays["meta/log_digest"])}
        slam = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("slam/")}
        return SavedState(str(arrays["meta/config"]), slam, str(arrays["meta/log"]), files,
                          identity)
    except (KeyError, ValueError, TypeError) as error:  # UnicodeDecodeError is a ValueError
        raise StateFormatError(f"{path}: damaged VorSLAM state file ({error})") from None

