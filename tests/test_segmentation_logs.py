"""Corner extraction on the real logs of ``../shared/data`` (skipped when absent).

* Every log: the output is well formed (finite corners, symmetric positive definite
  covariances) and there are corners to speak of.
* Intel with GMapping's corrected poses: a corner seen in one scan is seen again in the
  next, at the same place of the world and with the same bisector, as far as those poses
  allow (they are good to a few centimetres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from segmentation import extract
from vorslam.geometry import compose, wrap_angle
from vorslam.io.logs import open_log

pytestmark = pytest.mark.data

LOGS = {
    "intel": ("intel/intel-910scans-odom.clf", "sick"),
    "mit-csail": ("mit-csail/mit-csail.clf.gz", "sick"),
    "mines": ("urg04lx-mines/exp1.dat", "urg04lx"),
}


@pytest.mark.parametrize("name", sorted(LOGS))
@pytest.mark.slow
def test_real_log_corners_are_well_formed(shared_data: Path, name: str) -> None:
    relative, sensor = LOGS[name]
    counts = []
    for k, scan in enumerate(open_log(shared_data / relative)):
        if k % 3:  # a third of each log keeps the test quick
            continue
        found = extract(scan)
        assert found.noise_model == sensor
        corners = found.corners
        counts.append(len(corners))
        assert np.all(np.isfinite(corners.features))
        for cov in corners.cov:
            np.testing.assert_array_equal(cov, cov.T)
            assert np.all(np.linalg.eigvalsh(cov) > 0)
        assert np.all((corners.phi > -np.pi) & (corners.phi <= np.pi))
        # corners lie on the scan: within a few centimetres of one of its points
        for xy in corners.xy:
            assert np.min(np.hypot(*(found.points - xy).T)) < 0.2
    assert sum(counts) > 0.2 * len(counts)


@pytest.mark.slow
def test_intel_corners_are_reobserved_where_gmapping_puts_them(shared_data: Path) -> None:
    poses = np.loadtxt(shared_data / "intel" / "intel-910scans-gmapping-poses.txt")
    world = []
    for scan, pose in zip(open_log(shared_data / "intel" / "intel-910scans-odom.clf"), poses,
                          strict=True):
        assert abs(scan.timestamp - pose[0]) < 1e-3
        corners = extract(scan).corners
        world.append((compose(pose[1:], corners.features) if len(corners)
                      else np.zeros((0, 3)), corners.kind))
    seen = again = 0
    distance, turn = [], []
    for (here, kinds), (there, next_kinds) in zip(world[:-1], world[1:], strict=True):
        for k in range(len(here)):
            seen += 1
            if not len(there):
                continue
            gap = np.hypot(*(there[:, :2] - here[k, :2]).T)
            j = int(np.argmin(gap))
            if gap[j] < 0.3 and next_kinds[j] == kinds[k]:
                again += 1
                distance.append(gap[j])
                turn.append(abs(wrap_angle(there[j, 2] - here[k, 2])))
    assert seen > 500
    # measured: 55 % found again, median 2.9 cm and 0.7°
    assert again / seen > 0.4
    assert np.median(distance) < 0.05
    assert np.degrees(np.median(turn)) < 1.5
