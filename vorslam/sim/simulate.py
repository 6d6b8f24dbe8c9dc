"""Simulating a run in a world: true poses, noisy odometry, laser scans, and the files of
``vorslam simulate`` (docs/method.md section 5). Simulating is pure and in memory
(:func:`simulate`); :func:`write_simulation` is the one function that writes files.

Disturbances, for tests of tracking loss and map recovery:

- a **blackout** (:class:`TimeWindow`): no scans in ``[start, start + duration)`` s from the
  first scan; the robot keeps driving and its odometry keeps integrating, so the first
  scan after it carries the odometry of the whole gap (``ODOM`` lines go on being written);
- a **kidnap** (:class:`Kidnap`): at a step the robot is carried by an offset in its own
  frame, unseen by the odometry (:mod:`vorslam.sim.motion`); the ground truth has it;
- **fixes** (:class:`FixModel`): absolute positions at a rate, the true position (linear
  between steps) plus N(0, sigma²) per coordinate, none during the outages.

Each draws from its own random stream, so adding a blackout, fixes or outages leaves the
other scans' ranges and odometry unchanged.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from vorslam._version import __version__
from vorslam.errors import VorSLAMError
from vorslam.fixes import Fixes
from vorslam.geometry import compose, inverse, relative
from vorslam.scan import Scan
from vorslam.sim.corners import TrueCorners
from vorslam.sim.laser import LaserModel, scan_ranges
from vorslam.sim.motion import MAX_TURN, OdometryNoise, noisy_odometry, odometry_noise, true_poses
from vorslam.sim.world import World, free_region

SCAN_PERIOD = 0.2
"""Time between scans, s (the paper's 200 ms)."""

SENSOR = "urg04lx"

LOG_NAME = "log.clf"
GROUNDTRUTH_NAME = "groundtruth.tum"
CORNERS_NAME = "corners.csv"
PARAMETERS_NAME = "simulation.json"
FIXES_NAME = "fixes.txt"
CORNERS_HEADER = "id,x,y,phi,kind,angle"

_TIME_EPS = 1e-9  # s: scan times are rounded to 1e-9 s


class DisturbanceError(VorSLAMError, ValueError):
    """A disturbance the simulated run cannot have (a kidnap into a wall, after the end)."""


@dataclass(frozen=True)
class TimeWindow:
    """The interval ``[start, start + duration)``, s from the first scan."""

    start: float
    duration: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start) and self.start >= 0.0):
            raise ValueError(f"a window's start must be a number >= 0 s, got {self.start!r}")
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f"a window's duration must be a number > 0 s, got "
                             f"{self.duration!r}")

    def covers(self, times: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: which of ``times (N,)`` (s) fall in the window."""
        times = np.asarray(times, dtype=float)
        return ((times >= self.start - _TIME_EPS)
                & (times < self.start + self.duration - _TIME_EPS))

    def as_dict(self) -> dict:
        return {"start_s": self.start, "duration_s": self.duration}


@dataclass(frozen=True)
class Kidnap:
    """At drive step ``step`` (the scan index when no scan was dropped) the robot is carried
    by ``offset = (dx, dy, dtheta)`` in its own frame (m, m, rad)."""

    step: int
    offset: tuple[float, float, float]

    def __post_init__(self) -> None:
        if isinstance(self.step, bool) or not isinstance(self.step, (int, np.integer)) \
                or self.step < 1:
            raise ValueError(f"a kidnap's step must be an integer >= 1, got {self.step!r}")
        offset = tuple(float(v) for v in self.offset)
        if len(offset) != 3 or not all(math.isfinite(v) for v in offset):
            raise ValueError(f"a kidnap's offset must be 3 finite numbers, got {self.offset!r}")
        object.__setattr__(self, "offset", offset)

    def as_dict(self) -> dict:
        return {"step": int(self.step), "offset": list(self.offset)}


@dataclass(frozen=True)
class FixModel:
    """Absolute fixes: ``rate`` Hz from t = 0, standard deviation ``sigma`` m per coordinate,
    none in the ``outages``."""

    rate: float
    sigma: float
    outages: tuple[TimeWindow, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0.0):
            raise ValueError(f"the fix rate must be a number > 0 Hz, got {self.rate!r}")
        if not (math.isfinite(self.sigma) and self.sigma >= 0.0):
            raise ValueError(f"the fix sigma must be a number >= 0 m, got {self.sigma!r}")
        object.__setattr__(self, "outages", tuple(self.outages))

    def as_dict(self) -> dict:
        return {"rate_hz": self.rate, "sigma_m": self.sigma,
                "outages": [w.as_dict() for w in self.outages]}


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
        blackouts: the windows without scans.
        kidnaps: where the robot was carried.
        fixes: the simulated absolute fixes (world frame), or None.
        fix_model: how they were made, or None.
        odometry_stream: ``(S, 4)`` ``(t, x, y, theta)`` odometry at every drive step,
            also those without a scan (None: only at the scans); ``ODOM`` lines of the log.
        steps_driven: drive steps, scans dropped in blackouts included.
        driven: distance the wheels drove, m (None: the length of ``poses_true``).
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
    blackouts: tuple[TimeWindow, ...] = ()
    kidnaps: tuple[Kidnap, ...] = ()
    fixes: Fixes | None = None
    fix_model: FixModel | None = None
    odometry_stream: np.ndarray | None = None
    steps_driven: int | None = None
    driven: float | None = None

    def __len__(self) -> int:
        return len(self.scans)

    @property
    def corners(self) -> TrueCorners:
        """The world's true corners."""
        return self.world.corners

    @property
    def distance_driven(self) -> float:
        """Length of the true trajectory, m (driven: kidnap carries and blackouts count as
        the robot drove them)."""
        if self.driven is not None:
            return self.driven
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
            **self._disturbances(),
        }

    def _disturbances(self) -> dict:
        """The disturbances, only those used (an undisturbed run's file is unchanged)."""
        out: dict = {}
        if self.blackouts or self.kidnaps:
            out["steps_driven"] = self.steps_driven
        if self.blackouts:
            out["blackouts"] = [w.as_dict() for w in self.blackouts]
        if self.kidnaps:
            out["kidnaps"] = [k.as_dict() for k in self.kidnaps]
        if self.fix_model is not None:
            out["fixes"] = {**self.fix_model.as_dict(),
                            "count": 0 if self.fixes is None else len(self.fixes)}
        return out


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
    blackouts: tuple[TimeWindow, ...] | list[TimeWindow] = (),
    kidnaps: tuple[Kidnap, ...] | list[Kidnap] = (),
    fixes: FixModel | None = None,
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
        blackouts: windows without scans (module docstring).
        kidnaps: steps where the robot is carried, unseen by the odometry; refused (a
            :class:`DisturbanceError`) when the robot would land in a wall or cross one
            driving back.
        fixes: simulate absolute fixes with this model (needs a random generator when its
            sigma is not 0).
    """
    noise = odometry_noise(noise)
    laser = laser or LaserModel()
    laser_pose = np.asarray(laser_pose, dtype=float).reshape(3)
    seed = None
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        seed = int(rng)
        rng = np.random.default_rng(seed)
    if rng is None:
        if range_noise or not noise.is_zero or (fixes is not None and fixes.sigma > 0):
            raise ValueError("simulate: noise asked for but no random generator given")
        range_rng = odometry_rng = fix_rng = None
    else:
        # spawn(3) gives the same first two streams as spawn(2): undisturbed logs unchanged.
        range_rng, odometry_rng, fix_rng = rng.spawn(3)
    blackouts = tuple(blackouts)
    kidnaps = tuple(sorted(kidnaps, key=lambda k: k.step))
    offsets = {k.step: np.array(k.offset) for k in kidnaps}
    if len(offsets) < len(kidnaps):
        raise DisturbanceError("simulate: two kidnaps at the same step")

    poses_true = true_poses(world.path, world.speed, world.closed, world.laps, steps, max_turn,
                            offsets)
    _check_kidnaps(world, poses_true, kidnaps)
    poses_odometry = noisy_odometry(poses_true, noise, odometry_rng, offsets)
    laser_world = compose(poses_true, laser_pose)
    timestamps = np.round(np.arange(len(poses_true)) * period, 9)
    dropped = np.zeros(len(poses_true), dtype=bool)
    for window in blackouts:
        dropped |= window.covers(timestamps)
    angles = laser.angles
    angles.flags.writeable = False  # shared by every scan
    scans = []
    for k in range(len(poses_true)):
        # Dropped scans are measured too, so the range noise of the others does not change.
        exact = scan_ranges(world.edges, laser_world[k], laser)
        ranges, valid = laser.measure(exact, range_rng if range_noise else None, quantise)
        if dropped[k]:
            continue
        scans.append(Scan(
            index=len(scans), timestamp=float(timestamps[k]), angles=angles, ranges=ranges,
            valid=valid, odometry=poses_odometry[k].copy(), laser_pose=laser_pose.copy(),
            max_range=laser.max_range, min_range=laser.min_range, sensor=SENSOR,
            stamp=repr(float(timestamps[k])),
        ))
    simulated_fixes = None
    if fixes is not None:
        simulated_fixes = simulate_fixes(timestamps, poses_true[:, :2], fixes, fix_rng)
    kept = ~dropped
    stream = None
    if dropped.any():
        stream = np.column_stack((timestamps, poses_odometry))
    return Simulation(
        world=world, poses_true=poses_true[kept], poses_odometry=poses_odometry[kept],
        scans=scans, timestamps=timestamps[kept], noise=noise, laser=laser,
        laser_pose=laser_pose, seed=seed, range_noise=range_noise, quantised=quantise,
        max_turn=max_turn, period=period, blackouts=blackouts, kidnaps=kidnaps,
        fixes=simulated_fixes, fix_model=fixes, odometry_stream=stream,
        steps_driven=len(poses_true), driven=_driven(poses_true, offsets),
    )


def _driven(poses_true: np.ndarray, offsets: dict[int, np.ndarray]) -> float:
    """Distance driven along ``poses_true (K, 3)``, m, without the kidnap carries."""
    steps = np.hypot(*np.diff(poses_true[:, :2], axis=0).T)
    for step, offset in offsets.items():
        if 1 <= step < len(poses_true):
            before = compose(poses_true[step], inverse(offset))
            steps[step - 1] = math.hypot(*(before[:2] - poses_true[step - 1, :2]))
    return float(np.sum(steps))


def simulate_fixes(times: np.ndarray, positions: np.ndarray, model: FixModel,
                   rng: np.random.Generator | None) -> Fixes:
    """Fixes at ``model.rate`` Hz from t = 0 to ``times[-1]``: the true positions ``(K, 2)``
    (world frame, m) at ``times (K,)`` (s), linear in between, plus N(0, sigma²) per
    coordinate; none in the outages. The noise is drawn for every fix before the outages
    drop theirs, so an outage leaves the other fixes unchanged."""
    times = np.asarray(times, dtype=float)
    count = int(math.floor(times[-1] * model.rate + _TIME_EPS)) + 1 if len(times) else 0
    fix_times = np.round(np.arange(count) / model.rate, 9)
    truth = np.column_stack((np.interp(fix_times, times, positions[:, 0]),
                             np.interp(fix_times, times, positions[:, 1])))
    if model.sigma > 0:
        if rng is None:
            raise ValueError("simulate_fixes: fix noise needs a random generator")
        noisy = truth + model.sigma * rng.standard_normal(truth.shape)
    else:
        noisy = truth
    keep = np.ones(count, dtype=bool)
    for window in model.outages:
        keep &= ~window.covers(fix_times)
    # sigma 0 (exact fixes, for tests) is written as the smallest positive sigma a fix may have.
    sigma = np.full(int(keep.sum()), model.sigma if model.sigma > 0 else 1e-9)
    return Fixes(fix_times[keep], noisy[keep], sigma, source="simulated",
                 stamps=tuple(repr(float(t)) for t in fix_times[keep]))


def _check_kidnaps(world: World, poses_true: np.ndarray, kidnaps: tuple[Kidnap, ...]) -> None:
    """Refuse a kidnap that puts the robot in a wall, or whose way back to the path (until
    the next kidnap) crosses one: its scans would be cast from inside the walls."""
    if not kidnaps:
        return
    import shapely

    region, _ = free_region(world)
    bounds = [k.step for k in kidnaps] + [len(poses_true)]
    for kidnap, end in zip(kidnaps, bounds[1:], strict=True):
        where = f"kidnap at step {kidnap.step}"
        if kidnap.step >= len(poses_true):
            raise DisturbanceError(f"{where}: the run has only {len(poses_true)} steps")
        track = poses_true[kidnap.step:end, :2]
        if not region.covers(shapely.points(track[0])):
            raise DisturbanceError(f"{where}: the offset {list(kidnap.offset)} puts the robot "
                                   "inside a wall or outside the world")
        if len(track) > 1 and not region.covers(shapely.linestrings(track)):
            raise DisturbanceError(f"{where}: driving back to the path from there crosses a "
                                   f"wall (offset {list(kidnap.offset)})")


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
    ``id,x,y,phi,kind,angle``. With simulated fixes, ``fixes.txt``: ``t x y sigma`` lines
    (world frame; see :mod:`vorslam.io.fixes`). During a blackout ``ODOM`` lines go on.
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
    if simulation.fixes is not None:
        paths["fixes"] = out_dir / FIXES_NAME
    period = simulation.period
    stream = simulation.odometry_stream
    if stream is None:
        stream = np.column_stack((simulation.timestamps, simulation.poses_odometry))
    odometry = stream[:, 1:4]
    increments = relative(odometry[:-1], odometry[1:]).reshape(-1, 3)
    scan_at = {round(scan.timestamp, 9): scan for scan in simulation.scans}
    with CarmenWriter(paths["log"]) as log:
        log.comment(log_header(simulation))
        log.param("robot_front_laser_max", simulation.laser.max_range)
        # CARMEN's offset is the laser's forward offset only; ROBOTLASER1 carries the full pose.
        log.param("robot_frontlaser_offset", float(simulation.laser_pose[0]))
        for k in range(len(stream)):
            scan = scan_at.get(round(float(stream[k, 0]), 9))
            if scan is not None:
                log.robotlaser1(scan, no_return=0.0)
            if k == 0:
                tv = rv = 0.0
            else:
                tv = math.hypot(increments[k - 1, 0], increments[k - 1, 1]) / period
                rv = increments[k - 1, 2] / period
            log.odom(odometry[k], float(stream[k, 0]), tv=tv, rv=rv)

    write_tum(paths["groundtruth"], [scan.stamp for scan in simulation.scans],
              simulation.poses_true)

    corners = simulation.corners
    with open(paths["corners"], "w", encoding="ascii") as csv:
        csv.write(CORNERS_HEADER + "\n")
        for i in range(len(corners)):
            x, y = corners.xy[i]
            csv.write(f"{i},{_num(x)},{_num(y)},{_num(corners.phi[i])},{corners.kind[i]},"
                      f"{_num(corners.angle[i])}\n")

    if simulation.fixes is not None:
        from vorslam.io.fixes import write_fixes

        model = simulation.fix_model
        write_fixes(paths["fixes"], simulation.fixes, header=(
            f"{log_header(simulation)}\nfixes: t x y sigma (s, m, m, m), world frame, "
            f"{model.rate:g} Hz, sigma {model.sigma:g} m"))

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
