"""The robot's true motion along the world's path, and its noisy wheel odometry.

**Driving.** The robot starts on the first waypoint heading along the first segment and
advances ``speed`` m per step along the path. Its heading changes by at most ``max_turn``
per step (default 15°): a waypoint where the path turns by more than that stops the robot
on the waypoint, and it turns on the spot, ``max_turn`` per step, until the heading error
is at most ``max_turn``; that last bit of turn is taken while driving off along the new
segment. A 90° corner thus takes 5 steps of turning on the spot; gentler bends (at most
``max_turn`` per step in total) are driven through without stopping. A closed path is
driven lap after lap; an open path back and forth (a 180° turn on the spot at each end).

**Odometry** (docs/method.md section 5): ``o_0 = x_0`` and ``o_k = o_{k-1} ⊕ (u_k + n_k)`` with
``u_k = ⊖x_{k-1} ⊕ x_k`` the true increment and ``n_k ~ N(0, diag(sx², sy², sth²))`` in the
increment's own frame, drawn every step (also on the spot).

**Kidnapping** (``kidnaps``, for tests of tracking loss): at step ``s`` the robot is
carried by an offset ``δ`` in its own frame, ``x_s = p_s ⊕ δ`` with ``p_s`` where it would
have been, and then drives on toward the waypoint it was heading for (turning on the spot
first, as at a waypoint). The wheels do not see the carrying: the odometry increment of
step ``s`` is ``⊖x_{s-1} ⊕ p_s``.

**Wheel slip** (profile ``slip``, the paper's noise plus slip episodes): episodes start
with probability ``slip_rate`` per step and last ``slip_steps`` steps on average
(geometric); during one the odometry reports ``(1 + s)`` times the true forward motion,
``s ~ N(0, slip_scale²)`` drawn once per episode, as a wheel that skids or spins. Over
ten 0.18 m steps with ``s = 0.5`` that is 0.9 m along a corridor whose look-alike corners
are 2.4 m apart: the drift the paper's NN association could not survive. Slips draw from
their own random stream, so the other profiles' logs do not change.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from vorslam.errors import ConfigError
from vorslam.geometry import compose, inverse, relative, wrap_angle

MAX_TURN = math.radians(15.0)
"""Largest heading change per step, rad."""

# Waypoint comparisons (m, rad): far below a step, exact enough to land on waypoints.
_EPS = 1e-9


@dataclass(frozen=True)
class OdometryNoise:
    """Per-step odometry noise: standard deviations in the increment frame (m, m, rad)."""

    name: str
    sigma_x: float
    sigma_y: float
    sigma_theta: float
    slip_rate: float = 0.0
    slip_steps: float = 10.0
    slip_scale: float = 0.5

    def __post_init__(self) -> None:
        for label, value in (("sx", self.sigma_x), ("sy", self.sigma_y),
                             ("sth", self.sigma_theta)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError("odometry-noise", f"{label} must be a finite number >= 0, "
                                                    f"got {value!r}")

    @property
    def sigmas(self) -> np.ndarray:
        """``(3,)`` standard deviations ``(sx, sy, sth)`` (m, m, rad)."""
        return np.array([self.sigma_x, self.sigma_y, self.sigma_theta])

    @property
    def is_zero(self) -> bool:
        return not np.any(self.sigmas > 0) and self.slip_rate == 0

    def as_dict(self) -> dict:
        out = {"profile": self.name, "sigma_x_m": self.sigma_x, "sigma_y_m": self.sigma_y,
               "sigma_theta_rad": self.sigma_theta,
               "sigma_theta_deg": math.degrees(self.sigma_theta)}
        if self.slip_rate > 0:
            out.update(slip_rate=self.slip_rate, slip_steps=self.slip_steps,
                       slip_scale=self.slip_scale)
        return out


NOISE_PROFILES: dict[str, OdometryNoise] = {
    "default": OdometryNoise("default", 0.01, 0.01, math.radians(1.0)),
    "paper": OdometryNoise("paper", 0.01, 0.01, math.radians(4.0)),
    "none": OdometryNoise("none", 0.0, 0.0, 0.0),
    "slip": OdometryNoise("slip", 0.01, 0.01, math.radians(4.0), slip_rate=0.01,
                          slip_steps=10.0, slip_scale=0.5),
}

_CUSTOM = re.compile(r"^\s*([^,]+),([^,]+),([^,]+)\s*$")


def odometry_noise(profile: str | OdometryNoise) -> OdometryNoise:
    """The noise of a profile name (``default``, ``paper``, ``none``) or ``"sx,sy,sth_deg"``
    (m, m, degrees per step); raises :class:`ConfigError` naming the valid forms."""
    if isinstance(profile, OdometryNoise):
        return profile
    text = str(profile).strip()
    if text in NOISE_PROFILES:
        return NOISE_PROFILES[text]
    match = _CUSTOM.match(text)
    if match:
        try:
            sx, sy, sth_deg = (float(v) for v in match.groups())
        except ValueError:
            match = None
        else:
            return OdometryNoise(f"{sx:g},{sy:g},{sth_deg:g}", sx, sy, math.radians(sth_deg))
    raise ConfigError("odometry-noise", f"unknown profile {text!r}: expected one of "
                                        f"{', '.join(NOISE_PROFILES)} or SX,SY,STH_DEG "
                                        "(m, m, degrees per step)")


def _route(path: np.ndarray, closed: bool, laps: int | None) -> Iterator[np.ndarray]:
    """The waypoints after the start, lap after lap (forever when ``laps`` is None)."""
    lap = 0
    while laps is None or lap < laps:
        if closed:
            yield from path[1:]
        elif lap % 2 == 0:
            yield from path[1:]
        else:
            yield from path[-2::-1]
        lap += 1


def drive(
    path: np.ndarray,
    speed: float,
    closed: bool,
    laps: int | None,
    max_turn: float = MAX_TURN,
    kidnaps: Mapping[int, np.ndarray] | None = None,
) -> Iterator[np.ndarray]:
    """The true robot poses ``(3,)`` (world frame, m, rad), one per step, along ``path (P, 2)``.

    Yields the start pose first; with ``laps`` set, ends on the last waypoint of the last lap,
    otherwise never ends. ``kidnaps`` maps a step (>= 1) to the offset ``(3,)`` (robot frame,
    m, rad) the robot is carried by at that step. See the module docstring for the motion.
    """
    if not speed > 0 or not max_turn > 0:
        raise ValueError(f"speed ({speed}) and max_turn ({max_turn}) must be positive")
    waypoints = _route(np.asarray(path, dtype=float), closed, laps)
    position = np.array(path[0], dtype=float)
    target = next(waypoints)
    theta = _heading(target - position)
    yield np.array([position[0], position[1], theta])
    kidnaps = kidnaps or {}
    step = 0
    done = False
    while not done:
        desired = _heading(target - position)
        error = wrap_angle(desired - theta)
        if abs(error) > max_turn + _EPS:
            theta = wrap_angle(theta + math.copysign(max_turn, error))
        else:
            start_theta = theta
            theta = desired
            remaining = speed
            while remaining > _EPS:
                offset = target - position
                distance = math.hypot(offset[0], offset[1])
                if distance > remaining + _EPS:
                    position = position + offset * (remaining / distance)
                    break
                position = np.array(target, dtype=float)  # land exactly on the waypoint
                remaining -= distance
                try:
                    target = next(waypoints)
                except StopIteration:
                    done = True
                    break
                following = _heading(target - position)
                if abs(wrap_angle(following - start_theta)) > max_turn + _EPS:
                    break  # a sharp turn: stop on the waypoint and turn on the spot
                theta = following
        step += 1
        if step in kidnaps:
            carried = compose(np.array([position[0], position[1], theta]), kidnaps[step])
            position, theta = carried[:2].copy(), float(carried[2])
        yield np.array([position[0], position[1], theta])


def true_poses(
    path: np.ndarray,
    speed: float,
    closed: bool,
    laps: int,
    steps: int | None = None,
    max_turn: float = MAX_TURN,
    kidnaps: Mapping[int, np.ndarray] | None = None,
) -> np.ndarray:
    """``(K, 3)`` true poses driving ``path``: ``laps`` laps, or exactly ``steps`` poses
    (continuing along the path, lap after lap, as long as needed); ``kidnaps`` as in
    :func:`drive`."""
    if steps is None:
        return np.array(list(drive(path, speed, closed, laps, max_turn, kidnaps)))
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    poses = np.empty((steps, 3))
    for k, pose in zip(range(steps), drive(path, speed, closed, None, max_turn, kidnaps),
                       strict=False):
        poses[k] = pose
    return poses


def noisy_odometry(
    poses_true: np.ndarray,
    noise: OdometryNoise,
    rng: np.random.Generator | None,
    kidnaps: Mapping[int, np.ndarray] | None = None,
) -> np.ndarray:
    """``(K, 3)`` odometry poses for true poses ``(K, 3)``: ``o_0 = x_0``,
    ``o_k = o_{k-1} ⊕ (u_k + n_k)`` (see the module docstring). ``rng`` may be None only
    for zero noise. The offsets of ``kidnaps`` (step -> ``(3,)``) are not seen: the
    increment of a kidnap step is the motion before the robot was carried."""
    poses_true = np.asarray(poses_true, dtype=float)
    count = len(poses_true)
    increments = relative(poses_true[:-1], poses_true[1:]).reshape(-1, 3)
    for step, offset in (kidnaps or {}).items():
        if 1 <= step < count:
            before = compose(poses_true[step], inverse(np.asarray(offset, dtype=float)))
            increments[step - 1] = relative(poses_true[step - 1], before)
    if noise.slip_rate > 0 and len(increments):
        if rng is None:
            raise ValueError("odometry noise needs a random generator")
        increments[:, 0] *= 1.0 + slip_factors(len(increments), noise, rng.spawn(1)[0])
    if not noise.is_zero:
        if rng is None:
            raise ValueError("odometry noise needs a random generator")
        increments = increments + rng.standard_normal(increments.shape) * noise.sigmas
        increments[:, 2] = wrap_angle(increments[:, 2])
    elif rng is not None:
        # Draw anyway, so the stream consumed does not depend on the profile.
        rng.standard_normal(increments.shape)
    odometry = np.empty((count, 3))
    if count:
        odometry[0] = poses_true[0]
    for k in range(1, count):
        odometry[k] = compose(odometry[k - 1], increments[k - 1])
    return odometry


def slip_factors(steps: int, noise: OdometryNoise, rng: np.random.Generator) -> np.ndarray:
    """``(steps,)`` the forward-motion scale error ``s`` of every step (0 outside slips)."""
    factors = np.zeros(steps)
    k = 0
    while k < steps:
        gap = int(rng.geometric(noise.slip_rate))  # steps until the next episode starts
        k += gap
        if k >= steps:
            break
        length = int(rng.geometric(1.0 / max(noise.slip_steps, 1.0)))
        factors[k : k + length] = rng.normal(0.0, noise.slip_scale)
        k += length
    return factors


def _heading(vector: np.ndarray) -> float:
    return math.atan2(float(vector[1]), float(vector[0]))
