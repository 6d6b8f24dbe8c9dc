"""Run SLAM over a whole log and write the result files (``vorslam run``; the files are
listed in the README).

A long run never loses finished work: the per-scan files are appended as scans are
processed, and the map files and ``summary.json`` are written when the run ends — also
when it is interrupted (Ctrl-C or SIGTERM), in which case the summary says so, and when
one write fails (each end-of-run file is attempted on its own). The output directory is
locked for the run and starts without any earlier run's files (:mod:`vorslam.io.rundir`).
"""

from __future__ import annotations

import dataclasses
import math
import platform
import resource
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vorslam._version import __version__
from vorslam.backend.protocol import Estimator
from vorslam.config import Config, config_from_toml, config_to_dict, dump_config
from vorslam.errors import ConfigError, LogFormatError
from vorslam.fixes import Fixes
from vorslam.io.logs import open_log, timestamp_warnings
from vorslam.io.maps import write_cells_geojson, write_local_maps_npz, write_map_pgm_yaml
from vorslam.io.options import LogOptions
from vorslam.io.results import (
    StepFiles,
    atomic_write_json,
    atomic_write_text,
    mark_fused,
    mark_retracted,
    write_features_csv,
    write_pose_covariance_csv,
    write_segments_csv,
)
from vorslam.io.rundir import (
    OutputError,
    OutputLock,
    check_file_target,
    clear_run_outputs,
    describe_os_error,
    output_error,
    prepare_output_dir,
)
from vorslam.io.tum import read_tum, write_tum
from vorslam.mapping import OccupancyGridBuilder, map_bounds
from vorslam.memory import map_large_blocks
from vorslam.methods import PARTICLE_METHODS
from vorslam.pipeline import SLAM, Oracle, StepRecord
from vorslam.state import check_same_log, load_state, log_identity, save_state
from vorslam.threads import single_threaded_blas


class Interrupted(Exception):
    """Raised inside the run loop when SIGTERM arrives, so the run ends like Ctrl-C."""


@dataclass
class Progress:
    """What a progress display is told after every scan: scans done (resumed ones
    included), features in the map, seconds since the start, loop closures, and the scans
    the run will process when known (None: not known)."""

    scans: int
    features: int
    elapsed_s: float
    loops: int = 0
    total: int | None = None
    tracking_losses: int = 0


@dataclass(frozen=True)
class RunResult:
    """Where the results went and the run's summary."""

    out_dir: Path
    summary: dict[str, Any]
    slam: Estimator


def _versions() -> dict[str, str]:
    import numpy
    import scipy
    import shapely

    out = {"vorslam": __version__, "python": platform.python_version(),
           "numpy": numpy.__version__, "scipy": scipy.__version__,
           "shapely": shapely.__version__}
    try:
        from importlib.metadata import version

        out["kiss-icp"] = version("kiss-icp")
    except Exception:  # noqa: BLE001 - a missing version is not worth failing a run
        out["kiss-icp"] = "unknown"
    return out


def _peak_memory_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports kilobytes, macOS bytes.
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


def make_slam(config: Config, simulated: bool = False, oracle: Oracle | None = None,
              fixes: Fixes | None = None) -> Estimator:
    """The estimator of the configured method: :class:`SLAM` (the EKF methods, with the
    factor graph unless ``backend.kind = "ekf"``) or a particle filter (``fastslam2``,
    ``ufastslam``); the run needs only their :class:`~vorslam.backend.protocol.Estimator`
    interface."""
    if config.pipeline.method in PARTICLE_METHODS:
        if fixes is not None:
            raise ConfigError("pipeline.method", "absolute fixes (--fixes) need an EKF "
                                                 "method with the factor graph, not "
                                                 f"{config.pipeline.method!r}")
        from vorslam.fastslam import FastSLAM

        return FastSLAM(config, simulated=simulated, oracle=oracle)
    return SLAM(config, simulated=simulated, oracle=oracle, fixes=fixes)


