"""``vorslam plot-scan LOG --scan K -o fig.png``: one scan with its points, line segments and
corners (95 % covariance ellipses and ``phi`` arrows), robot at the origin."""

from __future__ import annotations

import argparse

from vorslam.cli.common import add_config_options, add_log_options, log_options


def _scan_index(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a scan index >= 0, got {text!r}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plot-scan", help="draw one scan with its segments and corners",
        description="Draw scan K of LOG in the robot frame: the points, the fitted line "
                    "segments, the corners (concave red circles, convex blue diamonds) with "
                    "their 95 % position ellipses and phi arrows, and the robot at the "
                    "origin. The format follows the suffix of the output (png, svg, pdf).")
    parser.add_argument("log", metavar="LOG", help="the laser log (.clf, .log, .gz, .dat)")
    parser.add_argument("--scan", type=_scan_index, required=True, metavar="K",
                        help="the scan to draw: its 0-based index in the log (the 'step')")
    parser.add_argument("-o", "--output", required=True, metavar="FIG",
                        help="the figure file (.png, .svg or .pdf)")
    parser.add_argument("--ellipse-scale", type=_positive, default=1.0, metavar="S",
                        help="draw the ellipses S times larger (default 1: true size)")
    add_log_options(parser)
    add_config_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from segmentation import extract
    from vorslam.cli.corners import segmentation_config
    from vorslam.errors import VorSLAMError
    from vorslam.io.logs import open_log
    from vorslam.plot.scan import save_scan_figure

    suffix = Path(args.output).suffix.lower()
    if suffix not in (".png", ".svg", ".pdf"):
        raise VorSLAMError(f"{args.output}: the figure format follows the suffix; expected "
                           ".png, .svg or .pdf, got {suffix or 'none'!r}")
    config = segmentation_config(args)
    reader = open_log(args.log, log_options(args))
    count = 0
    for scan in reader:
        count += 1
        if scan.index == args.scan:
            break
    else:
        raise VorSLAMError(f"{args.log}: scan {args.scan} asked for, but the log has "
                           f"{count} scans (0 to {count - 1})")
    found = extract(scan, config)
    kinds = ", ".join(f"{int((found.corners.kind == k).sum())} {k}"
                      for k in ("concave", "convex"))
    title = (f"{Path(args.log).name}, scan {scan.index} (t = {scan.stamp})\n"
             f"{len(found.points)} points, {len(found.segments)} segments, {kinds} corners")
    save_scan_figure(found, args.output, title=title, ellipse_scale=args.ellipse_scale)
    print(title.replace("\n", ": "))
    print(f"wrote {args.output}")
    return 0
