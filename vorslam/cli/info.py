"""``vorslam info LOG [--json] [--lenient]``: scans, beams, field of view, duration, odometry,
bad lines and timestamp problems of a laser log (docs/method.md section 5)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from vorslam.cli.common import add_log_options, log_options


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "info", help="summarise a laser log (scans, beams, field of view, duration, ...)",
        description="Read a laser log (CARMEN, URG-04LX 'mines', ROS 1 or ROS 2 bag) and "
                    "print how many scans it has, their beams, field of view, duration, "
                    "whether they carry odometry, malformed lines and timestamp problems.")
    parser.add_argument("log", metavar="LOG",
                        help="the log file (.clf, .log, .gz, .dat, .bag, ROS 2 bag folder)")
    parser.add_argument("--json", action="store_true",
                        help="print the summary as JSON (scans, beams, beam_counts, fov_deg, "
                             "duration_s, odometry, bad_lines and more)")
    add_log_options(parser)
    parser.set_defaults(func=run)


def _timestamps_text(info: dict[str, Any]) -> str:
    if info["scans"] < 2:
        return "fewer than two scans"
    if info["constant_timestamps"]:
        return "all equal (constant): use --time-from-index PERIOD"
    bad = info["nonincreasing_timestamps"]
    if bad:
        hint = "; consider --time-from-index PERIOD" if 2 * bad > info["scans"] - 1 else ""
        return f"{bad} of {info['scans'] - 1} steps not increasing (reported, not reordered){hint}"
    return "increasing"


def format_info(info: dict[str, Any]) -> str:
    """The human-readable summary of a :func:`vorslam.io.log_info` dictionary."""
    others = ", ".join(f"{n} beams: {c} scans" for n, c in info["beam_counts"].items())
    pose = info["laser_pose"]
    skipped = ", ".join(f"{k} {v}" for k, v in info["skipped"].items()) or "none"
    origin = " (written by vorslam simulate)" if info["simulated"] else ""
    rows = [
        ("log", f"{info['path']}{origin}"),
        ("format", f"{info['format']}"
                   + (f" ({info['scan_message'] or 'no scans'})" if info["format"] == "carmen"
                      else "") + f", sensor {info['sensor'] or 'unknown'}"),
        ("scans", str(info["scans"])),
        ("beams", f"{info['beams']}" + (f" (also {others})" if others else "")),
        ("field of view", f"{info['fov_deg']:.3f} deg first to last beam, "
                          f"{info['resolution_deg']:.4f} deg steps"),
        ("range", "" if info["max_range"] is None else
         f"{info['min_range']:g} to {info['max_range']:g} m (readings outside: no return)"),
        ("laser pose", "" if pose is None else
         f"x {pose[0]:g} m, y {pose[1]:g} m, theta {pose[2]:g} rad"),
        ("duration", f"{info['duration_s']:.3f} s"),
        ("timestamps", _timestamps_text(info)),
        ("odometry", ("yes" if info["odometry"] else "no")
         + (f" (interpolated from ODOM for {info['odometry_interpolated']} scans)"
            if info["odometry_interpolated"] else "")),
        ("GPS fixes", f"{info['gps_fixes']} (position factors in 'vorslam run'; --fixes "
                      "none: without)" if info["gps_fixes"] else "none"),
        ("bad lines", str(info["bad_lines"])),
        ("skipped lines", skipped),
    ]
    width = max(len(name) for name, _ in rows)
    lines = [f"{name + ':':<{width + 1}} {value}" for name, value in rows if value != ""]
    for reason in info["bad_line_reasons"]:
        lines.append(f"  bad line: {reason}")
    if info["bad_lines"] > len(info["bad_line_reasons"]):
        lines.append(f"  ... and {info['bad_lines'] - len(info['bad_line_reasons'])} more")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from vorslam.io.logs import log_info

    info = log_info(args.log, log_options(args))
    if args.json:
        sys.stdout.write(json.dumps(info, indent=2) + "\n")
    else:
        sys.stdout.write(format_info(info))
    return 0
