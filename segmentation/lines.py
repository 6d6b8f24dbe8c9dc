"""From ordered laser points to line segments with covariance (DESIGN section 3, step 2).

All functions work in the **laser frame** (sensor at the origin), where a point is
``r (cos phi, sin phi)`` and only its range ``r`` is noisy; the caller moves the result
into the robot frame. Points are ``(N, 2)`` float arrays in beam order; index ranges are
half-open ``[first, stop)`` into them unless said otherwise. Everything is vectorised over
segments (cumulative moments, ``reduceat``), so the cost is a few dozen numpy calls per
scan, not per segment.

A line is ``(rho, alpha)``: the points ``p`` with ``p · (cos alpha, sin alpha) = rho`` and
``rho >= 0`` (the normal points from the sensor to the line).
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------- clusters


def breakpoint_clusters(
    angles: np.ndarray,
    ranges: np.ndarray,
    beams: np.ndarray,
    sigma: np.ndarray,
    incidence: float,
    noise_sigmas: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Split the ordered points into clusters at missing beams and at range jumps.

    The adaptive breakpoint detector of Borges & Aldon (2004): neighbours ``n-1, n`` stay
    in one cluster when ``|p_n - p_{n-1}| <= r sin(dphi) / sin(incidence - dphi) + k sigma``,
    the distance of two beams on a wall seen at the shallowest accepted incidence, plus
    the range noise. ``r`` is the nearer of the two ranges, so the result does not depend
    on the direction of the scan.

    Args:
        angles: ``(N,)`` beam angles of the points, rad, increasing.
        ranges: ``(N,)`` ranges, m.
        beams: ``(N,)`` beam index of each point in its scan (a jump = a missing beam).
        sigma: ``(N,)`` range std, m.
        incidence: the shallowest incidence (rad) of a wall kept in one cluster.
        noise_sigmas: the range-noise allowance ``k``, in range stds.

    Returns:
        ``(first, stop)``: ``(C,)`` int arrays, cluster ``c`` is points ``[first[c], stop[c])``.
    """
    n = len(ranges)
    if n == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    dphi = np.diff(angles)
    near = np.minimum(ranges[1:], ranges[:-1])
    step = np.hypot(np.diff(ranges * np.cos(angles)), np.diff(ranges * np.sin(angles)))
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = near * np.sin(dphi) / np.sin(incidence - dphi)
    threshold = reach + noise_sigmas * np.maximum(sigma[1:], sigma[:-1])
    joined = (np.diff(beams) == 1) & (dphi < incidence) & (step <= threshold)
    cuts = np.flatnonzero(~joined) + 1
    first = np.concatenate(([0], cuts)).astype(np.intp)
    stop = np.concatenate((cuts, [n])).astype(np.intp)
    return first, stop


# ------------------------------------------------------------------- grouped helpers


def xy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``(N, 2)`` array of the columns ``x``, ``y`` (cheaper than ``column_stack``)."""
    out = np.empty((len(x), 2))
    out[:, 0] = x
    out[:, 1] = y
    return out


def shared_ends(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For pieces with inclusive ends ``a, b`` ``(K,)``: whether each shares its first
    point with the previous piece, and its last point with the next one."""
    before = np.zeros(len(a), dtype=bool)
    after = np.zeros(len(a), dtype=bool)
    joint = a[1:] == b[:-1]
    before[1:] = joint
    after[:-1] = joint
    return before, after


