"""Compiled kernel of the local line fits (:class:`scanmatch.target.Target`).

The same algorithm as the array code in :mod:`scanmatch.target` (which stays as its
reference and is what the tests compare it with), one neighbourhood at a time: a line fit
costs ~12 neighbours, so the array version spends its time in numpy's per-call overhead
(about 10 µs per target point; 73 % of the Intel log's neighbourhoods take the robust
least-median path). :func:`scanmatch.target.fit_rows` takes only the kept neighbours from
here and fits the lines to them in array code, so that the lines are bit-identical to the
reference's. Also here: the grid search behind :meth:`scanmatch.target.Target.nearest`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The constants of scanmatch.target (kept equal by tests/test_scanmatch_match.py).
CANDIDATES = 8
INLIER_GATE = 3.5
CLEAN_FLATNESS = 0.005
MAD_TO_SIGMA = 1.4826
LMEDS_SMALL_SAMPLE = 5.0


@njit(cache=True)
def _lower_median(values: np.ndarray, mask: np.ndarray, scratch: np.ndarray) -> float:
    """Lower median of ``values[mask]`` (inf when nothing is masked in)."""
    n = 0
    for j in range(len(values)):
        if mask[j]:
            scratch[n] = values[j]
            n += 1
    if n == 0:
        return np.inf
    # Insertion sort: a neighbourhood holds a dozen values.
    for a in range(1, n):
        value = scratch[a]
        b = a - 1
        while b >= 0 and scratch[b] > value:
            scratch[b + 1] = scratch[b]
            b -= 1
        scratch[b + 1] = value
    return scratch[(n - 1) // 2]


@njit(cache=True)
def _fit_one(g: np.ndarray, mask: np.ndarray, out_mean: np.ndarray, centred: np.ndarray
             ) -> tuple[float, float, float, float, float]:
    """Total-least-squares line through the masked rows of ``g`` ``(k, 2)``: fills
    ``out_mean (2,)`` and ``centred (k, 2)`` (0 where masked out); returns
    ``(tangent_x, tangent_y, major, minor, count)``."""
    k = g.shape[0]
    count = 0
    for j in range(k):
        if mask[j]:
            count += 1
    w = 1.0 / max(count, 1)
    mx = 0.0
    my = 0.0
    for j in range(k):
        if mask[j]:
            mx += w * g[j, 0]
            my += w * g[j, 1]
    out_mean[0] = mx
    out_mean[1] = my
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    for j in range(k):
        if mask[j]:
            cx = g[j, 0] - mx
            cy = g[j, 1] - my
            centred[j, 0] = cx
            centred[j, 1] = cy
            sxx += w * cx * cx
            syy += w * cy * cy
            sxy += w * cx * cy
        else:
            centred[j, 0] = 0.0
            centred[j, 1] = 0.0
    half_gap = math.hypot(0.5 * (sxx - syy), sxy)
    phi = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    mean_scatter = 0.5 * (sxx + syy)
    return (math.cos(phi), math.sin(phi), mean_scatter + half_gap, mean_scatter - half_gap,
            float(count))


@njit(cache=True)
def _dominant_inliers(g: np.ndarray, mask: np.ndarray, sigma_floor: float,
                      out: np.ndarray, scratch: np.ndarray, centred: np.ndarray,
                      offsets: np.ndarray, best_offsets: np.ndarray, inliers: np.ndarray,
                      mean: np.ndarray) -> None:
    """The neighbours on the dominant line of one neighbourhood into ``out (k,)`` (see
    :func:`scanmatch.target._dominant_line_inliers`); the last five are work arrays."""
    k = g.shape[0]
    count = 0
    for j in range(k):
        if mask[j]:
            count += 1
    m = min(CANDIDATES, k - 1)
    last_valid = max(count - 1, 1)
    best_median = np.inf
    best = -1
    for p in range(k - m, k):
        ci = min(max(last_valid - (k - 1 - p), 1), k - 1)
        valid = mask[ci] and ci <= last_valid
        dx = g[ci, 0] - g[0, 0]
        dy = g[ci, 1] - g[0, 1]
        length = math.sqrt(dx * dx + dy * dy)
        valid = valid and length > 0.0
        scale = max(length, 1e-12)
        dx /= scale
        dy /= scale
        for j in range(k):
            offsets[j] = abs(-dy * (g[j, 0] - g[0, 0]) + dx * (g[j, 1] - g[0, 1]))
        median = _lower_median(offsets, mask, scratch) if valid else np.inf
        if best < 0 or median < best_median:
            best = p
            best_median = median
            best_offsets[:] = offsets
    if not math.isfinite(best_median):
        out[:] = mask
        return
    dof = max(count - 2, 1)
    robust = MAD_TO_SIGMA * (1.0 + LMEDS_SMALL_SAMPLE / dof) * best_median
    gate = INLIER_GATE * max(robust, sigma_floor)
    for j in range(k):
        inliers[j] = mask[j] and best_offsets[j] <= gate
    tx, ty, _, _, _ = _fit_one(g, inliers, mean, centred)
    nx, ny = -ty, tx
    for j in range(k):
        refined = abs((g[j, 0] - mean[0]) * nx + (g[j, 1] - mean[1]) * ny)
        out[j] = mask[j] and refined <= gate


@njit(cache=True)
def fit_lines(points: np.ndarray, neighbors: np.ndarray, mask_in: np.ndarray,
              sigma_floor: float, max_line_flatness: float,
              mean: np.ndarray, normal: np.ndarray, tangent: np.ndarray, mask: np.ndarray,
              along: np.ndarray, along_sq: np.ndarray, count: np.ndarray,
              is_line: np.ndarray, scatter: np.ndarray) -> None:
    """Fit the local line of every row of ``neighbors`` ``(K, k)`` (indices into
    ``points (M, 2)``, valid where ``mask_in``) into the output rows ``(K, ...)``."""
    n_rows, k = neighbors.shape
    g = np.empty((k, 2))
    centred = np.empty((k, 2))
    scratch = np.empty(k)
    offset = np.empty(k)
    row_mask = np.empty(k, dtype=np.bool_)
    robust_mask = np.empty(k, dtype=np.bool_)
    row_mean = np.empty(2)
    work = (np.empty(k), np.empty(k), np.empty(k, dtype=np.bool_), np.empty(2))
    for i in range(n_rows):
        for j in range(k):
            g[j, 0] = points[neighbors[i, j], 0]
            g[j, 1] = points[neighbors[i, j], 1]
            row_mask[j] = mask_in[i, j]
        tx, ty, major, minor, n = _fit_one(g, row_mask, row_mean, centred)
        nx, ny = -ty, tx
        for j in range(k):
            offset[j] = abs(centred[j, 0] * nx + centred[j, 1] * ny)
        gate = INLIER_GATE * max(MAD_TO_SIGMA * _lower_median(offset, row_mask, scratch),
                                 sigma_floor)
        clean = minor <= CLEAN_FLATNESS * major
        if clean:
            for j in range(k):
                if row_mask[j] and not offset[j] <= gate:
                    clean = False
                    break
        if not clean:
            _dominant_inliers(g, row_mask, sigma_floor, robust_mask, scratch, centred,
                              work[0], work[1], work[2], work[3])
            row_mask[:] = robust_mask
            tx, ty, major, minor, n = _fit_one(g, row_mask, row_mean, centred)
            nx, ny = -ty, tx
        total = 0.0
        for j in range(k):
            a = centred[j, 0] * tx + centred[j, 1] * ty
            along[i, j] = a
            total += a * a
            mask[i, j] = row_mask[j]
        mean[i, 0] = row_mean[0]
        mean[i, 1] = row_mean[1]
        normal[i, 0] = nx
        normal[i, 1] = ny
        tangent[i, 0] = tx
        tangent[i, 1] = ty
        along_sq[i] = total
        c = int(n)
        count[i] = c
        flatness = minor / major if major > 0.0 else 1.0
        scatter[i] = max(minor, 0.0) * c / (c - 2) if c > 2 else 0.0
        is_line[i] = c >= 3 and flatness <= max_line_flatness


# ----------------------------------------------------------------------------- nearest


@njit(cache=True)
def grid_build(points: np.ndarray, cell: float, x0: float, y0: float, nx: int, ny: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Bucket ``points (M, 2)`` into an ``nx × ny`` grid of ``cell`` m squares from
    ``(x0, y0)``: ``(order (M,), start (nx·ny + 1,))``, the points of cell ``c`` being
    ``order[start[c]:start[c + 1]]`` in index order."""
    m = len(points)
    key = np.empty(m, dtype=np.int64)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for i in range(m):
        cx = min(int((points[i, 0] - x0) / cell), nx - 1)
        cy = min(int((points[i, 1] - y0) / cell), ny - 1)
        key[i] = cy * nx + cx
        start[key[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(m, dtype=np.int64)
    for i in range(m):
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return order, start


@njit(cache=True)
def grid_nearest(points: np.ndarray, order: np.ndarray, start: np.ndarray, cell: float,
                 x0: float, y0: float, nx: int, ny: int, queries: np.ndarray,
                 max_distance: float) -> np.ndarray:
    """Index of the nearest of ``points`` to each of ``queries (N, 2)`` closer than
    ``max_distance`` (≤ ``cell``, so the 3 × 3 cells around a query hold it), else -1;
    of equally near points the lowest index."""
    out = np.full(len(queries), -1, dtype=np.intp)
    bound = max_distance * max_distance
    for i in range(len(queries)):
        fx = math.floor((queries[i, 0] - x0) / cell)
        fy = math.floor((queries[i, 1] - y0) / cell)
        if not (-2.0 < fx < nx + 1.0 and -2.0 < fy < ny + 1.0):
            continue  # more than a cell outside the grid (or not finite): nothing near
        cx, cy = int(fx), int(fy)
        best = np.inf
        arg = -1
        for yy in range(max(cy - 1, 0), min(cy + 2, ny)):
            for xx in range(max(cx - 1, 0), min(cx + 2, nx)):
                c = yy * nx + xx
                for s in range(start[c], start[c + 1]):
                    j = order[s]
                    dx = queries[i, 0] - points[j, 0]
                    dy = queries[i, 1] - points[j, 1]
                    d = dx * dx + dy * dy
                    if d < best or (d == best and j < arg):
                        best = d
                        arg = j
        if best < bound:
            out[i] = arg
    return out
