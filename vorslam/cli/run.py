"""``vorslam run LOG -o DIR``: SLAM over a whole log, writing the result files the README lists."""

from __future__ import annotations

import argparse
import math
import sys

from vorslam.cli.common import add_config_options, add_log_options, config_from_args, log_options
from vorslam.methods import USER_METHODS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run", help="run SLAM over a log and write trajectory, map and summary files",
        description="Run SLAM over LOG (CARMEN .clf/.log/.gfs.log[.gz], URG-04LX .dat, "
                    "ROS bag) and write trajectory.tum, pose_covariance.csv, features.csv, "
                    "associations.csv, local_maps.npz, cells.geojson, map.pgm/map.yaml, "
                    "segments.csv (map segments after tracking losses), config.toml and "
                    "summary.json into DIR. Ctrl-C or SIGTERM stops the run "
                    "and still writes what was finished.")
    parser.add_argument("log", metavar="LOG", help="the laser log")
    parser.add_argument("-o", "--output", required=True, metavar="DIR",
                        help="folder for the result files (created if missing)")
    parser.add_argument("--method", choices=USER_METHODS,
                        help="association method (default: the configuration's, vorslam)")
    refine = parser.add_mutually_exclusive_group()
    refine.add_argument("--refine", dest="refine", action="store_true", default=None,
                        help="turn the ICP refinement of corner observations on")
    refine.add_argument("--no-refine", dest="refine", action="store_false",
                        help="turn the ICP refinement of corner observations off")
    parser.add_argument("--stop-after", type=int, metavar="N",
                        help="stop after the first N scans of the log")
    state = parser.add_argument_group("saved states")
    state.add_argument("--save", metavar="STATE",
                       help="write the whole filter and map state to STATE at the end "
                            "(a versioned .npz, written atomically)")
    continuing = state.add_mutually_exclusive_group()
    continuing.add_argument("--resume", metavar="STATE",
                            help="continue from STATE: skip the scans it processed, use its "
                                 "configuration; the outputs cover the whole log")
    continuing.add_argument("--localize", metavar="STATE",
                            help="localization only on the map of STATE: no new features, "
                                 "no local-map growth (the log must start where the mapping "
                                 "run started)")
    parser.add_argument("--fixes", metavar="FILE|none",
                        help="absolute position fixes (t x y [sigma] lines, or TUM) in a "
                             "metric frame of their own: position factors of the graph "
                             "(default: the log's own GPS fixes, CARMEN GGA lines or a ROS "
                             "bag's NavSatFix topic, if it has any; 'none': no fixes)")
    continuing.add_argument("--map", metavar="STATE", dest="map_state",
                            help="continue the map of STATE with this log (a new session: "
                                 "relocalised against the map near the log's odometry start, "
                                 "then mapping goes on); --save writes the merged map and "
                                 "trajectory_sessions.tum every session's re-solved poses")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    add_config_options(parser)
    add_log_options(parser)
    parser.set_defaults(func=run)


