"""Corner extraction on simulated scans of the project's worlds, against the true corners.

* Recall: a true corner within 3 m of the laser counts as *visible* when, with the
  simulator's noise-free ranges, the vertex is in line of sight inside the field of view
  and the beams hitting each of its two walls cover the first 0.3 m from the vertex
  (hits within 5 cm of the vertex and of 0.3 m, no gap over 5 cm); corners whose opening
  lies outside the configured band are not features and are not counted. At least 95 %
  of the visible corners must be detected (a detection within 0.15 m).
* False detections: at most 2 % of all detections farther than 0.15 m from every true
  corner.
* Covariance honesty: the mean NEES of the detections matched to a true corner (within
  0.15 m, vertex within 3 m: the range where the recall is required) lies in the 95 %
  chi-square band of the mean of N 3-DOF samples, and a covariance scaled by 1.5 or 1/1.5
  would not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from segmentation import SegmentationConfig, extract
from vorslam.geometry import compose, relative, wrap_angle
from vorslam.sim.laser import cast_rays, scan_ranges
from vorslam.sim.simulate import simulate
from vorslam.sim.world import load_world

WORLDS = ("square_room", "loop", "arched_corridor")
RADIUS = 3.0        # m, true corners considered
WALL_SEEN = 0.3     # m of each wall that must be visible
COVER_GAP = 0.05    # m, largest gap between the hits covering a wall
MATCH = 0.15        # m, a detection matches a true corner this close


def visible_corners(world, laser_world: np.ndarray, exact: np.ndarray, laser,
                    config: SegmentationConfig) -> np.ndarray:
    """Indices of the true corners visible from the laser pose (module docstring)."""
    corners = world.corners
    offset = corners.xy - laser_world[:2]
    distance = np.hypot(*offset.T)
    bearing = np.asarray(wrap_angle(np.arctan2(offset[:, 1], offset[:, 0]) - laser_world[2]))
    between = np.where(corners.angle < np.pi, corners.angle, 2 * np.pi - corners.angle)
    candidates = np.flatnonzero(
        (distance <= RADIUS) & (np.abs(bearing) <= laser.fov / 2)
        & (between >= config.corner_min_angle) & (between <= config.corner_max_angle))
    if not candidates.size:
        return candidates
    sight = cast_rays(world.edges, laser_world[:2],
                      np.arctan2(offset[candidates, 1], offset[candidates, 0]))
    candidates = candidates[sight >= distance[candidates] - 0.01]
    directions = laser_world[2] + laser.angles
    hit = np.isfinite(exact) & (exact < laser.max_range)
    hits = laser_world[:2] + exact[hit, None] * np.column_stack(
        (np.cos(directions[hit]), np.sin(directions[hit])))
    visible = []
    for k in candidates:
        for side in (-1.0, 1.0):
            wall = corners.phi[k] + side * corners.angle[k] / 2  # walls bound the free sector
            u = np.array([np.cos(wall), np.sin(wall)])
            rel = hits - corners.xy[k]
            along = rel @ u
            on_wall = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0]) < 2e-3
            covered = np.sort(along[on_wall & (along >= -1e-3) & (along <= WALL_SEEN + 1e-3)])
            if (covered.size < 2 or covered[0] > COVER_GAP
                    or covered[-1] < WALL_SEEN - COVER_GAP
                    or np.max(np.diff(np.r_[0.0, covered, WALL_SEEN])) > COVER_GAP):
                break
        else:
            visible.append(k)
    return np.array(visible, dtype=int)


@pytest.fixture(scope="module")
def runs(worlds_dir: Path) -> dict:
    """One default simulated run per world (seeded): the world and its scans."""
    out = {}
    for seed, name in enumerate(WORLDS):
        world = load_world(worlds_dir / f"{name}.geojson")
        out[name] = (world, simulate(world, seed))
    return out


@pytest.mark.slow
def test_recall_and_false_detections(runs: dict) -> None:
    config = SegmentationConfig()
    report = {}
    for name, (world, sim) in runs.items():
        true_xy = world.corners.xy
        visible = found = detected = false = 0
        for k, scan in enumerate(sim.scans):
            laser_world = compose(sim.poses_true[k], sim.laser_pose)
            exact = scan_ranges(world.edges, laser_world, sim.laser)
            eligible = visible_corners(world, laser_world, exact, sim.laser, config)
            corners = extract(scan, config).corners
            xy_world = compose(sim.poses_true[k], corners.features)[:, :2] if len(corners) \
                else np.zeros((0, 2))
            gap = np.hypot(xy_world[:, None, 0] - true_xy[None, :, 0],
                           xy_world[:, None, 1] - true_xy[None, :, 1])
            detected += len(corners)
            false += int(np.sum(gap.min(axis=1) > MATCH)) if len(corners) else 0
            visible += len(eligible)
            if len(corners):
                found += int(np.sum(gap[:, eligible].min(axis=0) <= MATCH))
        report[name] = (visible, found / max(visible, 1), detected, false / max(detected, 1))
    visible = sum(v[0] for v in report.values())
    assert visible > 2000, report  # the test must see enough corners to mean something
    for name, (count, recall, _detections, false_rate) in report.items():
        assert count > 50, (name, report)
        assert recall >= 0.95, (name, report)
        assert false_rate <= 0.02, (name, report)


@pytest.mark.slow
def test_corner_covariance_is_honest(runs: dict) -> None:
    """Over the ~1400 noisy scans of the three runs (one per true pose)."""
    config = SegmentationConfig()
    nees = []
    scans = 0
    for world, sim in runs.values():
        truth_world = world.corners.features
        for k, scan in enumerate(sim.scans):
            scans += 1
            corners = extract(scan, config).corners
            if not len(corners):
                continue
            truth = relative(sim.poses_true[k], truth_world)  # robot frame
            gap = np.hypot(corners.xy[:, None, 0] - truth[None, :, 0],
                           corners.xy[:, None, 1] - truth[None, :, 1])
            nearest = gap.argmin(axis=1)
            for i in np.flatnonzero(gap[np.arange(len(corners)), nearest] <= MATCH):
                j = nearest[i]
                if np.hypot(*truth[j, :2]) > RADIUS:
                    continue
                error = corners.features[i] - truth[j]
                error[2] = wrap_angle(error[2])
                nees.append(error @ np.linalg.solve(corners.cov[i], error))
    assert scans >= 1000
    n = len(nees)
    assert n >= 1000
    mean = float(np.mean(nees))
    low, high = chi2.ppf([0.025, 0.975], 3 * n) / n
    assert low < mean < high, (mean, low, high, n)
    # the test would catch a covariance 1.5 times too small or too large
    assert not low < mean * 1.5 < high
    assert not low < mean / 1.5 < high