@single_threaded_blas()
def run_log(
    log_path: str | Path,
    out_dir: str | Path,
    config: Config,
    options: LogOptions | None = None,
    *,
    stop_after: int | None = None,
    oracle: Oracle | None = None,
    progress: Callable[[Progress], None] | None = None,
    handle_sigterm: bool = True,
    save: str | Path | None = None,
    resume: str | Path | None = None,
    localize: str | Path | None = None,
    fixes: Fixes | str | Path | None = None,
    log_fixes: bool = True,
    map_state: str | Path | None = None,
) -> RunResult:
    """Run SLAM over a log and write every result file into ``out_dir``.

    The inputs are checked first (the log opens, ``out_dir`` and ``save`` can be written,
    a ``resume`` state belongs to this log: :class:`vorslam.io.rundir.OutputError` or
    :class:`vorslam.errors.StateFormatError` otherwise); then ``out_dir`` is locked
    against a second run and cleared of the files a run owns
    (:data:`vorslam.io.output.RUN_OUTPUTS`), so it ends with this run's files only. A
    write that fails at the end (disk full, ``save``) does not stop the other outputs; it
    is raised afterwards as one :class:`~vorslam.io.rundir.OutputError`.

    ``save`` writes the whole filter and map state at the end (before the final
    re-partition of the local maps, so a resumed run continues exactly as an uninterrupted
    one). ``resume`` continues from a saved state: the scans it already processed are
    skipped, the saved configuration is used (``config`` is ignored), and the outputs cover
    the whole log. ``localize`` runs on the map of a saved state without adding features
    or growing local maps. ``fixes`` (a :class:`~vorslam.fixes.Fixes` or a fix file,
    :func:`vorslam.io.fixes.read_fixes`) are absolute positions in a frame of their own:
    they become position factors of the graph (README, *Absolute fixes*); a resumed run
    needs the same fixes again. Without ``fixes``, the GPS fixes the log carries (CARMEN
    GGA lines, a ROS bag's NavSatFix topic: :func:`vorslam.io.fixes.read_log_fixes`) are
    used when it has any and ``log_fixes`` is true (a note in the summary says so, or why
    they are not used). ``map_state`` continues the map of a saved state with this
    log (a new session: :meth:`vorslam.pipeline.SLAM.start_session`); the saved
    configuration is used.
    """
    if sum(x is not None for x in (resume, localize, map_state)) > 1:
        raise ValueError("resume, localize and map_state exclude each other")
    # Before the run's allocations: a long run's freed temporaries otherwise stay in the
    # heap as holes (vorslam.memory; ~50 MB by Intel's scan 4000). No number changes.
    map_large_blocks()
    if fixes is not None and not isinstance(fixes, Fixes):
        from vorslam.io.fixes import read_fixes

        fixes = read_fixes(fixes)
    out = prepare_output_dir(out_dir)
    if save is not None:
        # Checked now: a state path that cannot be written must not cost a whole run.
        check_file_target(save, "--save")
    options = options or LogOptions()
    reader = open_log(log_path, options)
    state_path = resume or localize or map_state
    saved = load_state(state_path) if state_path else None
    identity = log_identity(open_log(log_path, options)) if (save or resume) else None
    if resume and saved is not None and identity is not None:
        check_same_log(saved, identity, str(resume))
    with OutputLock(out):
        # Only now, with every input checked: an earlier run's files must not survive
        # beside this run's (vorslam eval would score a mixture).
        clear_run_outputs(out)
        total = None
        if progress is not None:
            total = reader.expected_scans()
            if stop_after is not None:
                total = stop_after if total is None else min(total, stop_after)
        return _run_log(log_path, out, config, options, reader, saved, identity, total,
                        stop_after=stop_after, oracle=oracle, progress=progress,
                        handle_sigterm=handle_sigterm, save=save, resume=resume,
                        localize=localize, fixes=fixes, map_state=map_state,
                        log_fixes=log_fixes)


