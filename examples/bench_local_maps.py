"""Benchmark: local-map work per SLAM step on a synthetic arched corridor.

A straight corridor 2.4 m wide with pillars every 3 m on each wall (staggered), whose two
front corners are the features (a few hundred along the corridor). The robot drives down
the middle at 0.1 m per step; each step it sees ~700 wall points (240 deg, 4 m, 1 cm
noise) and the 3-6 pillar corners within 3.5 m. Feature estimates carry a small error
that changes every step (as EKF corrections would), so nothing is cached across steps.

Timed per step, as the pipeline calls them (docs/method.md steps 3 and 9): ``partition_scan``,
one ``integrate`` per observed corner (its part of the scan in its frame), ``add_feature``
+ ``integrate`` + ``transfer_to_new`` for a corner seen for the first time, and
``repartition`` every ``repartition_every`` steps; cutting the scan into its parts (the
pipeline's work) is timed with them. Prints the median and p95 per step (all steps, and
the steps with 80-120 features; wall and CPU time), the module's calls alone, one
``integrate``, ``transfer_to_new`` and ``repartition`` alone, the amortised mean, and the
local maps' memory at the end.

    python examples/bench_local_maps.py [--pillars 75] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vorslam.geometry import inverse_transform_points
from vorslam.voronoi import LocalMapConfig, LocalMaps, partition_scan

WIDTH = 2.4          # m, wall to wall
PITCH = 3.0          # m, pillar spacing on one wall
PILLAR_DEPTH = 0.25  # m, how far a pillar stands out of its wall
PILLAR_WIDTH = 0.4   # m
MAX_RANGE = 4.0      # m, URG-04LX
FOV = np.deg2rad(240.0)
BEAMS = 682
CORNER_RANGE = 3.5   # m, corners farther away are not extracted
STEP = 0.1           # m per step


def corridor(pillars_per_wall: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall outline points ``(P, 2)`` (dense, 5 mm) and the features ``(n, 3)``."""
    outline, features = [], []
    for side in (-1.0, 1.0):
        wall_y = side * WIDTH / 2
        face_y = wall_y - side * PILLAR_DEPTH
        offset = 0.0 if side < 0 else PITCH / 2
        length = pillars_per_wall * PITCH + PITCH
        xs = np.arange(0.0, length, 0.005)
        x0 = offset + PITCH * np.arange(pillars_per_wall) + PITCH / 2
        in_pillar = np.zeros(len(xs), dtype=bool)
        for a in x0:
            in_pillar |= (xs >= a - PILLAR_WIDTH / 2) & (xs <= a + PILLAR_WIDTH / 2)
            for x in (a - PILLAR_WIDTH / 2, a + PILLAR_WIDTH / 2):
                ys = np.arange(min(wall_y, face_y), max(wall_y, face_y), 0.005)
                outline.append(np.c_[np.full(len(ys), x), ys])
                # convex corner: the bisector points out of the pillar, into the corridor
                phi = np.arctan2(-side, -1.0 if x < a else 1.0)
                features.append((x, face_y, phi))
        outline.append(np.c_[xs, np.where(in_pillar, face_y, wall_y)])
    return np.concatenate(outline), np.array(features)


