"""Compiled branch and bound of :func:`vorslam.loops.search.correlative_search`.

The same algorithm as the array code of :func:`vorslam.loops.search.correlative_search_reference`
(which stays as its reference and is what the tests compare it with), node by node: a
search expands a few hundred to a few thousand nodes in batches of 32, so the array
version spends its time in Python's heap and numpy's per-call overhead (pop_best was 27 %
of the Intel 910-scan run's CPU). The result is bit-identical to the reference:

* the queue orders nodes by the whole tuple ``(-bound, level, heading, x, y)``, as
  ``heapq`` on the reference's tuples does, so the nodes come off it in the same order
  whatever the heap's layout, and batches are taken off and expanded the same way;
* a node's bound is the sum of its looked-up cells in numpy's pairwise order (blocks of
  eight partial sums below 128 terms, halves above), times ``1 / N``, as
  ``ndarray.sum(axis=1)`` computes it on a row;
* the exclusion test uses ``math.hypot`` and the scalar arithmetic of
  :func:`vorslam.geometry.wrap_angle`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


@njit(cache=True)
def _block_sum(a: np.ndarray, lo: int, n: int) -> float:
    """numpy's sum of ``a[lo:lo + n]`` for ``n <= 128``: eight partial sums."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0 = a[lo]
    r1 = a[lo + 1]
    r2 = a[lo + 2]
    r3 = a[lo + 3]
    r4 = a[lo + 4]
    r5 = a[lo + 5]
    r6 = a[lo + 6]
    r7 = a[lo + 7]
    i = 8
    stop = n - (n % 8)
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True)
def pairwise_sum(a: np.ndarray, lo: int, n: int) -> float:
    """Sum of ``a[lo:lo + n]`` in numpy's pairwise order (``np.add.reduce`` on a
    contiguous float64 row): above 128 terms, the sum of two halves (the first a multiple
    of 8). Without recursion (numba's cache does not reload recursive functions)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    # Post-order walk of the halving tree: a task (lo, n, 1) adds its halves' two sums.
    tasks = np.empty((128, 3), dtype=np.int64)
    values = np.empty(128)
    num_tasks = 1
    num_values = 0
    tasks[0, 0] = lo
    tasks[0, 1] = n
    tasks[0, 2] = 0
    while num_tasks > 0:
        num_tasks -= 1
        t_lo, t_n, stage = tasks[num_tasks, 0], tasks[num_tasks, 1], tasks[num_tasks, 2]
        if stage == 1:
            right = values[num_values - 1]
            left = values[num_values - 2]
            num_values -= 2
            values[num_values] = left + right
            num_values += 1
        elif t_n <= 128:
            values[num_values] = _block_sum(a, t_lo, t_n)
            num_values += 1
        else:
            n2 = t_n // 2
            n2 -= n2 % 8
            tasks[num_tasks, 0] = t_lo
            tasks[num_tasks, 1] = t_n
            tasks[num_tasks, 2] = 1
            tasks[num_tasks + 1, 0] = t_lo + n2
            tasks[num_tasks + 1, 1] = t_n - n2
            tasks[num_tasks + 1, 2] = 0
            tasks[num_tasks + 2, 0] = t_lo
            tasks[num_tasks + 2, 1] = n2
            tasks[num_tasks + 2, 2] = 0
            num_tasks += 3
    return values[0]


@njit(cache=True)
def _less(hv: np.ndarray, hi: np.ndarray, a: int, b: int) -> bool:
    """Whether heap entry ``a`` sorts before ``b`` (lexicographic on the tuple)."""
    if hv[a] != hv[b]:
        return hv[a] < hv[b]
    for c in range(4):
        if hi[a, c] != hi[b, c]:
            return hi[a, c] < hi[b, c]
    return False


@njit(cache=True)
def _swap(hv: np.ndarray, hi: np.ndarray, a: int, b: int) -> None:
    value = hv[a]
    hv[a] = hv[b]
    hv[b] = value
    for c in range(4):
        tmp = hi[a, c]
        hi[a, c] = hi[b, c]
        hi[b, c] = tmp


@njit(cache=True)
def _sift_up(hv: np.ndarray, hi: np.ndarray, pos: int) -> None:
    while pos > 0:
        parent = (pos - 1) >> 1
        if _less(hv, hi, pos, parent):
            _swap(hv, hi, pos, parent)
            pos = parent
        else:
            break


@njit(cache=True)
def _sift_down(hv: np.ndarray, hi: np.ndarray, size: int, pos: int) -> None:
    while True:
        left = 2 * pos + 1
        if left >= size:
            break
        best = left
        right = left + 1
        if right < size and _less(hv, hi, right, left):
            best = right
        if _less(hv, hi, best, pos):
            _swap(hv, hi, best, pos)
            pos = best
        else:
            break


@njit(cache=True)
def _grow(hv: np.ndarray, hi: np.ndarray, count: int, capacity: int
          ) -> tuple[np.ndarray, np.ndarray]:
    """The heap's arrays copied into ``capacity`` rows."""
    new_v = np.empty(capacity)
    new_i = np.empty((capacity, 4), dtype=np.int64)
    new_v[:count] = hv[:count]
    new_i[:count] = hi[:count]
    return new_v, new_i