def _log_fixes(log_path: str | Path, options: LogOptions, config: Config,
               notes: list[str], other_map: str | None = None) -> Fixes | None:
    """The log's own GPS fixes when it has any and the run can use them, else None; either
    way a line in ``notes`` says what became of them. ``other_map`` names the option of a
    run on a saved map (``--map``, ``--localize``)."""
    from vorslam.io.fixes import read_log_fixes

    found = read_log_fixes(log_path, options)
    if not len(found):
        return None
    what = f"{len(found)} GPS fixes in the log"
    if other_map is not None:
        # Each log's fixes are metres about its own first fix, and a saved map does not
        # keep the geodetic origin of its fixes: this log's would be in another frame.
        notes.append(f"{what} not used: with {other_map} they would be in another frame "
                     "than the saved map's (give them with --fixes FILE in the map's frame)")
        return None
    if options.time_from_index is not None:
        notes.append(f"{what} not used: --time-from-index restamps the scans, so the fixes' "
                     "times do not pair with them")
        return None
    if config.pipeline.method in PARTICLE_METHODS or config.backend.kind != "graph":
        notes.append(f"{what} not used: fixes need the factor graph (an EKF method with "
                     "backend.kind = graph)")
        return None
    notes.append(f"{what}: position factors of the graph (--fixes none: without)")
    return found


