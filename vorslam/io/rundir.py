"""The output directory of a run: checked before the run, locked while it runs, cleared of
an earlier run's files, and file-system errors told in one line (``vorslam run``)."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

from vorslam.errors import VorSLAMError
from vorslam.io.output import LOCK_NAME, RUN_OUTPUTS

try:  # POSIX only; elsewhere the directory is not locked
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]


class OutputError(VorSLAMError, OSError):
    """A result file or directory cannot be written (disk full, permissions, not a folder)."""


def describe_os_error(error: OSError, where: str | Path) -> str:
    """A one-line reason for a file-system error met while writing into ``where``."""
    target = error.filename if error.filename else where
    if error.errno == errno.ENOSPC:
        directory = Path(target) if Path(target).is_dir() else Path(target).parent
        return f"no space left on {directory} (the files written so far are kept)"
    if error.errno == errno.EDQUOT:
        return f"disk quota exceeded while writing {target}"
    if error.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{target}: cannot write here ({error.strerror or 'permission denied'})"
    if error.errno == errno.EEXIST or error.errno == errno.ENOTDIR:
        return f"{target}: exists and is not a directory"
    if error.errno == errno.ENOENT:
        parent = Path(target).parent
        if not parent.is_dir():
            return f"{target}: the folder {parent} does not exist"
        return f"{target}: no such file or directory"
    return f"{target}: {error.strerror or error}"


def output_error(error: OSError, where: str | Path) -> OutputError:
    """:class:`OutputError` with the one-line reason of ``error`` (see
    :func:`describe_os_error`)."""
    out = OutputError(describe_os_error(error, where))
    out.errno = error.errno
    return out


def _probe_writable(directory: Path) -> None:
    """Create and remove a temporary file in ``directory`` (raises the OSError)."""
    handle, probe = tempfile.mkstemp(dir=directory, prefix=".vorslam-probe.", suffix=".tmp")
    os.close(handle)
    os.unlink(probe)


def prepare_output_dir(path: str | Path) -> Path:
    """Create the output directory if needed and check that files can be written into it;
    :class:`OutputError` (one line) when it is a file or cannot be written."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: exists and is not a directory (give a folder for -o)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        _probe_writable(path)
    except OSError as error:
        raise output_error(error, path) from None
    return path


def check_file_target(path: str | Path, what: str) -> Path:
    """Check, before any work, that a file can later be written at ``path`` (its folder is
    created if missing); :class:`OutputError` says why not."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{what} {path}: is a directory, expected a file name")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{what} {path}: {parent} is not a directory")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{what} {path}: cannot be overwritten (permission denied)")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        _probe_writable(parent)
    except OSError as error:
        raise OutputError(f"{what} {path}: {describe_os_error(error, parent)}") from None
    return path


def clear_run_outputs(directory: str | Path) -> list[Path]:
    """Remove the files a run owns (:data:`vorslam.io.output.RUN_OUTPUTS`) from
    ``directory``; returns what was removed. Other files are left alone."""
    directory = Path(directory)
    removed = []
    for pattern in RUN_OUTPUTS:
        for path in sorted(directory.glob(pattern)):
            if path.is_file() or path.is_symlink():
                try:
                    path.unlink()
                except FileNotFoundError:
                    continue
                except OSError as error:
                    raise output_error(error, directory) from None
                removed.append(path)
    return removed


class OutputLock:
    """An exclusive lock on an output directory (an ``fcntl`` lock on ``.vorslam.lock``,
    released when the process ends, also when it is killed)."""

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / LOCK_NAME
        self._handle = None

    def acquire(self) -> OutputLock:
        """Take the lock; :class:`OutputError` if another process holds it."""
        try:
            handle = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held open
        except OSError as error:
            raise output_error(error, self.path.parent) from None
        if fcntl is not None:
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                handle.seek(0)
                holder = handle.read().strip()
                handle.close()
                raise OutputError(
                    f"{self.path.parent}: another vorslam run is writing into this "
                    f"directory{f' (process {holder})' if holder else ''}; wait for it or "
                    "choose another -o") from None
            handle.seek(0)
            handle.truncate()
            handle.write(f"{os.getpid()}\n")
            handle.flush()
        self._handle = handle
        return self

    def release(self) -> None:
        """Give the lock back (the file stays: removing it could let two runs in)."""
        if self._handle is not None:
            if fcntl is not None:
                self._handle.truncate(0)  # no stale process id for the next run to report
                self._handle.flush()
                fcntl.flock(self._handle.fileno(), fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
