"""``vorslam corners LOG -o FILE.csv``: the corner features of every scan of a log, with
their covariance (docs/method.md step 2 and section 5)."""

from __future__ import annotations

import argparse

from vorslam.cli.common import add_config_options, add_log_options, config_from_args, log_options

COLUMNS = ("step", "timestamp", "x", "y", "phi", "kind", "angle",
           "cxx", "cxy", "cxphi", "cyy", "cyphi", "cphiphi")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "corners", help="extract the corner features of every scan of a log into a CSV file",
        description="Extract line segments and corner features with their covariance from "
                    "every scan of LOG and write one row per corner per scan: "
                    + ",".join(COLUMNS) + " (robot frame, m and rad; kind concave or "
                    "convex; angle = opening of the free space; c.. = covariance of "
                    "(x, y, phi); timestamp as written in the log). The file is written "
                    "scan by scan.")
    parser.add_argument("log", metavar="LOG", help="the laser log (.clf, .log, .gz, .dat)")
    parser.add_argument("-o", "--output", required=True, metavar="FILE.csv",
                        help="the CSV file to write")
    add_log_options(parser)
    add_config_options(parser)
    parser.set_defaults(func=run)


def segmentation_config(args: argparse.Namespace):  # -> segmentation.SegmentationConfig
    """The ``segmentation`` section of ``--config``/``--set``, with the section's own
    cross-field checks reported as configuration errors (not tracebacks)."""
    from vorslam.errors import ConfigError, VorSLAMError

    try:
        return config_from_args(args).segmentation
    except VorSLAMError:
        raise
    except ValueError as error:  # SegmentationConfig.__post_init__ (a leaf package)
        import re

        found = re.match(r"configuration key '([^']+)': (.*)", str(error), re.S)
        key, reason = found.groups() if found else ("segmentation", str(error))
        raise ConfigError(key, reason) from error


def corner_rows(step: int, stamp: str, corners) -> list[str]:
    """The CSV lines (without newline) of one scan's :class:`segmentation.Corners`."""
    from vorslam.io.results import number

    rows = []
    for k in range(len(corners)):
        c = corners.cov[k]
        values = (corners.xy[k, 0], corners.xy[k, 1], corners.phi[k])
        rows.append(",".join((
            str(step), stamp, *(number(v) for v in values), str(corners.kind[k]),
            number(corners.angle[k]),
            *(number(v) for v in (c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2])))))
    return rows


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from segmentation import extract
    from vorslam.io.logs import open_log

    config = segmentation_config(args)
    reader = open_log(args.log, log_options(args))
    per_scan: list[int] = []
    started = time.perf_counter()
    with open(args.output, "w", encoding="utf-8", newline="\n") as out:
        out.write(",".join(COLUMNS) + "\n")
        for scan in reader:
            corners = extract(scan, config).corners
            per_scan.append(len(corners))
            for row in corner_rows(scan.index, scan.stamp, corners):
                out.write(row + "\n")
    elapsed = time.perf_counter() - started
    scans = len(per_scan)
    if scans == 0:
        from vorslam.errors import LogFormatError

        raise LogFormatError(str(args.log), 0, "no laser scans in the log")
    total = int(sum(per_scan))
    median = float(np.median(per_scan)) if scans else 0.0
    mean = total / scans if scans else 0.0
    print(f"{scans} scans, {total} corners (median {median:g}, mean {mean:.2f} per scan) "
          f"in {elapsed:.2f} s")
    bad = reader.stats.bad_lines
    if bad:
        print(f"skipped {bad} malformed lines (--lenient)")
    print(f"wrote {args.output}")
    return 0
