"""Simulating a run in a world: true poses, noisy odometry, laser scans, and the files of
``vorslam simulate`` (docs/method.md section 5). Simulating is pure and in memory
(:func:`simulate`); :func:`write_simulation` is the one function that writes files.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from vorslam._version import __version__
from vorslam.geometry import compose, relative
from vorslam.scan import Scan
from vorslam.sim.corners import TrueCorners
from vorslam.sim.laser import LaserModel, scan_ranges
from vorslam.sim.motion import MAX_TURN, OdometryNoise, noisy_odometry, odometry_noise, true_poses
from vorslam.sim.world import World

SCAN_PERIOD = 0.2
"""Time between scans, s (the paper's 200 ms)."""

SENSOR = "urg04lx"

LOG_NAME = "log.clf"
GROUNDTRUTH_NAME = "groundtruth.tum"
CORNERS_NAME = "corners.csv"
PARAMETERS_NAME = "simulation.json"
CORNERS_HEADER = "id,x,y,phi,kind,angle"


@dataclass(frozen=True, eq=False)
class Simulation:
    """One simulated run, in memory.

    Attributes:
        world: the world driven in.
        poses_true: ``(K, 3)`` true robot poses, world frame (m, rad).
        poses_odometry: ``(K, 3)`` noisy odometry poses, odometry frame (m, rad); the odometry
            frame coincides with the world frame at the first pose (``o_0 = x_0``).
        scans: ``K`` scans (``sensor="urg04lx"``), each with ``odometry`` = its odometry pose;
            ranges are 0 where not valid.
        timestamps: ``(K,)`` scan times, s, from 0.
        noise: the odometry noise used.
        laser: the sensor model used.
        laser_pose: ``(3,)`` laser pose on the robot (m, rad).
        seed: the seed of the random generator, if known (written into the log header).
        range_noise: whether range noise was added.
        quantised: whether ranges were rounded to the sensor's 1 mm.
        max_turn: largest heading change per step, rad.
        period: time between scans, s.
    """

    world: World
    poses_true: np.ndarray
    poses_odometry: np.ndarray
    scans: list[Scan]
    timestamps: np.ndarray
    noise: OdometryNoise
    laser: LaserModel
    laser_pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    seed: int | None = None
    range_noise: bool = True
    quantised: bool = True
    max_turn: float = MAX_TURN
    period: float = SCAN_PERIOD

    def __len__(self) -> int:
        return len(self.scans)

    @property
    def corners(self) -> TrueCorners:
        """The world's true corners."""
        return self.world.corners

    @property
    def distance_driven(self) -> float:
        """Length of the true trajectory, m."""
        return float(np.sum(np.hypot(*np.diff(self.poses_true[:, :2], axis=0).T)))

    def parameters(self) -> dict:
        """Everything needed to repeat the run (what ``simulation.json`` holds)."""
        return {
            "world": self.world.source,
            "world_name": self.world.name,
            "seed": self.seed,
            "steps": len(self),
            "scan_period_s": self.period,
            "speed_m_per_step": self.world.speed,
            "laps": self.world.laps,
            "path_closed": self.world.closed,
            "max_turn_deg": round(math.degrees(self.max_turn), 9),
            "distance_driven_m": self.distance_driven,
            "odometry_noise": self.noise.as_dict(),
            "laser_pose": [float(v) for v in self.laser_pose],
            "sensor": {"name": SENSOR, **asdict(self.laser),
                       "fov_deg": math.degrees(self.laser.fov),
                       "range_noise": self.range_noise, "quantised": self.quantised},
            "corners": len(self.corners),
            "version": __version__,
        }


def simulate(
    world: World,
    rng: np.random.Generator | int | None,
    steps: int | None = None,
    noise: OdometryNoise | str = "default",
    laser: LaserModel | None = None,
    laser_pose: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    range_noise: bool = True,
    quantise: bool = True,
    max_turn: float = MAX_TURN,
    period: float = SCAN_PERIOD,
) -> Simulation:
    """Drive ``world``'s path and simulate the laser and the odometry (in memory).

    Args:
        world: the world (see :func:`vorslam.sim.world.load_world`).
        rng: the random generator (an int is taken as the seed of a new one and recorded).
            It is split into two independent streams, range noise and odometry noise, so
            changing one model leaves the other's samples unchanged. None only when no noise
            is asked for.
        steps: number of scans; None drives the path's ``laps``.
        noise: odometry noise, a :class:`OdometryNoise` or a profile name (``default``,
            ``paper``, ``none``, ``"sx,sy,sth_deg"``).
        laser: the sensor model (default: the URG-04LX of :class:`LaserModel`).
        laser_pose: ``(3,)`` laser pose on the robot (m, rad).
        range_noise: add the sensor's range noise.
        quantise: round ranges to the sensor's 1 mm (off: exact ranges, for tests).
        max_turn: largest heading change per step, rad.
        period: time between scans, s.
    """
    noise = odometry_noise(noise)
    laser = laser or LaserModel()
    laser_pose = np.asarray(laser_pose, dtype=float).reshape(3)
    seed = None
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        seed = int(rng)
        rng = np.random.default_rng(seed)
    if rng is None:
        if range_noise or not noise.is_zero:
            raise ValueError("simulate: noise asked for but no random generator given")
        range_rng = odometry_rng = None
    else:
        range_rng, odometry_rng = rng.spawn(2)

    poses_true = true_poses(world.path, world.speed, world.closed, world.laps, steps, max_turn)
    poses_odometry = noisy_odometry(poses_true, noise, odometry_rng)
    laser_world = compose(poses_true, laser_pose)
    timestamps = np.round(np.arange(len(poses_true)) * period, 9)
    angles = laser.angles
    angles.flags.writeable = False  # shared by every scan
    scans = []
    for k in range(len(poses_true)):
        exact = scan_ranges(world.edges, laser_world[k], laser)
        ranges, valid = laser.measure(exact, range_rng if range_noise else None, quantise)
        scans.append(Scan(
            index=k, timestamp=float(timestamps[k]), angles=angles, ranges=ranges, valid=valid,
            odometry=poses_odometry[k].copy(), laser_pose=laser_pose.copy(),
            max_range=laser.max_range, min_range=laser.min_range, sensor=SENSOR,
            stamp=repr(float(timestamps[k])),
        ))
    return Simulation(
        world=world, poses_true=poses_true, poses_odometry=poses_odometry, scans=scans,
        timestamps=timestamps, noise=noise, laser=laser, laser_pose=laser_pose, seed=seed,
        range_noise=range_noise, quantised=quantise, max_turn=max_turn, period=period,
    )


def log_header(simulation: Simulation) -> str:
    """The first line of ``log.clf`` (without ``# ``): the readers recognise simulated logs by
    it."""
    seed = "none" if simulation.seed is None else str(simulation.seed)
    return (f"vorslam simulate {simulation.world.source} seed={seed} "
            f"noise={simulation.noise.name} version={__version__}")


def write_simulation(simulation: Simulation, out_dir: str | Path) -> dict[str, Path]:
    """Write ``log.clf``, ``groundtruth.tum``, ``corners.csv`` and ``simulation.json`` into
    ``out_dir`` (created if needed); returns the paths written, by name.

    ``log.clf``: a header comment (:func:`log_header`), ``PARAM`` lines, then per scan one
    ``ROBOTLASER1`` (robot pose = odometry, laser pose = odometry ⊕ laser pose, "no return"
    as 0) and one ``ODOM`` line. ``groundtruth.tum``: ``timestamp x y z qx qy qz qw`` per scan
    (z = 0), the true pose, with the same timestamps as the log. ``corners.csv``:
    ``id,x,y,phi,kind,angle``.
    """
    from vorslam.io.carmen_writer import CarmenWriter
    from vorslam.io.tum import write_tum

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "log": out_dir / LOG_NAME,
        "groundtruth": out_dir / GROUNDTRUTH_NAME,
        "corners": out_dir / CORNERS_NAME,
        "parameters": out_dir / PARAMETERS_NAME,
    }
    period = simulation.period
    odometry = simulation.poses_odometry
    increments = relative(odometry[:-1], odometry[1:]).reshape(-1, 3)
    with CarmenWriter(paths["log"]) as log:
        log.comment(log_header(simulation))
        log.param("robot_front_laser_max", simulation.laser.max_range)
        # CARMEN's offset is the laser's forward offset only; ROBOTLASER1 carries the full pose.
        log.param("robot_frontlaser_offset", float(simulation.laser_pose[0]))
        for k, scan in enumerate(simulation.scans):
            log.robotlaser1(scan, no_return=0.0)
            if k == 0:
                tv = rv = 0.0
            else:
                tv = math.hypot(increments[k - 1, 0], increments[k - 1, 1]) / period
                rv = increments[k - 1, 2] / period
            log.odom(scan.odometry, scan.timestamp, tv=tv, rv=rv)

    write_tum(paths["groundtruth"], [scan.stamp for scan in simulation.scans],
              simulation.poses_true)

    corners = simulation.corners
    with open(paths["corners"], "w", encoding="ascii") as csv:
        csv.write(CORNERS_HEADER + "\n")
        for i in range(len(corners)):
            x, y = corners.xy[i]
            csv.write(f"{i},{_num(x)},{_num(y)},{_num(corners.phi[i])},{corners.kind[i]},"
                      f"{_num(corners.angle[i])}\n")

    with open(paths["parameters"], "w", encoding="utf-8") as out:
        json.dump(simulation.parameters(), out, indent=2)
        out.write("\n")
    return paths


def _num(value: float) -> str:
    """Shortest text that reads back as exactly ``value``."""
    text = repr(float(value))
    if text == "-0.0":
        return "0"
    return text[:-2] if text.endswith(".0") else text