@njit(cache=True)
def _node_value(grid: np.ndarray, base_x: np.ndarray, base_y: np.ndarray, k: int, ox: int,
                oy: int, clip: bool, shape0: int, width: int, scratch: np.ndarray,
                inverse_n: float) -> float:
    """Score (level 0) or bound of the node at heading ``k``, offset ``(ox, oy)`` cells."""
    n = base_x.shape[1]
    for i in range(n):
        ix = base_x[k, i] + ox
        iy = base_y[k, i] + oy
        if clip:
            ix = min(max(ix, 0), shape0 - 1)
            iy = min(max(iy, 0), width - 1)
        scratch[i] = grid[ix * width + iy]
    return pairwise_sum(scratch, 0, n) * inverse_n


@njit(cache=True)
def _wrap(angle: float) -> float:
    return angle - TWO_PI * math.ceil((angle - math.pi) / TWO_PI)


@njit(cache=True)
def _far_enough(size: np.ndarray, level: int, k: int, ox: int, oy: int, thetas: np.ndarray,
                center: np.ndarray, res: float, peaks: np.ndarray, num_peaks: int,
                exclusion_xy: float, exclusion_theta: float) -> bool:
    span = res * (size[level] - 1)
    for p in range(num_peaks):
        if abs(_wrap(thetas[k] - peaks[p, 2])) > exclusion_theta:
            continue
        x0 = center[0] + res * ox - peaks[p, 0]
        y0 = center[1] + res * oy - peaks[p, 1]
        if level == 0:
            if math.hypot(x0, y0) <= exclusion_xy:
                return False
        elif math.hypot(max(abs(x0), abs(x0 + span)), max(abs(y0), abs(y0 + span))) \
                <= exclusion_xy:
            return False
    return True