def scan_from(pose: np.ndarray, outline: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """~700 points ``(N, 2)`` in the robot frame: per beam the nearest outline point."""
    local = inverse_transform_points(pose, outline)
    r = np.hypot(local[:, 0], local[:, 1])
    a = np.arctan2(local[:, 1], local[:, 0])
    keep = (r < MAX_RANGE) & (np.abs(a) < FOV / 2)
    r, a = r[keep], a[keep]
    beam = np.floor((a + FOV / 2) / (FOV / BEAMS)).astype(int)
    order = np.lexsort((r, beam))
    first = np.r_[True, beam[order][1:] != beam[order][:-1]]
    r, a = r[order][first], a[order][first]
    r = r + rng.normal(0.0, 0.01, len(r))
    return np.c_[r * np.cos(a), r * np.sin(a)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pillars", type=int, default=75, help="pillars per wall")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)

    outline, truth = corridor(args.pillars)
    config = LocalMapConfig()
    maps = LocalMaps(config)
    estimate_error = np.c_[rng.normal(0.0, 0.02, (len(truth), 2)),
                           rng.normal(0.0, 0.01, len(truth))]
    known: list[int] = []
    step_ms, step_cpu_ms, repartition_ms, repartition_step = [], [], [], []
    corners_seen, sizes, scan_sizes = [], [], []
    parts: dict[str, list[float]] = {"partition": [], "integrate": [], "transfer": [],
                                     "own": []}
    length = args.pillars * PITCH + PITCH / 2
    steps = int((length - 1.0) / STEP)
    for k in range(steps):
        pose = np.array([0.5 + k * STEP, rng.normal(0.0, 0.05), rng.normal(0.0, 0.03)])
        points_robot = scan_from(pose, outline, rng)
        scan_sizes.append(len(points_robot))
        rel = inverse_transform_points(pose, truth[:, :2])
        visible = np.flatnonzero((np.hypot(rel[:, 0], rel[:, 1]) < CORNER_RANGE)
                                 & (np.abs(np.arctan2(rel[:, 1], rel[:, 0])) < FOV / 2))
        observed = np.c_[rel[visible] + rng.normal(0.0, 0.01, (len(visible), 2)),
                         truth[visible, 2] - pose[2]]
        # the filter's map: truth plus an error that drifts a little every step
        estimate_error += np.c_[rng.normal(0.0, 0.001, (len(truth), 2)),
                                rng.normal(0.0, 0.0005, len(truth))]
        known_set = set(known)
        new = [int(i) for i in visible if i not in known_set]
        ids = np.array(known + new, dtype=np.int64)
        features_world = truth[ids] + estimate_error[ids]

        wall0, cpu0 = time.perf_counter(), time.process_time()
        labels = partition_scan(points_robot, observed[:, :2])
        wall1 = time.perf_counter()
        integrate_s = transfer_s = 0.0
        for j, fid in enumerate(visible.tolist()):
            part_feature = inverse_transform_points(observed[j], points_robot[labels == j])
            t0 = time.perf_counter()
            if fid in new:
                maps.add_feature(fid)
            maps.integrate(fid, part_feature, features_world, ids)
            t1 = time.perf_counter()
            integrate_s += t1 - t0
            if fid in new:
                maps.transfer_to_new(fid, features_world, ids)
                transfer_s += time.perf_counter() - t1
                parts["transfer"].append(1e3 * (time.perf_counter() - t1))
        wall2 = time.perf_counter()
        parts["partition"].append(1e3 * (wall1 - wall0))
        parts["integrate"].append(1e3 * integrate_s / max(len(visible), 1))
        parts["own"].append(1e3 * (wall1 - wall0 + integrate_s + transfer_s))
        if (k + 1) % config.repartition_every == 0:
            maps.repartition(features_world, ids)
            repartition_ms.append(1e3 * (time.perf_counter() - wall2))
        step_ms.append(1e3 * (time.perf_counter() - wall0))
        step_cpu_ms.append(1e3 * (time.process_time() - cpu0))
        repartition_step.append((k + 1) % config.repartition_every == 0)
        known += new
        corners_seen.append(len(visible))
        sizes.append(len(known))

    step_ms_array, cpu_array = np.array(step_ms), np.array(step_cpu_ms)
    plain = ~np.array(repartition_step)
    window = (np.array(sizes) >= 80) & (np.array(sizes) <= 120) & plain
    print(f"corridor: {length:.0f} m, {len(truth)} features, {steps} steps, scans of "
          f"{np.median(scan_sizes):.0f} points (median), {np.min(corners_seen)}-"
          f"{np.max(corners_seen)} corners per scan (median {np.median(corners_seen):.0f})")
    print(f"config: voxel {config.voxel_size} m, cap {config.max_voxels_per_cell} voxels, "
          f"max distance {config.max_point_distance} m, repartition every "
          f"{config.repartition_every} steps")
    print("per step, partition + parts + integrate + transfer (repartition steps excluded):")
    print(f"  all steps:            wall median {np.median(step_ms_array[plain]):.3f} ms, p95 "
          f"{np.percentile(step_ms_array[plain], 95):.3f} ms; cpu median "
          f"{np.median(cpu_array[plain]):.3f} ms")
    print(f"  at 80-120 features:   wall median {np.median(step_ms_array[window]):.3f} ms, "
          f"cpu median {np.median(cpu_array[window]):.3f} ms ({window.sum()} steps)")
    own = np.array(parts["own"])
    print(f"  the module's calls alone (without cutting the scan into parts): median "
          f"{np.median(own[plain]):.3f} ms, at 80-120 features {np.median(own[window]):.3f} ms")
    print(f"  partition_scan alone: median {np.median(parts['partition']):.3f} ms; one "
          f"integrate: median {np.median(parts['integrate']):.3f} ms; "
          f"transfer_to_new ({len(parts['transfer'])} calls): median "
          f"{np.median(parts['transfer']):.3f} ms")
    print(f"repartition ({len(repartition_ms)} calls): median {np.median(repartition_ms):.2f} ms, "
          f"last {repartition_ms[-1]:.2f} ms at {sizes[-1]} features")
    print(f"amortised mean per step incl. repartition: wall {np.mean(step_ms_array):.3f} ms, "
          f"cpu {np.mean(cpu_array):.3f} ms")
    print(f"local maps at the end: {maps.total_points()} voxels, {maps.total_count()} points, "
          f"{maps.memory_bytes() / 1e6:.2f} MB")
    print(f"stats: {maps.stats}")


if __name__ == "__main__":
    main()