def _run_log(log_path: str | Path, out: Path, config: Config, options: LogOptions,
             reader: Any, saved: Any, identity: dict | None, total: int | None, *,
             stop_after: int | None, oracle: Oracle | None,
             progress: Callable[[Progress], None] | None, handle_sigterm: bool,
             save: str | Path | None, resume: str | Path | None,
             localize: str | Path | None, fixes: Fixes | None = None,
             map_state: str | Path | None = None, log_fixes: bool = False) -> RunResult:
    """:func:`run_log` once the output directory is locked and cleared."""
    started = time.perf_counter()
    started_cpu = time.process_time()
    if saved is not None:
        config = config_from_toml(saved.config_toml, str(resume or localize or map_state))
    fixes_from = "file" if fixes is not None else None
    if fixes is None and log_fixes:
        fixes = _log_fixes(log_path, options, config, reader.meta.notes,
                           other_map="--map" if map_state else "--localize" if localize
                           else None)
        fixes_from = "log" if fixes is not None else None
    slam = make_slam(config, simulated=reader.meta.simulated, oracle=oracle, fixes=fixes)
    resume_after = -1
    if saved is not None:
        slam.load_state_dict(saved.slam)
        if localize:
            slam.start_localization()
        elif map_state:
            slam.start_session()
        else:
            resume_after = slam.last_index
    atomic_write_text(out / "config.toml", dump_config(config))
    # The occupancy grid is drawn once, at the end, from the poses the run published
    # (log index -> pose): drawing it scan by scan cost as much again when the pose graph's
    # poses replace them at the end, and the grid is written only at the end anyway.
    drawn_poses: dict[int, np.ndarray] | None = {} if config.output.occupancy else None
    earlier_poses: dict[str, np.ndarray] = {}
    if resume:
        for name, text in saved.files.items():
            atomic_write_text(out / name, text)
        # The saved run's online trajectory, just restored into out/: its poses by timestamp.
        earlier = read_tum(out / "trajectory_online.tum")
        earlier_poses = dict(zip(earlier.stamps, earlier.poses, strict=True))
    files = StepFiles(out, append=bool(resume))
    interrupted = False
    first_stamp: float | None = None
    last_stamp: float | None = None
    previous_handler = None

    stop_requested = False
    previous_int_handler = None

    def on_signal(signum: int, frame: Any) -> None:
        # Only a flag: raising here could land inside SLAM.step and leave a half-done
        # step (a feature added, its association rows and trajectory line not written).
        nonlocal stop_requested
        stop_requested = True

    if handle_sigterm:
        try:
            previous_handler = signal.signal(signal.SIGTERM, on_signal)
            previous_int_handler = signal.signal(signal.SIGINT, on_signal)
        except ValueError:  # not in the main thread: nothing to install
            handle_sigterm = False
    error: str | None = None
    failure: BaseException | None = None
    try:
        for scan in reader:
            if stop_requested:  # SIGTERM or Ctrl-C: only whole steps are written
                raise Interrupted()
            if stop_after is not None and scan.index >= stop_after:
                break
            offset = getattr(slam, "index_offset", 0)
            if offset:  # a continued map: the new log's scans are numbered on
                scan = dataclasses.replace(scan, index=scan.index + offset)
            if scan.index <= resume_after:
                # Processed before the state was saved: only the occupancy grid, which is
                # not part of the state, still needs the scan (at its published pose).
                pose = earlier_poses.get(scan.stamp)
                if drawn_poses is not None and pose is not None:
                    drawn_poses[scan.index] = pose
                continue
            record: StepRecord = slam.step(scan)
            files.write(record)
            if drawn_poses is not None:
                # The filtered pose of each scan is what trajectory.tum holds.
                drawn_poses[scan.index] = np.array(record.pose, dtype=float)
            first_stamp = scan.timestamp if first_stamp is None else first_stamp
            last_stamp = scan.timestamp
            if progress is not None:
                progress(Progress(slam.steps_done, record.features,
                                  time.perf_counter() - started, slam.loop_events(),
                                  total=total,
                                  tracking_losses=len(slam.tracking_losses())))
        if reader.stats.scans == 0 and stop_after != 0:
            used = ", ".join(sorted({**reader.stats.used, **reader.stats.skipped})) or "none"
            raise LogFormatError(str(log_path), 0, f"no laser scans in the log (its lines: "
                                                   f"{used})")
    except (KeyboardInterrupt, Interrupted):
        interrupted = True
    except OSError as exc:  # disk full, permissions: one line, and keep what was written
        failure = output_error(exc, out)
        error = str(failure)
    except Exception as exc:
        failure = exc
        error = str(exc)
    finally:
        if stop_requested:
            interrupted = True
        if handle_sigterm and previous_handler is not None:
            signal.signal(signal.SIGTERM, previous_handler)
        if handle_sigterm and previous_int_handler is not None:
            signal.signal(signal.SIGINT, previous_int_handler)
        # Each step of the teardown on its own: a failure in one (the disk filled up, the
        # state could not be saved) must not cost the files the others write.
        later: list[OutputError] = []
        try:
            files.close()
        except OSError as exc:
            later.append(output_error(exc, out))
        if save is not None:
            try:
                save_state(save, slam, dump_config(config), str(log_path), out, identity)
            except OSError as exc:
                later.append(OutputError(f"--save {save}: the state was not saved: "
                                         f"{describe_os_error(exc, Path(save).parent)}"))
            except Exception as exc:
                if failure is None:
                    raise
                # After a failed step the state may be half-done: the step's error is the
                # one to report, not what it caused here.
                later.append(OutputError(f"--save {save}: not saved after the error: {exc}"))
        try:
            summary = _finish(out, slam, reader, (started, started_cpu), interrupted,
                              first_stamp, last_stamp, config, drawn_poses,
                              reopen=lambda: open_log(log_path, options))
        except Exception as exc:
            if not isinstance(exc, OSError) and failure is None:
                raise
            later.append(output_error(exc, out) if isinstance(exc, OSError) else OutputError(
                f"the final outputs were not written after the error: {exc}"))
            summary = {"log": str(log_path), "method": config.pipeline.method,
                       "interrupted": interrupted, "scans": slam.steps_done,
                       "last_step": slam.last_index}
        warnings = timestamp_warnings(reader.stats, options.time_from_index is not None)
        if not (summary.get("log_duration_s") or 0) > 0:
            # No duration (one scan, constant or backward timestamps): no real-time factor.
            summary.update(real_time_factor=None, real_time_factor_cpu=None)
        problems = [str(e) for e in later]
        summary.update(error="; ".join(([error] if error else []) + problems) or None,
                       warnings=warnings, log_notes=list(reader.meta.notes),
                       fixes=None if fixes is None else {
                           "from": fixes_from, "source": fixes.source, "count": len(fixes)},
                       resumed_from=str(resume) if resume else None,
                       localized_on=str(localize) if localize else None,
                       continued_map=str(map_state) if map_state else None,
                       saved_state=str(save) if save and not any(
                           "--save" in p for p in problems) else None)
        try:
            atomic_write_json(out / "summary.json", summary)
        except OSError as exc:
            later.append(output_error(exc, out))
    if failure is not None:
        raise failure
    if later:
        raise OutputError("; ".join(dict.fromkeys(str(e) for e in later)))
    return RunResult(out, summary, slam)


