"""Correlative scan matching over a pose window: the place-recognition search of a loop.

ICP converges only from within a few decimetres and degrees; at a revisit the drift is
larger. So the scan is first placed by exhaustive search over a window of headings and
translations (Olson 2009; Hess et al. 2016), two resolution levels with branch and bound:

1. the target points (a submap, target frame) are rasterised at ``resolution`` into a
   likelihood field ``L = exp(-d² / 2σ²)`` (``d``: distance to the nearest target point);
2. a coarse field ``C`` holds the maximum of ``L`` over blocks of ``factor × factor``
   cells, so a coarse score (mean of ``C`` over the scan points) bounds from above every
   fine score of the translations inside that block;
3. for every heading of the window the coarse scores of all blocks are computed at once;
   blocks are refined in order of their bound until the bound falls below the best fine
   score found (the result is the exact maximum over the discretised window).

The score is the mean likelihood over the scan points: the fraction of the scan that lies
on the target, in [0, 1]. A second search outside a neighbourhood of the best pose gives
the best *distinct* competitor, whose score ratio to the best says whether the place is
ambiguous (a corridor of equal pilasters, a featureless corridor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt

from vorslam.geometry import rotation, wrap_angle


@dataclass(frozen=True)
class SearchWindow:
    """A box of poses ``center ± half_width`` (m, m, rad), in the target frame."""

    center: np.ndarray
    half_width: np.ndarray


@dataclass(frozen=True)
class SearchResult:
    """The best pose of a correlative search.

    Attributes:
        pose: ``(3,)`` pose of the source frame in the target frame (m, rad).
        score: its mean likelihood over the source points, in [0, 1].
        competitor_score: the best score outside ``exclusion`` of ``pose`` (0 if none
            found above ``ratio_of_interest`` × score).
        competitor_pose: its pose, or None.
        headings: headings evaluated; blocks: coarse blocks refined.
    """

    pose: np.ndarray
    score: float
    competitor_score: float
    competitor_pose: np.ndarray | None
    headings: int
    blocks: int

    @property
    def ambiguity(self) -> float:
        """``competitor_score / score`` (0 = unique, 1 = two equal places)."""
        return self.competitor_score / self.score if self.score > 0.0 else 1.0


class LikelihoodField:
    """The likelihood field of target points (target frame, m) at two resolutions.

    Args:
        points: ``(M, 2)`` target points, m.
        resolution: fine cell edge, m.
        sigma: width of the likelihood around a point, m.
        factor: coarse cells are ``factor`` × ``factor`` fine cells.
        margin: the grid extends this far beyond the points, m (a translation window
            reaching farther scores 0 there).
    """

    def __init__(self, points: np.ndarray, resolution: float, sigma: float, factor: int,
                 margin: float) -> None:
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        if len(points) == 0:
            raise ValueError("likelihood field of an empty target")
        self.resolution = float(resolution)
        self.factor = int(factor)
        pad = int(math.ceil(margin / resolution)) + self.factor + 1
        low = points.min(axis=0)
        high = points.max(axis=0)
        self.origin = low - pad * resolution
        shape = (np.ceil((high - self.origin) / resolution).astype(int) + pad + 1)
        cells = np.floor((points - self.origin) / resolution).astype(int)
        occupied = np.zeros(shape, dtype=bool)
        occupied[cells[:, 0], cells[:, 1]] = True
        # Distance from a cell centre to the nearest occupied cell centre, m.
        distance = distance_transform_edt(~occupied) * resolution
        self.fine = np.exp(-0.5 * (distance / sigma) ** 2)
        # coarse[i, j] = max of fine[i:i+f, j:j+f]: an upper bound for translations in it.
        f = self.factor
        padded = np.pad(self.fine, ((0, f - 1), (0, f - 1)))
        windows = np.lib.stride_tricks.sliding_window_view(padded, (f, f))
        self.coarse = windows.max(axis=(2, 3))
        self.shape = self.fine.shape

    def cells(self, points: np.ndarray) -> np.ndarray:
        """Integer cell indices ``(N, 2)`` of points ``(N, 2)`` in the target frame."""
        return np.floor((points - self.origin) / self.resolution).astype(np.intp)

    @staticmethod
    def _lookup(grid: np.ndarray, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        inside = (ix >= 0) & (ix < grid.shape[0]) & (iy >= 0) & (iy < grid.shape[1])
        values = np.zeros(ix.shape)
        values[inside] = grid[ix[inside], iy[inside]]
        return values


def correlative_search(source: np.ndarray, field: LikelihoodField, window: SearchWindow,
                       angle_step: float, exclusion_xy: float = 0.5,
                       exclusion_theta: float = math.radians(10.0),
                       ratio_of_interest: float = 0.8) -> SearchResult:
    """The pose in ``window`` that puts ``source`` best onto the field's target.

    Args:
        source: ``(N, 2)`` source points in the source frame, m.
        field: the target's likelihood field.
        window: the poses searched (source frame in the target frame).
        angle_step: heading spacing, rad.
        exclusion_xy, exclusion_theta: a competitor must lie farther than this from the
            best pose (m, or rad in heading).
        ratio_of_interest: the competitor search stops once no block can reach this
            fraction of the best score.

    Returns:
        The :class:`SearchResult`.
    """
    source = np.asarray(source, dtype=float).reshape(-1, 2)
    if len(source) == 0:
        raise ValueError("correlative search of an empty source")
    center = np.asarray(window.center, dtype=float)
    half = np.asarray(window.half_width, dtype=float)
    res = field.resolution
    f = field.factor
    n_theta = int(math.floor(half[2] / angle_step + 1e-9))
    thetas = center[2] + angle_step * np.arange(-n_theta, n_theta + 1)
    # Translation offsets in fine cells, block starts every f cells.
    n_x = int(math.ceil(half[0] / res))
    n_y = int(math.ceil(half[1] / res))
    starts_x = np.arange(-n_x, n_x + 1, f)
    starts_y = np.arange(-n_y, n_y + 1, f)

    base = []            # (T, N, 2) cell indices of the points at each heading, zero offset
    coarse = np.empty((len(thetas), len(starts_x), len(starts_y)))
    for k, theta in enumerate(thetas):
        moved = source @ rotation(theta).T + center[:2]
        cells = field.cells(moved)
        base.append(cells)
        ix = cells[:, 0][:, None, None] + starts_x[None, :, None]
        iy = cells[:, 1][:, None, None] + starts_y[None, None, :]
        ix, iy = np.broadcast_arrays(ix, iy)
        coarse[k] = LikelihoodField._lookup(field.coarse, ix, iy).mean(axis=0)
    base = np.array(base)
    order = np.argsort(-coarse, axis=None, kind="stable")
    bounds = coarse.ravel()[order]
    fine_offsets = np.stack(np.meshgrid(np.arange(f), np.arange(f), indexing="ij"),
                            axis=-1).reshape(-1, 2)

    def refine(flat: np.ndarray, exclude: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Best fine score and its pose for each coarse block ``flat`` (indices), among the
        poses distinct from ``exclude`` if given."""
        k, a, b = np.unravel_index(flat, coarse.shape)
        off_x = starts_x[a][:, None] + fine_offsets[None, :, 0]      # (B, f²)
        off_y = starts_y[b][:, None] + fine_offsets[None, :, 1]
        ix = base[k][:, :, 0][:, None, :] + off_x[:, :, None]        # (B, f², N)
        iy = base[k][:, :, 1][:, None, :] + off_y[:, :, None]
        scores = LikelihoodField._lookup(field.fine, ix, iy).mean(axis=2)
        # Offsets outside the window (the last block may overhang) do not count.
        inside = (np.abs(off_x) <= n_x) & (np.abs(off_y) <= n_y)
        if exclude is not None:
            far_xy = np.hypot(center[0] + res * off_x - exclude[0],
                              center[1] + res * off_y - exclude[1]) > exclusion_xy
            far_theta = np.abs(wrap_angle(thetas[k] - exclude[2])) > exclusion_theta
            inside &= far_xy | far_theta[:, None]
        scores = np.where(inside, scores, -1.0)
        best = np.argmax(scores, axis=1)
        rows = np.arange(len(flat))
        poses = np.column_stack((center[0] + res * off_x[rows, best],
                                 center[1] + res * off_y[rows, best], thetas[k]))
        return scores[rows, best], poses

    batch = 16
    best_score, best_pose, blocks = -1.0, center.copy(), 0
    position = 0
    while position < len(order) and bounds[position] > best_score:
        chunk = order[position:position + batch]
        scores, poses = refine(chunk)
        blocks += len(chunk)
        top = int(np.argmax(scores))
        if scores[top] > best_score:
            best_score, best_pose = float(scores[top]), poses[top]
        position += len(chunk)

    # The best distinct competitor: blocks whose poses all lie near the best are skipped.
    k_all, a_all, b_all = np.unravel_index(order, coarse.shape)
    near_theta = np.abs(wrap_angle(thetas[k_all] - best_pose[2])) <= exclusion_theta
    block_x = center[0] + res * (starts_x[a_all] + 0.5 * (f - 1))
    block_y = center[1] + res * (starts_y[b_all] + 0.5 * (f - 1))
    block_reach = math.sqrt(2.0) * 0.5 * (f - 1) * res
    near_xy = (np.hypot(block_x - best_pose[0], block_y - best_pose[1]) + block_reach
               <= exclusion_xy)
    candidates = order[~(near_theta & near_xy)]
    candidate_bounds = coarse.ravel()[candidates]
    competitor_score, competitor_pose = 0.0, None
    floor = ratio_of_interest * best_score
    position = 0
    while (position < len(candidates) and candidate_bounds[position] > floor
           and candidate_bounds[position] > competitor_score):
        chunk = candidates[position:position + batch]
        scores, poses = refine(chunk, best_pose)
        blocks += len(chunk)
        top = int(np.argmax(scores))
        if scores[top] > competitor_score:
            competitor_score, competitor_pose = float(scores[top]), poses[top]
        position += len(chunk)
    if competitor_score < floor:
        competitor_score, competitor_pose = 0.0, None
    best_pose = best_pose.copy()
    best_pose[2] = wrap_angle(best_pose[2])
    return SearchResult(pose=best_pose, score=max(best_score, 0.0),
                        competitor_score=competitor_score, competitor_pose=competitor_pose,
                        headings=len(thetas), blocks=blocks)
