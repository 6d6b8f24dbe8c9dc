"""Environment visibility (paper eqs. 18-21): the VS / VB comparison of the surroundings of
a map feature and of an observed corner, each seen from its own feature frame.

A **visibility profile** of a point set seen from a frame origin is, over ``B`` equal
angular bins of the full circle, the range of the nearest point in each bin (points
closer than ``r_min`` ignored: they are the corner's own walls); an empty run of bins is
filled by linear interpolation of the range when the two points bounding it are closer
than ``gap`` (a sparse wall is bridged, a door-sized opening is not). With ``r1``, ``r2``
the profiles of the two sides (map side, observation side):

* ``VS = Σ 0.5 |r1² − r2²| Δθ`` over the bins where both sides have a range: the area
  between the two visibility contours (m², paper eq. 20);
* ``VB = Σ Δθ`` over the bins inside the angular span the observation side covers where
  exactly one side has a range (rad, paper eq. 21).

Everything is vectorised: binning is one unbuffered minimum per bin, gap filling one
``searchsorted``; there is no Python loop over points or runs of bins.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from vorslam.geometry import inverse_transform_points, relative
from vorslam.voronoi import LocalMaps

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Profile:
    """A visibility profile: ``ranges (B,)`` m (inf where empty) over bins of width
    ``2π / B`` starting at angle -π."""

    ranges: np.ndarray

    @property
    def bins(self) -> int:
        """Number of bins B."""
        return len(self.ranges)

    @cached_property
    def covered(self) -> np.ndarray:
        """``(B,)`` True where the profile has a range (computed once; do not write)."""
        return np.isfinite(self.ranges)


def bin_centres(bins: int) -> np.ndarray:
    """Angles ``(B,)`` of the bin centres, rad, from ``-π + Δθ/2``."""
    width = TWO_PI / bins
    return -np.pi + width * (np.arange(bins) + 0.5)


def bins_of(points: np.ndarray, bins: int) -> np.ndarray:
    """The visibility bin ``(N,)`` of each of ``(N, 2)`` points seen from their frame's
    origin (bin 0 starts at -π)."""
    theta = np.arctan2(points[:, 1], points[:, 0])
    return np.floor((theta + np.pi) * (bins / TWO_PI)).astype(np.int64) % bins


def visibility_profile(points: np.ndarray, bins: int = 1024, r_min: float = 0.15,
                       gap: float = 0.4, r_max: float = np.inf) -> Profile:
    """The visibility profile of ``(N, 2)`` points seen from the origin of their frame.

    Points closer than ``r_min`` or farther than ``r_max`` (m) are ignored. Empty runs of
    bins between two points closer than ``gap`` (m) to each other are filled by linear
    interpolation of the range over the angle.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    ranges = np.full(bins, np.inf)
    r = np.hypot(points[:, 0], points[:, 1])
    keep = (r >= r_min) & (r <= r_max) & np.isfinite(r)
    if not keep.any():
        return Profile(ranges)
    r = r[keep]
    index = bins_of(points[keep], bins)
    np.minimum.at(ranges, index, r)  # nearest point per bin (unbuffered: 30x a sort)
    return Profile(_fill_gaps(ranges, gap))


def _fill_gaps(ranges: np.ndarray, gap: float) -> np.ndarray:
    """Fill empty runs of bins bounded by two points closer than ``gap`` (circularly)."""
    bins = len(ranges)
    # ndarray methods, not their np.* wrappers: a profile is two small arrays and the
    # wrappers' per-call cost was a third of its time.
    covered = np.isfinite(ranges).nonzero()[0]
    if len(covered) < 2 or gap <= 0 or len(covered) == bins:
        return ranges
    # One entry per empty run (covered bin -> the next covered bin, circularly): the
    # trigonometry is per run, not per empty bin.
    following = np.empty_like(covered)
    following[:-1] = covered[1:]
    following[-1] = covered[0]
    span = (following - covered) % bins  # bins from one bound to the next (the run plus one)
    runs = (span > 1).nonzero()[0]
    if len(runs) == 0:
        return ranges
    span = span[runs]
    r_left, r_right = ranges[covered[runs]], ranges[following[runs]]
    # The chord between the two bounding points (law of cosines over their bin centres).
    chord2 = (r_left**2 + r_right**2
              - 2.0 * r_left * r_right * np.cos(span * (TWO_PI / bins)))
    fill = (chord2 < gap * gap).nonzero()[0]
    if len(fill) == 0:
        return ranges
    length = span[fill] - 1
    run_of = fill.repeat(length)                 # the run each filled bin belongs to
    step = np.arange(len(run_of)) - (length.cumsum() - length).repeat(length) + 1
    t = step / span[run_of]                      # 1..length within each run, over the span
    left = r_left[run_of]
    out = ranges.copy()
    out[(covered[runs][run_of] + step) % bins] = left + t * (r_right[run_of] - left)
    return out


