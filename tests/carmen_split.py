"""Test helper: the tail of a simulated CARMEN log, as a second session records it."""

from __future__ import annotations

from pathlib import Path

from vorslam.io.carmen_writer import split_carmen_log


def second_half(log: Path, first: int, out: Path) -> Path:
    """Write to ``out`` the CARMEN log ``log`` from its ``first``-th scan on (header and
    PARAM lines kept): what a second session driving on from there records; odometry stays
    in the log's frame. Returns ``out``."""
    split_carmen_log(log, first, out.with_name(out.name + ".head"), out)
    return out