@njit(cache=True)
def branch_and_bound(grids: np.ndarray, shape0: int, width: int, base_x: np.ndarray,
                     base_y: np.ndarray, clip: bool, thetas: np.ndarray, center: np.ndarray,
                     res: float, size: np.ndarray, top: int, n_x: int, n_y: int, factor: int,
                     exclusion_xy: float, exclusion_theta: float, ratio_of_interest: float,
                     min_score: float, max_peaks: int, batch: int
                     ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The peaks of the search (see the module docstring and the reference).

    Args:
        grids: ``(L + 1, S)`` the field's levels, flattened (row ``l``: level ``l``).
        base_x, base_y: ``(T, N)`` the source's cells at each heading, zero offset.
        size: ``(top + 1,)`` block edge of each level, cells.

    Returns:
        ``(scores (max_peaks,), poses (max_peaks, 3) unwrapped, peaks found, nodes expanded)``.
    """
    n_theta = base_x.shape[0]
    n_points = base_x.shape[1]
    inverse_n = 1.0 / n_points
    scratch = np.empty(n_points)
    capacity = 1024
    hv = np.empty(capacity)                      # -bound
    hi = np.empty((capacity, 4), dtype=np.int64)  # level, heading, x, y
    count = 0
    prune = ratio_of_interest * min_score
    step = size[top]
    # Root nodes: every heading x the top-level blocks covering [-n, n] on each axis.
    for k in range(n_theta):
        x = -n_x
        while x < n_x + 1:
            y = -n_y
            while y < n_y + 1:
                value = _node_value(grids[top], base_x, base_y, k, x, y, clip, shape0, width,
                                    scratch, inverse_n)
                if value >= prune:
                    if count == capacity:
                        capacity *= 2
                        hv, hi = _grow(hv, hi, count, capacity)
                    hv[count] = -value
                    hi[count, 0] = top
                    hi[count, 1] = k
                    hi[count, 2] = x
                    hi[count, 3] = y
                    count += 1
                    _sift_up(hv, hi, count - 1)
                y += step
            x += step
    scores = np.zeros(max_peaks)
    peaks = np.zeros((max_peaks, 3))
    num_peaks = 0
    expanded = 0
    nodes = np.empty((batch, 4), dtype=np.int64)
    child_x = np.empty(factor * factor, dtype=np.int64)
    child_y = np.empty(factor * factor, dtype=np.int64)
    children = np.empty((factor * factor, n_points))
    floor = min_score
    distinct = False
    while True:
        # pop_best(floor, distinct)
        found = False
        while count > 0:
            negative = hv[0]
            if -negative < floor:
                break
            if hi[0, 0] == 0:
                k, ox, oy = hi[0, 1], hi[0, 2], hi[0, 3]
                count -= 1
                _swap(hv, hi, 0, count)
                _sift_down(hv, hi, count, 0)
                if (abs(ox) <= n_x and abs(oy) <= n_y
                        and (not distinct
                             or _far_enough(size, 0, k, ox, oy, thetas, center, res, peaks,
                                            num_peaks, exclusion_xy, exclusion_theta))):
                    scores[num_peaks] = -negative
                    peaks[num_peaks, 0] = center[0] + res * ox
                    peaks[num_peaks, 1] = center[1] + res * oy
                    peaks[num_peaks, 2] = thetas[k]
                    found = True
                    break
                continue
            taken = 0
            while (count > 0 and taken < batch and hi[0, 0] > 0 and -hv[0] >= floor):
                level, k, ox, oy = hi[0, 0], hi[0, 1], hi[0, 2], hi[0, 3]
                count -= 1
                _swap(hv, hi, 0, count)
                _sift_down(hv, hi, count, 0)
                if not distinct or _far_enough(size, level, k, ox, oy, thetas, center, res,
                                               peaks, num_peaks, exclusion_xy,
                                               exclusion_theta):
                    nodes[taken, 0] = level
                    nodes[taken, 1] = k
                    nodes[taken, 2] = ox
                    nodes[taken, 3] = oy
                    taken += 1
            if taken == 0:
                continue
            expanded += taken
            keep_at = floor if distinct else prune
            for t in range(taken):
                level = nodes[t, 0]
                span = size[level - 1]
                grid = grids[level - 1]
                k = nodes[t, 1]
                # The children inside the window, then their cells point by point: the
                # children of one point lie within a few blocks (cache-friendly in a large
                # field); each child's sum in the pairwise order over its row.
                n_children = 0
                for cx in range(factor):
                    ox = nodes[t, 2] + span * cx
                    if not (ox <= n_x and ox + span - 1 >= -n_x):
                        continue
                    for cy in range(factor):
                        oy = nodes[t, 3] + span * cy
                        if not (oy <= n_y and oy + span - 1 >= -n_y):
                            continue
                        child_x[n_children] = ox
                        child_y[n_children] = oy
                        n_children += 1
                for i in range(n_points):
                    bx = base_x[k, i]
                    by = base_y[k, i]
                    for c in range(n_children):
                        ix = bx + child_x[c]
                        iy = by + child_y[c]
                        if clip:
                            ix = min(max(ix, 0), shape0 - 1)
                            iy = min(max(iy, 0), width - 1)
                        children[c, i] = grid[ix * width + iy]
                for c in range(n_children):
                    value = pairwise_sum(children[c], 0, n_points) * inverse_n
                    if value >= keep_at:
                        if count == capacity:
                            capacity *= 2
                            hv, hi = _grow(hv, hi, count, capacity)
                        hv[count] = -value
                        hi[count, 0] = level - 1
                        hi[count, 1] = k
                        hi[count, 2] = child_x[c]
                        hi[count, 3] = child_y[c]
                        count += 1
                        _sift_up(hv, hi, count - 1)
        if not found:
            break
        num_peaks += 1
        if num_peaks >= max_peaks:
            break
        floor = max(ratio_of_interest * scores[0], 1e-12)
        distinct = True
    return scores, peaks, num_peaks, expanded


# ---------------------------------------------------------------- likelihood field


@njit(cache=True)
def squared_distance_within(occupied: np.ndarray, radius: int) -> np.ndarray:
    """``(H, W)`` squared distance (cells²) from every cell to the nearest occupied cell of
    the boolean ``(H, W)`` grid: exact where it is below ``radius²``, inf elsewhere.

    Exact because a nearest cell closer than ``radius`` lies fewer than ``radius`` rows
    away: per row the distance to the nearest occupied cell of that row (two sweeps), then
    per cell the minimum over the rows within ``radius`` of (row offset)² + that, along
    rows (contiguous, vectorised)."""
    h, w = occupied.shape
    far = np.inf
    along = np.empty((h, w))                 # squared distance within the row
    for i in range(h):
        last = -1
        for j in range(w):
            if occupied[i, j]:
                last = j
            along[i, j] = far if last < 0 else float((j - last) * (j - last))
        last = -1
        for j in range(w - 1, -1, -1):
            if occupied[i, j]:
                last = j
            if last >= 0:
                d = float((last - j) * (last - j))
                if d < along[i, j]:
                    along[i, j] = d
    out = np.empty((h, w))
    limit = float(radius * radius)
    for i in range(h):
        row = out[i]
        row[:] = along[i]
        for di in range(1, radius):
            extra = float(di * di)
            for ii in (i - di, i + di):
                if ii < 0 or ii >= h:
                    continue
                other = along[ii]
                for j in range(w):
                    value = other[j] + extra
                    if value < row[j]:
                        row[j] = value
        for j in range(w):
            if row[j] >= limit:
                row[j] = far
    return out


@njit(cache=True)
def block_maxima(stack: np.ndarray, shape0: int, shape1: int, factor: int,
                 low_cell: np.ndarray, high_cell: np.ndarray) -> None:
    """Fill rows ``1..L`` of ``stack`` ``(L + 1, shape0 * shape1)``: level ``l`` at cell
    ``(i, j)`` is the maximum of the finest level (row 0, non-negative, zero outside the
    box ``low_cell..high_cell``) over ``[i, i + f^l) × [j, j + f^l)`` (zero beyond the
    grid), from level ``l - 1`` at ``f`` strides per axis (max is exact in any order)."""
    levels = stack.shape[0] - 1
    h0, h1 = high_cell[0], high_cell[1]
    # Work array over the rows and columns any level can reach (box offset (g0, g1)).
    top = factor**levels
    g0 = max(low_cell[0] - (top - 1), 0)
    g1 = max(low_cell[1] - (top - 1), 0)
    tmp = np.empty((max(h0 - g0, 0), max(h1 - g1, 0)))
    stride = 1
    for level in range(1, levels + 1):
        size = stride * factor
        r0 = max(low_cell[0] - (size - 1), 0)
        c0 = max(low_cell[1] - (size - 1), 0)
        prev = stack[level - 1]
        cur = stack[level]
        # Along rows (j), then along columns (i); outside [r0, h0) × [c0, h1) all zero
        # (the levels are zero outside their reach, so windows are cut there).
        for i in range(r0, h0):
            base = i * shape1
            t = tmp[i - g0]
            for j in range(c0, h1):
                t[j - g1] = prev[base + j]
            for a in range(1, factor):
                shift = a * stride
                for j in range(c0, min(h1, shape1 - shift)):
                    t[j - g1] = max(t[j - g1], prev[base + j + shift])
        for i in range(r0, h0):
            base = i * shape1
            t = tmp[i - g0]
            for j in range(c0, h1):
                cur[base + j] = t[j - g1]
            for a in range(1, factor):
                ii = i + a * stride
                if ii >= h0:
                    break
                other = tmp[ii - g0]
                for j in range(c0, h1):
                    cur[base + j] = max(cur[base + j], other[j - g1])
        stride = size
