"""Absolute position fixes (GPS/RTK) and their linear interpolation to scan times.

A fix is a timestamped position of the robot in a metric frame of its own (the frame of
the fixes, not the map's: a local east-north plane for GPS, the world frame for simulated
fixes) with a standard deviation per axis. Fixes arrive at their own rate (1-5 Hz), not
at the scans' (5-40 Hz): to pair them with the poses of a trajectory they are interpolated
linearly to the scan times, as in Fig. 3 of Zhang et al., "Map construction and recovery
method based on RTK-aided monocular vision" (Navigation Positioning and Timing, 2020).
Interpolation never extrapolates: a time before the first fix, after the last, or between
two fixes farther apart than ``max_gap`` (an outage, a tunnel) gets no position.

Pure: the readers are in :mod:`vorslam.io.fixes` and :mod:`vorslam.io.carmen`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Fixes:
    """Timestamped absolute positions.

    Attributes:
        timestamps: ``(N,)`` strictly increasing times, s (the log's clock).
        xy: ``(N, 2)`` positions in the fixes' frame, m.
        sigma: ``(N,)`` standard deviation of each coordinate, m (> 0).
        origin: ``(latitude, longitude)`` in degrees of the local frame's origin when the
            fixes came from GPS (``None`` for fixes given in a metric frame).
        source: where they came from (a path, or a label).
        stamps: the timestamps as written in the file, when known (else empty).
    """

    timestamps: np.ndarray
    xy: np.ndarray
    sigma: np.ndarray
    origin: tuple[float, float] | None = None
    source: str = ""
    stamps: tuple[str, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamps, dtype=float).reshape(-1)
        xy = np.asarray(self.xy, dtype=float).reshape(-1, 2)
        sigma = np.asarray(self.sigma, dtype=float).reshape(-1)
        if not (len(t) == len(xy) == len(sigma)):
            raise ValueError(f"fixes: {len(t)} timestamps, {len(xy)} positions and "
                             f"{len(sigma)} sigmas")
        if not (np.isfinite(t).all() and np.isfinite(xy).all()):
            raise ValueError("fixes: timestamps and positions must be finite")
        if not (np.isfinite(sigma).all() and (sigma > 0).all()):
            raise ValueError("fixes: every sigma must be a finite number > 0")
        if len(t) > 1 and not (np.diff(t) > 0).all():
            raise ValueError("fixes: timestamps must be strictly increasing")
        object.__setattr__(self, "timestamps", t)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "sigma", sigma)

    def __len__(self) -> int:
        return len(self.timestamps)


@dataclass(frozen=True, eq=False)
class InterpolatedFixes:
    """Fixes interpolated to query times.

    Attributes:
        times: ``(M,)`` the query times, s.
        xy: ``(M, 2)`` interpolated positions, m (NaN where ``valid`` is False).
        sigma: ``(M,)`` their standard deviation per coordinate, m (NaN where not valid).
        valid: ``(M,)`` True where two fixes at most ``max_gap`` apart bracket the time.
    """

    times: np.ndarray
    xy: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray


def interpolate_fixes(fixes: Fixes, times: np.ndarray, max_gap: float) -> InterpolatedFixes:
    """Positions at ``times (M,)`` (s) by linear interpolation between the bracketing fixes.

    A time equal to a fix's gets that fix. A time outside ``[t_first, t_last]`` or between
    two fixes more than ``max_gap`` (s) apart is not valid (no extrapolation). The sigma is
    interpolated linearly too, ``(1 - f) σ_a + f σ_b``: GPS errors are strongly correlated
    over a second, so averaging two fixes does not make the position more certain than
    they are (the independent-error formula would shrink it by up to √2).
    """
    times = np.asarray(times, dtype=float).reshape(-1)
    if not max_gap > 0:
        raise ValueError(f"max_gap must be > 0 s, got {max_gap!r}")
    m = len(times)
    xy = np.full((m, 2), np.nan)
    sigma = np.full(m, np.nan)
    valid = np.zeros(m, dtype=bool)
    t = fixes.timestamps
    if len(t) == 0 or m == 0:
        return InterpolatedFixes(times, xy, sigma, valid)
    # Exact hits first (also covers a single fix).
    hit = np.searchsorted(t, times, side="left")
    exact = (hit < len(t)) & (t[np.minimum(hit, len(t) - 1)] == times)
    xy[exact] = fixes.xy[hit[exact]]
    sigma[exact] = fixes.sigma[hit[exact]]
    valid[exact] = True
    after = np.searchsorted(t, times, side="right")  # index of the first fix after the time
    inside = ~exact & (after > 0) & (after < len(t))
    b = after[inside]
    a = b - 1
    gap = t[b] - t[a]
    ok = gap <= max_gap
    rows = np.flatnonzero(inside)[ok]
    a, b = a[ok], b[ok]
    f = (times[rows] - t[a]) / (t[b] - t[a])
    xy[rows] = (1.0 - f)[:, None] * fixes.xy[a] + f[:, None] * fixes.xy[b]
    sigma[rows] = (1.0 - f) * fixes.sigma[a] + f * fixes.sigma[b]
    valid[rows] = True
    return InterpolatedFixes(times, xy, sigma, valid)


# --------------------------------------------------------------------------- GPS to metres

WGS84_A = 6378137.0
"""m: semi-major axis of the WGS-84 ellipsoid."""
WGS84_F = 1.0 / 298.257223563
"""Flattening of the WGS-84 ellipsoid."""
_E2 = WGS84_F * (2.0 - WGS84_F)


def degrees_from_nmea(value: float) -> float:
    """An NMEA ``ddmm.mmmm`` / ``dddmm.mmmm`` angle (degrees and minutes) in degrees;
    raises ``ValueError`` when the minutes are 60 or more."""
    value = float(value)
    sign = -1.0 if value < 0 else 1.0
    value = abs(value)
    degrees = float(np.floor(value / 100.0))
    minutes = value - 100.0 * degrees
    if minutes >= 60.0:
        raise ValueError(f"{value!r} is not ddmm.mmmm (minutes {minutes:.4f} >= 60)")
    return sign * (degrees + minutes / 60.0)


def _ecef(latitude: np.ndarray, longitude: np.ndarray) -> np.ndarray:
    """``(N, 3)`` Earth-centred coordinates (m) of points on the WGS-84 ellipsoid (h = 0)."""
    phi, lam = np.radians(latitude), np.radians(longitude)
    n = WGS84_A / np.sqrt(1.0 - _E2 * np.sin(phi) ** 2)
    return np.column_stack((n * np.cos(phi) * np.cos(lam), n * np.cos(phi) * np.sin(lam),
                            n * (1.0 - _E2) * np.sin(phi)))


def local_east_north(latitude: np.ndarray, longitude: np.ndarray,
                     origin: tuple[float, float]) -> np.ndarray:
    """``(N, 2)`` east and north (m) of points ``(N,)`` latitude/longitude (degrees, WGS-84,
    on the ellipsoid) in the plane tangent at ``origin = (latitude, longitude)``: the exact
    ECEF-to-ENU rotation, so no map projection's scale error (the tangent plane drops
    0.08 m below the ellipsoid 1 km away, which a 2D map ignores)."""
    latitude = np.asarray(latitude, dtype=float).reshape(-1)
    longitude = np.asarray(longitude, dtype=float).reshape(-1)
    phi0, lam0 = np.radians(origin[0]), np.radians(origin[1])
    offset = _ecef(latitude, longitude) - _ecef(np.array([origin[0]]), np.array([origin[1]]))
    east_axis = np.array([-np.sin(lam0), np.cos(lam0), 0.0])
    north_axis = np.array([-np.sin(phi0) * np.cos(lam0), -np.sin(phi0) * np.sin(lam0),
                           np.cos(phi0)])
    return np.column_stack((offset @ east_axis, offset @ north_axis))
