"""Make a SLAM input out of a log whose odometry is a corrected trajectory (``vorslam
perturb``): the scans stay as they are, the odometry gets motion-proportional noise, and
the corrected trajectory is kept as the reference to evaluate against.

The GMapping-corrected CARMEN logs in ``../shared/data`` carry the corrected pose as their
odometry; SLAM on them as they are would be SLAM with perfect odometry. The noise added to
each increment ``u = ⊖o_{k-1} ⊕ o_k`` (increment frame) has standard deviations

    σ_xy = floor_xy + per_metre · d + per_radian_xy · |Δθ|
    σ_θ  = floor_θ + per_metre_θ · d + per_radian · |Δθ|

(``d`` the distance travelled in the step), like a wheel odometry whose error grows with
the motion; the noisy increments are integrated from the first pose.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vorslam.geometry import compose, relative, wrap_angle
from vorslam.io.carmen_writer import CarmenWriter
from vorslam.io.logs import open_log
from vorslam.io.options import LogOptions
from vorslam.io.tum import write_tum
from vorslam.scan import Scan


@dataclass(frozen=True)
class ProportionalNoise:
    """Odometry noise growing with the motion (stds per step, increment frame)."""

    floor_xy: float = 0.002  # m
    per_metre: float = 0.05  # m/m
    per_radian_xy: float = 0.01  # m/rad
    floor_theta: float = math.radians(0.1)  # rad
    per_metre_theta: float = math.radians(1.5)  # rad/m
    per_radian: float = 0.03  # rad/rad

    def sigmas(self, increment: np.ndarray) -> np.ndarray:
        """``(3,)`` stds ``(sx, sy, sθ)`` of the noise of one increment (m, m, rad)."""
        distance = float(np.hypot(increment[0], increment[1]))
        turn = abs(float(wrap_angle(increment[2])))
        sigma_xy = self.floor_xy + self.per_metre * distance + self.per_radian_xy * turn
        sigma_th = self.floor_theta + self.per_metre_theta * distance + self.per_radian * turn
        return np.array([sigma_xy, sigma_xy, sigma_th])


@dataclass(frozen=True)
class PerturbResult:
    """What :func:`perturb_log` wrote: the new log, the reference trajectory, the scans."""

    log: Path
    reference: Path
    scans: int
    skipped_no_odometry: int


def perturb_log(
    source: str | Path,
    target: str | Path,
    rng: np.random.Generator,
    noise: ProportionalNoise | None = None,
    options: LogOptions | None = None,
) -> PerturbResult:
    """Copy the scans of ``source`` to ``target`` (CARMEN ``ROBOTLASER1``) with noisy odometry.

    The reference trajectory (the source's odometry, i.e. its corrected poses) is written
    as TUM next to the new log (``<target stem>.reference.tum``), with the scans'
    timestamps verbatim. Scans without odometry cannot be perturbed: they are counted and
    left out. The ODOM lines of the source are not copied.
    """
    noise = noise or ProportionalNoise()
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    reference_path = target.with_name(target.name.split(".")[0] + ".reference.tum")
    reader = open_log(source, options or LogOptions())
    stamps: list[str] = []
    reference: list[np.ndarray] = []
    skipped = 0
    previous_true = previous_noisy = None
    with CarmenWriter(target) as writer:
        writer.comment(f"vorslam perturb {Path(source).name}: corrected odometry with "
                       f"motion-proportional noise {asdict(noise)}")
        writer.comment("reference trajectory: " + reference_path.name)
        for scan in reader:
            if scan.odometry is None:
                skipped += 1
                continue
            true_pose = np.asarray(scan.odometry, dtype=float)
            if previous_true is None:
                noisy = true_pose.copy()
            else:
                increment = relative(previous_true, true_pose)
                increment = increment + rng.standard_normal(3) * noise.sigmas(increment)
                increment[2] = wrap_angle(increment[2])
                noisy = compose(previous_noisy, increment)
            previous_true, previous_noisy = true_pose, noisy
            writer.robotlaser1(_with_odometry(scan, noisy))
            writer.odom(noisy, scan.timestamp)
            stamps.append(scan.stamp)
            reference.append(true_pose)
    write_tum(reference_path, stamps, np.asarray(reference).reshape(-1, 3))
    return PerturbResult(target, reference_path, len(stamps), skipped)


def _with_odometry(scan: Scan, odometry: np.ndarray) -> Scan:
    return Scan(index=scan.index, timestamp=scan.timestamp, angles=scan.angles,
                ranges=scan.ranges, valid=scan.valid, odometry=odometry,
                laser_pose=scan.laser_pose, max_range=scan.max_range,
                min_range=scan.min_range, sensor=scan.sensor, stamp=scan.stamp)
