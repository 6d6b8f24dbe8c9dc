"""Keyframe-to-keyframe registration factors (the laser's word on the motion when the
prediction is wheel odometry): against the simulator's true poses, the registered motion
between consecutive keyframes must be closer to the truth than the odometry it started
from, and its covariance must be SPD and cover the error."""

from __future__ import annotations

import numpy as np

from vorslam.geometry import relative
from vorslam.loops import LoopCloser
from vorslam.loops.config import LoopConfig
from vorslam.sim import load_world, simulate


class RecordingBackEnd:
    """Stands in for the graph: records the registrations, solves no loop."""

    def __init__(self) -> None:
        self.registrations: list[tuple[int, int, np.ndarray, np.ndarray]] = []

    def add_registration(self, scan_a, scan_b, rel, covariance) -> None:
        self.registrations.append((int(scan_a), int(scan_b), np.array(rel),
                                   np.array(covariance)))

    def close_loops(self, loops):
        return [False] * len(loops)

    def scan_pose(self, scan_index):
        raise AssertionError("no loop is expected")


def run_closer(worlds_dir, register: bool):
    sim = simulate(load_world(worlds_dir / "loop.geojson"), np.random.default_rng(5),
                   steps=160, noise="paper")
    closer = LoopCloser(LoopConfig(enabled=False))
    back_end = RecordingBackEnd()
    closer.back_end = back_end
    closer.register_keyframes = register
    odometry = sim.poses_odometry
    step_cov = np.diag([0.01**2, 0.01**2, np.deg2rad(4.0) ** 2])
    for k, scan in enumerate(sim.scans):
        increment = np.zeros(3) if k == 0 else relative(odometry[k - 1], odometry[k])
        closer.add_scan(k, odometry[k], step_cov * k, scan.points_robot(), increment,
                        step_cov)
    return sim, closer, back_end


def test_registration_beats_the_odometry_it_starts_from(worlds_dir) -> None:
    sim, closer, back_end = run_closer(worlds_dir, register=True)
    assert len(back_end.registrations) >= 0.5 * (closer.num_keyframes - 1)
    odometry_err, registered_err, nees = [], [], []
    for a, b, rel, cov in back_end.registrations:
        truth = relative(sim.poses_true[a], sim.poses_true[b])
        guess = relative(sim.poses_odometry[a], sim.poses_odometry[b])
        odometry_err.append(np.abs(np.angle(np.exp(1j * (guess[2] - truth[2])))))
        error = relative(truth, rel)
        registered_err.append(abs(error[2]))
        assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
        # The error in the parent (keyframe a) frame, where the covariance is written.
        c, s = np.cos(truth[2]), np.sin(truth[2])
        diff = np.array([c * error[0] - s * error[1], s * error[0] + c * error[1], error[2]])
        nees.append(float(diff @ np.linalg.solve(cov, diff)))
    # Heading is what the odometry loses (4 degrees per step) and the laser keeps.
    assert np.mean(registered_err) < 0.25 * np.mean(odometry_err)
    # Conservative (the covariance is inflated like a loop's): mean NEES below 3 (dof).
    assert np.mean(nees) < 3.0


def test_no_registration_when_switched_off(worlds_dir) -> None:
    _, closer, back_end = run_closer(worlds_dir, register=False)
    assert closer.num_keyframes > 5
    assert back_end.registrations == []
