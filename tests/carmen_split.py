"""Test helper: the tail of a simulated CARMEN log, as a second session records it."""

from __future__ import annotations

from pathlib import Path


def second_half(log: Path, first: int, out: Path) -> Path:
    """Write to ``out`` the CARMEN log ``log`` from its ``first``-th ROBOTLASER1 scan on
    (header and PARAM lines kept): what a second session driving on from there records;
    odometry stays in the log's frame. Returns ``out``."""
    head, body, scans = [], [], 0
    for line in log.read_text().splitlines(True):
        if line.startswith(("#", "PARAM")):
            head.append(line)
            continue
        scans += line.startswith("ROBOTLASER1")
        if scans > first:
            body.append(line)
    out.write_text("".join(head + body))
    return out