_LASER_OFFSET_MARGIN = 2.0
"""m: how far from the robot's origin a laser may sit for the grid's reserved extent (a
laser farther off only makes the grid grow)."""


def _grid_from_poses(reader: Any, indices: list[int], poses: np.ndarray,
                     config: Config) -> OccupancyGridBuilder:
    """An occupancy grid of the scans of ``reader`` whose log index is in ``indices``
    ``(K,)``, each at its pose ``(K, 3)`` (world frame); the log is read up to the last."""
    output = config.output
    if not indices:
        return OccupancyGridBuilder(output.occupancy_resolution,
                                    max_range=output.occupancy_max_range)
    # Every ray ends within occupancy_max_range of the laser, and the laser sits near the
    # robot: the map's extent is known before a scan is drawn, so the grid is allocated
    # once (growing it copied it and padded it by half: 330 MB of the infinite corridor's
    # 800) and, when that extent at the configured cell size would exceed
    # occupancy_max_cells (a diverged run over a campus), drawn with larger cells.
    margin = output.occupancy_max_range + _LASER_OFFSET_MARGIN
    low = poses[:, :2].min(axis=0) - margin
    high = poses[:, :2].max(axis=0) + margin
    resolution = output.occupancy_resolution
    cells = float(np.prod((high - low) / resolution))
    if output.occupancy_max_cells and cells > output.occupancy_max_cells:
        resolution = math.ceil(1e3 * resolution
                               * math.sqrt(cells / output.occupancy_max_cells)) / 1e3
    grid = OccupancyGridBuilder(resolution, max_range=output.occupancy_max_range)
    grid.reserve(low, high)
    pose_of = dict(zip(indices, range(len(indices)), strict=True))
    last = max(indices)
    for scan in reader:
        row = pose_of.get(scan.index)
        if row is not None:
            grid.add_scan(poses[row], scan.points_robot(), scan.laser_pose[:2])
        if scan.index >= last:
            # Not a line further: a run stopped by a bad line must not meet it again here.
            break
    return grid


