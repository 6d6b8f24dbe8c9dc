"""The project's exception hierarchy: every error VorSLAM raises on purpose derives from
:class:`VorSLAMError`, so callers can catch ours without catching programming errors."""

from __future__ import annotations


class VorSLAMError(Exception):
    """Root of every error VorSLAM raises deliberately."""


class ConfigError(VorSLAMError, ValueError):
    """A configuration key is unknown or a value is out of its valid range."""

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"configuration key '{key}': {reason}")


class LogFormatError(VorSLAMError, ValueError):
    """A log file is malformed at a given line (1-based), or unreadable as a whole (line 0)."""

    def __init__(self, path: str, line: int, reason: str) -> None:
        self.path = str(path)
        self.line = int(line)
        self.reason = reason
        where = f"{self.path}:{self.line}" if self.line > 0 else self.path
        super().__init__(f"{where}: {reason}")


class WorldFormatError(VorSLAMError, ValueError):
    """A world file does not follow the world-file contract (docs/method.md section 5)."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class StateFormatError(VorSLAMError, ValueError):
    """A saved SLAM state cannot be read (wrong version, corrupt or not a state file)."""


class MissingDependencyError(VorSLAMError, ImportError):
    """An optional dependency needed by the requested feature is not installed."""

    def __init__(self, package: str, extra: str, feature: str) -> None:
        self.package = package
        self.extra = extra
        super().__init__(
            f"{feature} needs the optional package '{package}': "
            f"install it with  pip install \"vorslam[{extra}]\"  "
            f"(or  pip install -e \".[{extra}]\"  "
            "in a clone)"
        )
