"""Saved SLAM states (``vorslam run --save / --resume / --localize``).

A state file is one ``.npz`` archive (no pickles) written atomically: a format name and
version, the configuration the run used (TOML), the filter's whole state
(:meth:`vorslam.pipeline.SLAM.state_dict`), the log it came from, and the per-scan result
files written so far, so that a resumed run's outputs cover the whole log.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vorslam.errors import StateFormatError

FORMAT = "vorslam-state"
VERSION = 1
RUN_FILES = ("trajectory_online.tum", "pose_covariance.csv", "associations.csv")


@dataclass
class SavedState:
    """What a state file holds."""

    config_toml: str
    slam: dict[str, np.ndarray]
    log: str
    files: dict[str, str]  # per-scan result files: name -> text


def save_state(path: str | Path, slam, config_toml: str, log: str, run_dir: Path) -> Path:
    """Write the state of ``slam`` (and the run's per-scan files in ``run_dir``) to ``path``."""
    path = Path(path)
    arrays = {f"slam/{k}": np.asarray(v) for k, v in slam.state_dict().items()}
    arrays["meta/format"] = np.array(FORMAT)
    arrays["meta/version"] = np.array(VERSION)
    arrays["meta/config"] = np.array(config_toml)
    arrays["meta/log"] = np.array(str(log))
    for name in RUN_FILES:
        file = Path(run_dir) / name
        text = file.read_text(encoding="utf-8") if file.is_file() else ""
        arrays[f"files/{name}"] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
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
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise StateFormatError(f"{path}: not a VorSLAM state file ({error})") from None
    if str(arrays.get("meta/format", "")) != FORMAT:
        raise StateFormatError(f"{path}: not a VorSLAM state file (no '{FORMAT}' marker)")
    version = int(arrays["meta/version"])
    if version != VERSION:
        raise StateFormatError(f"{path}: state format version {version}; this VorSLAM reads "
                               f"version {VERSION}")
    files = {name: bytes(arrays.get(f"files/{name}", np.zeros(0, np.uint8))).decode("utf-8")
             for name in RUN_FILES}
    slam = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("slam/")}
    return SavedState(str(arrays["meta/config"]), slam, str(arrays["meta/log"]), files)

