"""Log readers and writers, result files (the only core-adjacent package that touches files)."""

from vorslam.io.options import LogOptions

__all__ = ["LogOptions"]