def observation_span(profile: Profile) -> np.ndarray:
    """``(B,)`` the bins of the smallest circular arc that contains every covered bin
    (the angular span the observation side covers)."""
    covered = profile.covered
    bins = profile.bins
    span = np.zeros(bins, dtype=bool)
    idx = covered.nonzero()[0]
    if len(idx) == 0:
        return span
    if len(idx) == 1:
        span[idx] = True
        return span
    # The complement of the largest empty circular run between consecutive covered bins.
    gaps = np.empty_like(idx)
    gaps[:-1] = idx[1:] - idx[:-1]
    gaps[-1] = idx[0] + bins - idx[-1]
    k = int(gaps.argmax())
    start = idx[(k + 1) % len(idx)]
    length = bins - int(gaps[k]) + 1
    span[(start + np.arange(length)) % bins] = True
    return span


@dataclass(frozen=True)
class Visibility:
    """The VS / VB comparison of two sides (paper eqs. 20-21)."""

    vs: float  # m², area between the two contours where both sides have a range
    vb: float  # rad, angle inside the observation's span where exactly one side has one
    both: int  # bins where both sides have a range
    span: int  # bins of the observation's span


def compare_profiles(map_side: Profile, observation_side: Profile,
                     mask: np.ndarray | None = None) -> Visibility:
    """VS and VB of two profiles over the same bins; ``mask (B,)`` restricts the bins
    compared (e.g. the half plane in front of the corner in the paper's variant)."""
    bins = map_side.bins
    width = TWO_PI / bins
    r1, r2 = map_side.ranges, observation_side.ranges
    c1, c2 = map_side.covered, observation_side.covered
    span = observation_span(observation_side)
    if mask is not None:
        c1, c2, span = c1 & mask, c2 & mask, span & mask
    both = c1 & c2
    vs = 0.5 * float(np.sum(np.abs(r1[both] ** 2 - r2[both] ** 2))) * width
    vb = float(np.count_nonzero(span & (c1 ^ c2))) * width
    return Visibility(vs, vb, int(both.sum()), int(span.sum()))


def front_half_plane(bins: int) -> np.ndarray:
    """``(B,)`` the bins in front of the corner (|θ| < π/2, along its bisector ``phi``)."""
    return np.abs(bin_centres(bins)) < 0.5 * np.pi



def map_side(local_maps: LocalMaps, features_world: np.ndarray, ids: np.ndarray, slot: int,
             radius: float, with_neighbours: bool = True) -> np.ndarray:
    """The map side of a pair (docs/method.md step 5): ``(N, 2)`` points in the frame ``F_fi`` of
    the feature in ``slot``, within ``radius`` m of its vertex.

    The feature's own local map together with (``with_neighbours``) the local maps of the
    features within ``radius`` of it, brought into ``F_fi`` with the map estimates
    ``features_world (n, 3)`` (world frame; ``ids (n,)`` in the same order).
    """
    feature = features_world[slot]
    if with_neighbours:
        near = np.flatnonzero(np.hypot(features_world[:, 0] - feature[0],
                                       features_world[:, 1] - feature[1]) <= radius)
    else:
        near = np.array([slot])
    chunks, owners = [], []
    for k in near:
        fid = int(ids[k])
        if fid not in local_maps:
            continue
        points = local_maps.points(fid)
        if len(points) == 0:
            continue
        chunks.append(points)
        owners.append(k)
    if not chunks:
        return np.zeros((0, 2))
    # Every neighbour's map into F_fi at once: one relative pose per neighbour, repeated
    # over its points (a Python-level transform per neighbour was most of the VS/VB cost).
    frames = relative(feature, features_world[np.array(owners)])
    counts = np.fromiter((len(c) for c in chunks), dtype=np.int64, count=len(chunks))
    points = np.concatenate(chunks)
    x, y, th = (frames[:, i].repeat(counts) for i in range(3))
    c, s = np.cos(th), np.sin(th)
    px, py = points[:, 0], points[:, 1]
    points = np.column_stack((x + c * px - s * py, y + s * px + c * py))
    return points[np.hypot(points[:, 0], points[:, 1]) <= radius]


def observation_side(points_robot: np.ndarray, corner_robot: np.ndarray,
                     radius: float) -> np.ndarray:
    """The observation side of a pair (docs/method.md step 5): the scan's ``(N, 2)`` robot-frame
    points within ``radius`` m of the observed corner ``(3,)``, in its frame ``F_f'j``."""
    local = inverse_transform_points(corner_robot, points_robot)
    return local[np.hypot(local[:, 0], local[:, 1]) <= radius]
