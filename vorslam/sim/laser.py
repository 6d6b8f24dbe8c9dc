"""The simulated laser: the paper's Hokuyo URG-04LX, ray cast against the world's wall edges.

Beams ``k = 0 .. 682`` point at ``(k - 341) * pi/512`` rad in the laser frame (240° field of
view centred on the laser's x axis). Ranges 0.02–4.0 m; Gaussian noise of sigma 10 mm below
1 m and 1 % of the range from 1 to 4 m (docs/method.md step 2); a range outside the
limits, or a beam that hits nothing, is "no return".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vorslam.params import check_section, param

# Below this |cross(beam, edge)| a beam runs parallel to an edge and cannot hit it; the
# neighbouring edges of the wall catch such a beam.
_PARALLEL = 1e-12


@dataclass(frozen=True)
class LaserModel:
    """The sensor model of the simulated URG-04LX."""

    num_beams: int = param(683, unit="-", doc="beams per scan", min=2)
    resolution: float = param(math.pi / 512.0, unit="rad", doc="angle between beams", min=0.0)
    first_beam: int = param(-341, unit="-",
                            doc="index of the first beam: its angle is first_beam*resolution")
    min_range: float = param(0.02, unit="m", doc="shortest range reported", min=0.0)
    max_range: float = param(4.0, unit="m", doc="longest range reported", min=0.0)
    sigma_near: float = param(0.01, unit="m", doc="range noise sigma below near_limit", min=0.0)
    near_limit: float = param(1.0, unit="m", doc="range up to which sigma_near applies", min=0.0)
    sigma_relative: float = param(0.01, unit="-",
                                  doc="range noise sigma as a fraction of the range beyond "
                                      "near_limit", min=0.0)
    quantum: float = param(0.001, unit="m", doc="resolution of the reported ranges (0 = none)",
                           min=0.0)

    def __post_init__(self) -> None:
        check_section(self, "laser")
        if not self.max_range > self.min_range:
            raise ValueError(f"laser max_range ({self.max_range}) must exceed min_range "
                             f"({self.min_range})")

    @property
    def angles(self) -> np.ndarray:
        """``(num_beams,)`` beam angles in the laser frame, rad."""
        return (self.first_beam + np.arange(self.num_beams)) * self.resolution

    @property
    def fov(self) -> float:
        """Field of view, first to last beam, rad."""
        return (self.num_beams - 1) * self.resolution

    def sigma(self, ranges: np.ndarray) -> np.ndarray:
        """Range noise standard deviation (m) at true ranges ``(N,)`` m."""
        ranges = np.asarray(ranges, dtype=float)
        return np.where(ranges < self.near_limit, self.sigma_near, self.sigma_relative * ranges)

    def measure(
        self,
        true_ranges: np.ndarray,
        rng: np.random.Generator | None,
        quantise: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """What the sensor reports for true ranges ``(N,)`` m (``inf`` = no hit).

        Adds the range noise (none when ``rng`` is None), rounds to ``quantum`` when
        ``quantise``, and applies the range limits. Returns ``(ranges, valid)``, both ``(N,)``;
        ranges are 0 where not valid ("no return", as the log writes it). A noise sample is
        drawn for every beam, hit or not, so the random stream does not depend on the scene.
        """
        true_ranges = np.asarray(true_ranges, dtype=float)
        ranges = true_ranges.copy()
        if rng is not None:
            noise = rng.standard_normal(true_ranges.shape)
            hit = np.isfinite(true_ranges)
            ranges[hit] += noise[hit] * self.sigma(true_ranges[hit])
        if quantise and self.quantum > 0:
            # The real sensor reports integer millimetres. Rounding adds a uniform error of
            # sigma quantum/sqrt(12) = 0.29 mm, negligible beside the 10 mm range noise.
            # Dividing by the inverse quantum gives the double nearest to k mm, which the log
            # writer prints as the short decimal ("1.234", not "1.2340000000000002").
            per_metre = 1.0 / self.quantum
            with np.errstate(invalid="ignore"):
                ranges = np.round(ranges * per_metre) / per_metre
        # At or beyond max_range is "no return", as the log readers read it (vorslam.scan.Scan).
        valid = np.isfinite(ranges) & (ranges >= self.min_range) & (ranges < self.max_range)
        return np.where(valid, ranges, 0.0), valid


def cast_rays(
    edges: np.ndarray,
    origin_world: np.ndarray,
    directions_world: np.ndarray,
    max_range: float = math.inf,
) -> np.ndarray:
    """Range along each ray to the nearest wall edge, m (``inf`` where nothing is hit).

    Args:
        edges: ``(E, 2, 2)`` wall edges, world frame, m.
        origin_world: ``(2,)`` common origin of the rays, world frame, m.
        directions_world: ``(K,)`` ray directions, world frame, rad.
        max_range: edges farther than this from the origin are skipped (a hit beyond it
            cannot be reported anyway; ``inf`` keeps every edge), m.

    Returns:
        ``(K,)`` float64 exact ranges (no noise, no limits other than the pruning).

    Vectorised over rays and edges (a ``(K, E)`` intersection table).
    """
    origin_world = np.asarray(origin_world, dtype=float)
    edges = near_edges(edges, origin_world, max_range)
    directions_world = np.asarray(directions_world, dtype=float)
    ranges = np.full(directions_world.shape, np.inf)
    if len(edges) == 0:
        return ranges
    dx = np.cos(directions_world)[:, None]
    dy = np.sin(directions_world)[:, None]
    start = edges[:, 0, :]
    along = edges[:, 1, :] - start
    ex, ey = along[None, :, 0], along[None, :, 1]
    wx, wy = (start[:, 0] - origin_world[0])[None, :], (start[:, 1] - origin_world[1])[None, :]
    # origin + t*d = start + s*along  =>  t = (w x e)/(d x e),  s = (w x d)/(d x e)
    denom = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.where(np.abs(denom) > _PARALLEL, 1.0 / denom, np.nan)
        t = (wx * ey - wy * ex) * inverse
        s = (wx * dy - wy * dx) * inverse
        hit = (t > 0.0) & (s >= 0.0) & (s <= 1.0)
    t = np.where(hit, t, np.inf)
    return t.min(axis=1)


def near_edges(edges: np.ndarray, point_world: np.ndarray, radius: float) -> np.ndarray:
    """The edges ``(E', 2, 2)`` of ``edges (E, 2, 2)`` within ``radius`` m of a ``(2,)`` point.

    The exact point-to-segment distance; vectorised, O(E) per call.
    """
    if not math.isfinite(radius) or len(edges) == 0:
        return edges
    start = edges[:, 0, :]
    along = edges[:, 1, :] - start
    to_point = point_world[None, :] - start
    length2 = np.sum(along * along, axis=1)
    s = np.clip(np.sum(to_point * along, axis=1) / np.maximum(length2, 1e-300), 0.0, 1.0)
    gap = to_point - s[:, None] * along
    return edges[np.sum(gap * gap, axis=1) <= radius * radius]


def scan_ranges(
    edges: np.ndarray,
    laser_pose_world: np.ndarray,
    model: LaserModel,
) -> np.ndarray:
    """Exact ranges ``(num_beams,)`` m of every beam of ``model`` from a laser at
    ``laser_pose_world (3,)`` (world frame, m, rad); ``inf`` where a beam hits nothing.

    Edges beyond :func:`prune_radius` are skipped first (they could only give "no return").
    """
    laser_pose_world = np.asarray(laser_pose_world, dtype=float)
    directions = laser_pose_world[2] + model.angles
    return cast_rays(edges, laser_pose_world[:2], directions, prune_radius(model))


def prune_radius(model: LaserModel) -> float:
    """Distance (m) beyond which no wall can be reported: even 6 sigma of noise cannot bring a
    true range beyond it below ``max_range``."""
    shrink = max(1.0 - 6.0 * model.sigma_relative, 0.5)
    return model.max_range / shrink + 6.0 * model.sigma_near