def _finish(out: Path, slam: Estimator, reader: Any, started: tuple[float, float],
            interrupted: bool,
            first_stamp: float | None, last_stamp: float | None, config: Config,
            drawn_poses: dict[int, np.ndarray] | None,
            reopen: Callable[[], Any] | None = None) -> dict:
    """Write the end-of-run files and the summary; returns the summary.

    ``drawn_poses`` (log index -> published pose; None: no occupancy grid) are the poses
    the grid is drawn at unless the pose graph's smoothed poses replace them."""
    slam.finish()
    retracted = slam.retracted_associations()
    if retracted:
        mark_retracted(out / "associations.csv", retracted, slam.last_index)
    fused = getattr(slam, "fused_features", dict)()
    if fused:
        mark_fused(out / "associations.csv", fused)
    final = slam.final_trajectory()
    map_source = "online"
    grid_indices: list[int] = []
    grid_poses = np.zeros((0, 3))
    if drawn_poses:
        offset = getattr(slam, "index_offset", 0)
        grid_indices = [i - offset for i in drawn_poses]
        grid_poses = np.array([drawn_poses[i + offset] for i in grid_indices]).reshape(-1, 3)
    if final is not None:
        # The graph's answer for every scan, loops included, is known only at the end;
        # trajectory_online.tum keeps what the run estimated at each scan.
        write_tum(out / "trajectory.tum", final[0], final[1])
        covariances = slam.final_pose_covariances()
        if covariances is not None:
            write_pose_covariance_csv(out / "pose_covariance.csv", final[0], covariances)
        if drawn_poses is not None:
            offset = getattr(slam, "index_offset", 0)
            grid_indices, grid_poses = [i - offset for i in slam.scan_indices], final[1]
            map_source = "final"
        sessions = slam.session_trajectory()
        if sessions is not None:
            # The earlier sessions' poses, re-solved with this log's loops and features:
            # the map's whole trajectory as the final solve has it.
            write_tum(out / "trajectory_sessions.tum", sessions[0], sessions[1])
    else:
        online = (out / "trajectory_online.tum").read_text(encoding="utf-8")
        atomic_write_text(out / "trajectory.tum", online)
    grid = None
    if drawn_poses is not None and reopen is not None:
        # The grid, not the scans, is what a run keeps: the log is read once more.
        grid = _grid_from_poses(reopen(), grid_indices, grid_poses, config)
    segment_rows = slam.segment_rows()
    if segment_rows is not None:
        write_segments_csv(out / "segments.csv", segment_rows)
    table = slam.feature_table()
    write_features_csv(out / "features.csv", table)
    write_local_maps_npz(out / "local_maps.npz", slam.local_maps, table["ids"])
    map_points, _ = slam.local_maps.all_world_points(table["features"], table["ids"])
    bounds = map_bounds(table["features"], map_points, margin=config.output.cells_margin)
    write_cells_geojson(out / "cells.geojson", table["features"], table["ids"], bounds,
                        slam.local_maps)
    if grid is not None:
        # The local maps are anchored to the features of the answer, so they lie in the
        # frame of the poses the grid was drawn at.
        grid.add_occupied(map_points)
        write_map_pgm_yaml(out / "map", grid.grid())
    wall = time.perf_counter() - started[0]
    # The process's CPU time, all its threads (BLAS, kiss-icp's): on a shared machine it
    # says what the run costs, the wall time also how long it waited for a core.
    cpu = time.process_time() - started[1]
    duration = (last_stamp - first_stamp) if first_stamp is not None else 0.0
    summary = {
        "log": str(reader.path) if hasattr(reader, "path") else "",
        "method": config.pipeline.method,
        "interrupted": interrupted,
        "scans": slam.steps_done - getattr(slam, "steps_before_session", 0),
        "last_step": slam.last_index,
        "features": slam.num_features,
        "counts": dict(slam.counters),
        "local_maps": {"voxels": slam.local_maps.total_points(),
                       "count": slam.local_maps.total_count(),
                       "memory_mb": slam.local_maps.memory_bytes() / 2**20,
                       **slam.local_maps.stats},
        "log_stats": reader.stats.as_dict(),
        "timings": slam.timer.summary(),
        "wall_time_s": wall,
        "log_duration_s": duration,
        "real_time_factor": duration / wall if wall > 0 else None,
        "cpu_time_s": cpu,
        "real_time_factor_cpu": duration / cpu if cpu > 0 else None,
        "peak_memory_mb": _peak_memory_mb(),
        "predict_source": slam.predict_source,
        "map_source": map_source if grid is not None else None,
        # larger than output.occupancy_resolution when occupancy_max_cells coarsened it
        "map_resolution_m": grid.resolution if grid is not None else None,
        "backend": slam.backend_stats(),
        "tracking_losses": slam.tracking_losses(),
        "segments": slam.segments_summary(),
        **slam.registrations,
        "config": config_to_dict(config),
        "versions": _versions(),
    }
    atomic_write_json(out / "summary.json", summary)
    return summary
