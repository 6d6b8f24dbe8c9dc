"""Benchmarks of the SLAM step on a log (``vorslam bench``): per-stage timings and the
real-time factor of the whole pipeline, or one stage timed alone."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from vorslam.config import Config
from vorslam.io.logs import open_log
from vorslam.io.options import LogOptions
from vorslam.memory import map_large_blocks
from vorslam.pipeline import StageTimer
from vorslam.runner import make_slam
from vorslam.threads import single_threaded_blas

STANDALONE_STAGES = ("read", "segmentation")


def _stats(durations_s: list[float] | np.ndarray) -> dict[str, float]:
    arr = np.asarray(durations_s, dtype=float)
    if arr.size == 0:
        return {"calls": 0, "median_ms": float("nan"), "p95_ms": float("nan"), "total_s": 0.0}
    return {"calls": int(arr.size), "median_ms": float(np.median(arr) * 1e3),
            "p95_ms": float(np.percentile(arr, 95) * 1e3), "total_s": float(arr.sum())}


@single_threaded_blas()
def bench_pipeline(log_path: str | Path, config: Config, options: LogOptions | None = None,
                   stop_after: int | None = None, window: int | None = None
                   ) -> dict[str, Any]:
    """Run the whole pipeline over a log in memory; per-stage timings and real-time factor.

    ``read`` (parsing a scan), ``step`` and the stages are timed on the process's CPU
    time; the real-time factor is the log's duration over the wall time of reading
    and processing, ``real_time_factor_cpu`` over its CPU time (no result files are
    written). With
    ``window``, ``windows`` also lists every stage's total (s) per ``window`` scans, to
    show which stage grows with the map.
    """
    map_large_blocks()  # as vorslam run does: the heap's layout costs CPU too
    started = time.perf_counter()
    started_cpu = time.process_time()
    reader = open_log(log_path, options or LogOptions())
    slam = make_slam(config, simulated=reader.meta.simulated)
    # Per-stage CPU time: on a shared machine wall time counts the other jobs' turns too.
    slam.timer = StageTimer(time.process_time)
    read_times: list[float] = []
    step_times: list[float] = []
    first = last = None
    windows: list[dict[str, Any]] = []
    done_before: dict[str, float] = {}
    window_start = (0, time.process_time())

    def close_window(end: int) -> None:
        nonlocal done_before, window_start
        totals = {stage: float(sum(values)) for stage, values in slam.timer.durations.items()}
        windows.append({"first_scan": window_start[0], "scans": end - window_start[0],
                        "cpu_s": time.process_time() - window_start[1],
                        "features": slam.num_features,
                        "stages_s": {stage: total - done_before.get(stage, 0.0)
                                     for stage, total in totals.items()}})
        done_before = totals
        window_start = (end, time.process_time())

    iterator = iter(reader)
    while True:
        t0 = time.process_time()
        scan = next(iterator, None)
        t1 = time.process_time()
        if scan is None or (stop_after is not None and scan.index >= stop_after):
            break
        read_times.append(t1 - t0)
        slam.step(scan)
        step_times.append(time.process_time() - t1)
        first = scan.timestamp if first is None else first
        last = scan.timestamp
        if window and len(step_times) % window == 0:
            close_window(len(step_times))
    if window and len(step_times) > window_start[0]:
        close_window(len(step_times))
    wall = time.perf_counter() - started
    cpu = time.process_time() - started_cpu
    duration = (last - first) if first is not None else 0.0
    stages = {"read": _stats(read_times), **slam.timer.summary(), "step": _stats(step_times)}
    return {"scans": len(step_times), "features": slam.num_features,
            "wall_s": wall, "log_duration_s": duration,
            "real_time_factor": duration / wall if wall > 0 else float("nan"),
            "cpu_s": cpu,
            "real_time_factor_cpu": duration / cpu if cpu > 0 else float("nan"),
            "stages": stages, "counts": dict(slam.counters),
            **({"windows": windows} if window else {})}


@single_threaded_blas()
def bench_stage(log_path: str | Path, stage: str, config: Config,
                options: LogOptions | None = None, stop_after: int | None = None,
                repeat: int = 3) -> dict[str, Any]:
    """Time one stage alone on every scan of a log (median over ``repeat`` passes per scan)."""
    if stage not in STANDALONE_STAGES:
        raise ValueError(f"unknown stage {stage!r}; stages: {', '.join(STANDALONE_STAGES)}")
    reader = open_log(log_path, options or LogOptions())
    scans = []
    read_times = []
    iterator = iter(reader)
    while True:
        t0 = time.perf_counter()
        scan = next(iterator, None)
        read_times.append(time.perf_counter() - t0)
        if scan is None or (stop_after is not None and scan.index >= stop_after):
            read_times.pop()
            break
        scans.append(scan)
    if stage == "read":
        return {"stage": stage, "scans": len(scans), **_stats(read_times)}
    work: Callable[[Any], Any]
    import segmentation

    def work(scan: Any) -> Any:
        return segmentation.extract(scan, config.segmentation)

    per_scan = np.empty((len(scans), repeat))
    for r in range(repeat):
        for k, scan in enumerate(scans):
            t0 = time.perf_counter()
            work(scan)
            per_scan[k, r] = time.perf_counter() - t0
    beams = [s.num_beams for s in scans]
    return {"stage": stage, "scans": len(scans),
            "beams": int(np.median(beams)) if beams else 0,
            **_stats(np.median(per_scan, axis=1))}
