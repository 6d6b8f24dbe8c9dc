"""The covariance that sizes the loop closer's search windows when the factor graph runs.

The filter's robot covariance shrinks with every corner update; on real logs it ends up
claiming centimetres where the drift is metres, and a loop searched in a window that small
is never found. With the graph the closer is therefore given the motion chained since the
last loop: its trace is at least the sum of the traces of the per-step motion covariances
(propagation only adds the heading's lever arm), whatever the corners said.
"""

from __future__ import annotations

import numpy as np

from vorslam.config import preset
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate


def test_search_covariance_is_the_chained_motion_not_the_filters(worlds_dir) -> None:
    sim = simulate(load_world(worlds_dir / "arched_corridor.geojson"),
                   np.random.default_rng(3), steps=120)
    slam = SLAM(preset("default"), simulated=True)
    handed, motion_traces = [], []
    closer_add_scan = None

    def spy(index, pose_world, pose_cov, *args, **kwargs):
        handed.append(np.array(pose_cov))
        motion_traces.append(float(np.trace(slam._last_increment_cov)))
        return closer_add_scan(index, pose_world, pose_cov, *args, **kwargs)

    for number, scan in enumerate(sim.scans):
        slam.step(scan)
        if number == 0:
            closer_add_scan = slam.loops.add_scan
            slam.loops.add_scan = spy
    assert slam.loop_events() == 0, "the corridor's one pass closes no loop"
    assert len(handed) > 100
    # The first scan is known exactly; every step after it adds its motion's covariance
    # (at least its trace).
    lower_bound = np.cumsum(motion_traces)
    traces = np.array([np.trace(c) for c in handed])
    assert np.all(traces >= lower_bound - 1e-12)
    # The filter, updated by the corridor's corners, claims far less.
    assert np.trace(slam.ekf.robot_covariance) < 0.5 * traces[-1]
    assert all(np.allclose(c, c.T) and np.all(np.linalg.eigvalsh(c) > 0) for c in handed)