class ProgressDisplay:
    """Progress on stderr with ``tqdm``: scans done of the total (when known), percentage,
    rate, time left, features and loop closures. On a terminal a live bar; otherwise (a log
    file, a batch job) one line per 10 % of the scans (every minute if the total is not
    known); nothing when disabled (``--quiet``)."""

    LINE_FORMAT = ("{percentage:3.0f}% {n_fmt}/{total_fmt} scans [{elapsed}<{remaining}, "
                   "{rate_fmt}{postfix}]")
    LINE_FORMAT_NO_TOTAL = "{n_fmt} scans [{elapsed}, {rate_fmt}{postfix}]"

    def __init__(self, enabled: bool, stream=None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        isatty = getattr(self.stream, "isatty", None)
        self.live = bool(isatty and isatty())
        self._bar = None
        self._first: int | None = None
        self._next_step = 1
        self._last_line = 0.0

    def __call__(self, progress) -> None:
        if not self.enabled:
            return
        if self._first is None:
            # Resumed runs start with the scans of the state: the rate is of this run's.
            self._first = progress.scans - 1
        postfix = f"features={progress.features}, loops={progress.loops}"
        if progress.tracking_losses:
            postfix += f", tracking lost={progress.tracking_losses}"
        if self.live:
            self._live(progress, postfix)
        else:
            self._line(progress, postfix)

    def _live(self, progress, postfix: str) -> None:
        from tqdm import tqdm

        if self._bar is None:
            self._bar = tqdm(total=progress.total, initial=self._first, unit="scan",
                             file=self.stream, dynamic_ncols=True, mininterval=0.5,
                             leave=True)
        self._bar.set_postfix_str(postfix, refresh=False)
        self._bar.update(progress.scans - self._bar.n)

    def _line(self, progress, postfix: str) -> None:
        from tqdm import tqdm

        total = progress.total
        if total:
            due = progress.scans * 10 >= self._next_step * total
            if not due:
                return
            while progress.scans * 10 >= self._next_step * total:
                self._next_step += 1
        elif progress.elapsed_s - self._last_line < 60.0:
            return
        self._last_line = progress.elapsed_s
        text = tqdm.format_meter(
            progress.scans, total, progress.elapsed_s, unit="scan",
            bar_format=self.LINE_FORMAT if total else self.LINE_FORMAT_NO_TOTAL,
            postfix=postfix, initial=self._first or 0)
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the bar (a live bar keeps its last state on screen)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def run(args: argparse.Namespace) -> int:
    from vorslam.config import with_overrides
    from vorslam.errors import VorSLAMError
    from vorslam.runner import run_log

    if (args.resume or args.localize or args.map_state) and (args.config or args.set or args.method
                                           or args.refine is not None):
        raise VorSLAMError("--resume/--localize/--map use the configuration saved in the "
                           "state: "
                           "drop --config, --set, --method and --refine")
    config = config_from_args(args)
    overrides = {}
    if args.method:
        overrides["pipeline.method"] = args.method
    if args.refine is not None:
        overrides["refine.enabled"] = args.refine
    if overrides:
        config = with_overrides(config, overrides)
    if args.stop_after is not None and args.stop_after < 0:
        print("vorslam run: error: --stop-after must be >= 0", file=sys.stderr)
        return 2
    progress = ProgressDisplay(not args.quiet)
    try:
        result = run_log(args.log, args.output, config, log_options(args),
                         stop_after=args.stop_after, progress=progress, save=args.save,
                         resume=args.resume, localize=args.localize,
                         fixes=None if args.fixes == "none" else args.fixes,
                         log_fixes=args.fixes != "none", map_state=args.map_state)
    finally:
        progress.close()
    summary = result.summary
    for note in summary.get("log_notes") or []:
        print(f"vorslam run: note: {note}", file=sys.stderr)
    for warning in summary.get("warnings") or []:
        print(f"vorslam run: warning: {warning}", file=sys.stderr)
    rtf = summary.get("real_time_factor")
    state = "interrupted after" if summary["interrupted"] else "processed"
    print(f"{state} {summary['scans']} scans, {summary['features']} features, "
          f"{summary['wall_time_s']:.1f} s"
          + (f" (real-time factor {rtf:.1f})" if rtf and rtf > 0 else ""))
    loops = summary.get("loops") or {}
    backend = summary.get("backend") or {}
    if loops.get("events"):
        print(f"{loops['events']} loop closures")
    if backend.get("kind") == "graph":
        print("trajectory.tum: the factor graph's final answer; trajectory_online.tum: "
              "the estimate at each scan")
    if (result.out_dir / "trajectory_sessions.tum").is_file():
        print("trajectory_sessions.tum: every session of the map, re-solved with this one")
    losses = summary.get("tracking_losses") or []
    if losses:
        where = ", ".join(f"scan {loss['step']} ({loss['reason']})" for loss in losses[:5])
        more = f" and {len(losses) - 5} more" if len(losses) > 5 else ""
        print(f"tracking lost {len(losses)} time(s): {where}{more} (summary.json, "
              "tracking_losses)")
    segments = summary.get("segments") or {}
    if segments.get("enabled") and segments.get("count", 0) > 1:
        print(f"{segments['count']} map segments, {segments['joined']} joined; "
              f"{segments['components']} separate part(s) at the end (segments.csv)")
    fix_frame = backend.get("fix_frame")
    if fix_frame:
        print(f"fixes' frame: the map at ({fix_frame[0]:.2f} m, {fix_frame[1]:.2f} m, "
              f"{math.degrees(fix_frame[2]):.1f} deg) in it")
    bad = (summary.get("log_stats") or {}).get("bad_lines", 0)
    if bad:
        print(f"--lenient: {bad} bad lines skipped (each with its line in summary.json, "
              "log_stats)")
    print(f"results in {result.out_dir}/")
    if args.save:
        print(f"state saved to {args.save}")
    return 130 if summary["interrupted"] else 0