def _group_indices(first: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The concatenated ``arange(first[g], stop[g])`` and the group of each entry."""
    counts = stop - first
    group = np.repeat(np.arange(len(first)), counts)
    offsets = np.cumsum(counts) - counts
    index = first[group] + (np.arange(group.size) - offsets[group])
    return index, group


def _group_argmax(values: np.ndarray, group: np.ndarray, groups: int) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """Per group: the maximum of ``values`` and the position (into ``values``) of its first
    occurrence; groups must be contiguous and non-empty."""
    starts = np.flatnonzero(np.diff(group, prepend=-1))
    maxima = np.maximum.reduceat(values, starts)
    hits = np.flatnonzero(values == maxima[group])
    _, first_hit = np.unique(group[hits], return_index=True)
    return maxima, hits[first_hit]


def _chord_threshold(sigma_point: np.ndarray, sigma_a: np.ndarray, sigma_b: np.ndarray,
                     sigmas: float) -> np.ndarray:
    """How far (m) a point may lie from a line through two noisy end points: ``k`` stds of
    the point's own noise combined with the line's (about that of the mean end point)."""
    return sigmas * np.sqrt(sigma_point**2 + 0.5 * (sigma_a**2 + sigma_b**2))


# ----------------------------------------------------------------------------- split


def split(
    points: np.ndarray,
    sigma: np.ndarray,
    first: np.ndarray,
    stop: np.ndarray,
    sigmas: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Iterative end-point fit: split every cluster until each piece is a line.

    A piece ``[a, b]`` (inclusive) is split at its point farthest from the chord ``p_a p_b``
    (measured in units of :func:`_chord_threshold`) while that point is out of threshold;
    the two halves share the split point. All pieces of one depth are split at once.

    Args:
        points: ``(N, 2)`` points, m (laser frame).
        sigma: ``(N,)`` range std of each point, m.
        first, stop: ``(C,)`` the clusters as half-open index ranges.
        sigmas: the threshold in stds.

    Returns:
        ``(a, b)``: ``(K,)`` inclusive end indices of the pieces, in beam order;
        neighbouring pieces of one cluster share an end index.
    """
    done_a: list[np.ndarray] = []
    done_b: list[np.ndarray] = []
    a = np.asarray(first, dtype=np.intp)
    b = np.asarray(stop, dtype=np.intp) - 1
    while a.size:
        has_inside = b - a >= 2
        done_a.append(a[~has_inside])
        done_b.append(b[~has_inside])
        a, b = a[has_inside], b[has_inside]
        if not a.size:
            break
        index, group = _group_indices(a + 1, b)
        pa, pb = points[a], points[b]
        chord = pb - pa
        length = np.hypot(chord[:, 0], chord[:, 1])
        rel = points[index] - pa[group]
        distance = np.abs(chord[group, 0] * rel[:, 1] - chord[group, 1] * rel[:, 0])
        distance /= np.maximum(length[group], 1e-12)
        ratio = distance / _chord_threshold(sigma[index], sigma[a][group], sigma[b][group],
                                            sigmas)
        worst, at = _group_argmax(ratio, group, a.size)
        cut = worst > 1.0
        done_a.append(a[~cut])
        done_b.append(b[~cut])
        k = index[at[cut]]
        a = np.concatenate((a[cut], k))
        b = np.concatenate((k, b[cut]))
    a = np.concatenate(done_a) if done_a else np.zeros(0, dtype=np.intp)
    b = np.concatenate(done_b) if done_b else np.zeros(0, dtype=np.intp)
    order = np.lexsort((b, a))
    return a[order], b[order]


# ------------------------------------------------------------------ total least squares


def _moments(points: np.ndarray, angles: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """``(N + 1, 9)`` cumulative moments of the points, starting at zero.

    Columns: ``1, x, y, xx, yy, xy`` and the range-noise scatter ``sigma² cc, sigma² ss,
    sigma² cs`` (``c, s`` = cos, sin of the beam angle).
    """
    x, y = points[:, 0], points[:, 1]
    c, s, var = np.cos(angles), np.sin(angles), sigma**2
    terms = np.column_stack((np.ones_like(x), x, y, x * x, y * y, x * y,
                             var * c * c, var * s * s, var * c * s))
    return np.vstack((np.zeros((1, 9)), np.cumsum(terms, axis=0)))


def _lines_from_moments(m: np.ndarray) -> tuple[np.ndarray, ...]:
    """Bias-corrected total-least-squares lines of point groups from summed moments ``(G, 9)``.

    Range noise along the beam is anisotropic: it adds ``sum sigma_i² b_i b_iᵀ`` (``b_i`` the
    beam direction) to the expected scatter of the points, which turns the plain TLS
    normal by up to ``12 sigma² / L²`` rad — a bias as large as the line's own std on a
    short wall seen obliquely. The expected noise scatter is therefore subtracted before
    the direction is taken (the "adjusted" errors-in-variables estimator), which makes
    the fit consistent. Returns ``rho, alpha, mean (G, 2), num, den`` where
    ``2 alpha = atan2(num, den)`` (before the flip that makes ``rho >= 0``).
    """
    n = m[:, 0]
    mean = m[:, 1:3] / n[:, None]
    centring = 1.0 - 1.0 / n
    sxx = m[:, 3] - n * mean[:, 0] ** 2 - centring * m[:, 6]
    syy = m[:, 4] - n * mean[:, 1] ** 2 - centring * m[:, 7]
    sxy = m[:, 5] - n * mean[:, 0] * mean[:, 1] - centring * m[:, 8]
    num = -2.0 * sxy
    den = syy - sxx
    alpha = 0.5 * np.arctan2(num, den)
    rho = mean[:, 0] * np.cos(alpha) + mean[:, 1] * np.sin(alpha)
    flip = rho < 0
    rho = np.where(flip, -rho, rho)
    alpha = np.where(flip, alpha + np.pi, alpha)
    return rho, alpha, mean, num, den


def _line_gradients(
    points: np.ndarray, angles: np.ndarray, first: np.ndarray, stop: np.ndarray,
    moments: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Lines of the ranges ``[first, stop)`` and, per fitted point, ``d(rho, alpha) / d r_i``.

    With ``N = -2 Sxy`` and ``D = Syy - Sxx`` (noise-corrected, the correction does not
    depend on the ranges: ``sigma`` is taken as given), ``alpha = atan2(N, D) / 2`` and
    ``rho = mean · (cos alpha, sin alpha)``; the chain rule through ``x_i = r_i cos b_i``,
    ``y_i = r_i sin b_i`` gives the gradients.

    Returns ``rho (K,), alpha (K,), index (P,), group (P,), g_rho (P,), g_alpha (P,)``:
    the fitted points' indices, their segment and their gradients.
    """
    rho, alpha, mean, num, den = _lines_from_moments(moments[stop] - moments[first])
    count = (stop - first).astype(float)
    index, group = _group_indices(first, stop)
    dx = points[index, 0] - mean[group, 0]
    dy = points[index, 1] - mean[group, 1]
    scale = 1.0 / np.maximum(num**2 + den**2, 1e-300)
    da_dx = (num[group] * dx - den[group] * dy) * scale[group]
    da_dy = -(den[group] * dx + num[group] * dy) * scale[group]
    c, s = np.cos(alpha), np.sin(alpha)
    along = -mean[:, 0] * s + mean[:, 1] * c  # d rho / d alpha at a fixed centroid
    dr_dx = c[group] / count[group] + along[group] * da_dx
    dr_dy = s[group] / count[group] + along[group] * da_dy
    cos_b, sin_b = np.cos(angles[index]), np.sin(angles[index])
    g_rho = dr_dx * cos_b + dr_dy * sin_b
    g_alpha = da_dx * cos_b + da_dy * sin_b
    return rho, alpha, index, group, g_rho, g_alpha


def polar_points(angles: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """``(N, 2)`` points ``r (cos, sin)`` of beams at ``angles`` (rad) with ``ranges`` (m)."""
    return xy(ranges * np.cos(angles), ranges * np.sin(angles))


def fit_lines(
    angles: np.ndarray,
    ranges: np.ndarray,
    sigma: np.ndarray,
    first: np.ndarray,
    stop: np.ndarray,
    moments: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bias-corrected total-least-squares lines and their covariance from the range noise.

    The covariance is the first-order propagation ``C = sum_i sigma_i² g_i g_iᵀ`` with the
    analytic gradient ``g_i = d(rho, alpha) / d r_i`` of the fit with respect to each range
    (Arras & Siegwart 1997; Pfister et al. 2003); the ranges are independent.

    Args:
        angles, ranges, sigma: ``(N,)`` beam angle (rad), range (m) and range std (m),
            laser frame.
        first, stop: ``(K,)`` half-open index ranges with at least two points each.
        moments: the cumulative moments (:func:`_moments`) if already computed.

    Returns:
        ``rho (K,)`` m (>= 0), ``alpha (K,)`` rad (not wrapped), ``cov (K, 2, 2)`` of
        ``(rho, alpha)``.
    """
    points = polar_points(angles, ranges)
    cum = _moments(points, angles, sigma) if moments is None else moments
    rho, alpha, index, group, g_rho, g_alpha = _line_gradients(points, angles, first, stop,
                                                               cum)
    g_rho = g_rho * sigma[index]
    g_alpha = g_alpha * sigma[index]
    cov = np.empty((len(first), 2, 2))
    if len(first):
        starts = np.flatnonzero(np.diff(group, prepend=-1))
        cov[:, 0, 0] = np.add.reduceat(g_rho * g_rho, starts)
        cov[:, 1, 1] = np.add.reduceat(g_alpha * g_alpha, starts)
        cov[:, 0, 1] = cov[:, 1, 0] = np.add.reduceat(g_rho * g_alpha, starts)
    return rho, alpha, cov


def line_range_jacobian(angles: np.ndarray, ranges: np.ndarray,
                        sigma: np.ndarray) -> tuple[float, float, np.ndarray]:
    """One line fitted to all given beams and its Jacobian ``d(rho, alpha) / d ranges``.

    Args:
        angles, ranges, sigma: ``(N,)`` beam angles (rad), ranges (m), range stds (m;
            they enter the noise correction of the fit and are held fixed).

    Returns:
        ``rho`` m, ``alpha`` rad and the ``(2, N)`` Jacobian that :func:`fit_lines`
        propagates.
    """
    points = polar_points(angles, ranges)
    cum = _moments(points, angles, sigma)
    rho, alpha, _, _, g_rho, g_alpha = _line_gradients(
        points, angles, np.array([0]), np.array([len(ranges)]), cum)
    return float(rho[0]), float(alpha[0]), np.vstack((g_rho, g_alpha))


# ----------------------------------------------------------------------------- merge


def merge(
    points: np.ndarray,
    sigma: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    sigmas: float,
    moments: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Merge neighbouring pieces (sharing an end point) that together are one line.

    Two neighbours merge when every point of their union lies within the split threshold
    of the union's line; of overlapping candidates the better fitting pair merges first,
    and the test is repeated until nothing merges.

    Args:
        points, sigma: ``(N, 2)`` points (m) and ``(N,)`` range stds (m).
        a, b: ``(K,)`` inclusive end indices of the pieces, as :func:`split` returns them.
        sigmas: the threshold in stds (the same as the split's).
        moments: the cumulative moments of the points (:func:`_moments`).

    Returns:
        ``(a, b)`` of the merged pieces.
    """
    while True:
        pair = np.flatnonzero(b[:-1] == a[1:])
        if not pair.size:
            return a, b
        lo, hi = a[pair], b[pair + 1]
        rho, alpha, *_ = _lines_from_moments(moments[hi + 1] - moments[lo])
        index, group = _group_indices(lo, hi + 1)
        p = points[index]
        distance = np.abs(p[:, 0] * np.cos(alpha)[group] + p[:, 1] * np.sin(alpha)[group]
                          - rho[group])
        ratio = distance / _chord_threshold(sigma[index], sigma[lo][group], sigma[hi][group],
                                            sigmas)
        worst = np.maximum.reduceat(ratio, np.cumsum(hi + 1 - lo) - (hi + 1 - lo))
        # A pair merges when it fits and fits better than the overlapping pairs beside it.
        score = np.full(len(a), np.inf)
        score[pair] = worst
        left = np.full(len(a), np.inf)
        left[1:] = score[:-1]
        right = np.full(len(a), np.inf)
        right[:-1] = score[1:]
        chosen = np.flatnonzero((score <= 1.0) & (score < left) & (score <= right))
        if not chosen.size:
            return a, b
        b = b.copy()
        b[chosen] = b[chosen + 1]
        keep = np.ones(len(a), dtype=bool)
        keep[chosen + 1] = False
        a, b = a[keep], b[keep]


# --------------------------------------------------------------- breakpoint trimming


def breakpoint_trim(
    points: np.ndarray,
    sigma: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    drop: int,
    sigmas: float,
    moments: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """How many points to leave out of each fit at the breakpoints it shares.

    Near the vertex of two walls the split cannot tell which wall a point belongs to: a
    point of one wall that lands in the other's fit pulls that line towards the vertex
    and biases the corner. So at every shared breakpoint at least ``drop`` points are
    left out of both fits (the shared point and its neighbours), and further the run of
    points next to the breakpoint that lies within ``sigmas`` range stds of the
    *neighbour's* line (fitted without them) — the points that could be the neighbour's.
    At most half of a segment is left out this way (nearly collinear neighbours, which
    make no corner, would otherwise eat each other).

    Args:
        points, sigma: ``(N, 2)`` points (m) and ``(N,)`` range stds (m).
        a, b: ``(K,)`` inclusive end indices of the pieces (neighbours share an end).
        drop: the fewest points left out at a shared breakpoint.
        sigmas: the ambiguity threshold in range stds.
        moments: the cumulative moments of the points (:func:`_moments`).

    Returns:
        ``(drop_first, drop_last)`` ``(K,)``: points left out at the start and at the end.
    """
    k = len(a)
    shared_before, shared_after = shared_ends(a, b)
    drop_first = np.where(shared_before, drop, 0)
    drop_last = np.where(shared_after, drop, 0)
    first, stop = a + drop_first, b + 1 - drop_last
    fits = stop - first >= 2
    if not np.any(shared_after[:-1] & fits[:-1] & fits[1:]):
        return drop_first, drop_last
    safe_first = np.where(fits, first, a)
    safe_stop = np.where(fits, stop, np.maximum(a + 2, b + 1))
    rho, alpha, *_ = _lines_from_moments(moments[safe_stop] - moments[safe_first])
    rho = np.where(fits, rho, np.nan)
    length = b + 1 - a
    index, group = _group_indices(a, b + 1)
    local = index - a[group]
    starts = np.cumsum(length) - length
    cos_a, sin_a = np.cos(alpha), np.sin(alpha)
    # the neighbour's line beside each point: the next segment's at the end, the
    # previous one's at the start (NaN where there is none, which is never ambiguous)
    nxt = np.minimum(group + 1, k - 1)
    prv = np.maximum(group - 1, 0)
    limit = sigmas * sigma[index]
    with np.errstate(invalid="ignore"):
        p = points[index]
        d_next = np.abs(p[:, 0] * cos_a[nxt] + p[:, 1] * sin_a[nxt] - rho[nxt])
        d_prev = np.abs(p[:, 0] * cos_a[prv] + p[:, 1] * sin_a[prv] - rho[prv])
        near_next = shared_after[group] & (d_next < limit)
        near_prev = shared_before[group] & (d_prev < limit)
    last_clear = np.maximum.reduceat(np.where(near_next, -1, local), starts)
    first_clear = np.minimum.reduceat(np.where(near_prev, length[group], local), starts)
    cap = length // 2
    drop_last = np.where(shared_after, np.maximum(drop_last,
                                                  np.minimum(length - 1 - last_clear, cap)), 0)
    drop_first = np.where(shared_before, np.maximum(drop_first, np.minimum(first_clear, cap)),
                          0)
    return drop_first, drop_last
