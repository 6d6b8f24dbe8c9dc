"""From ordered laser beams to line segments with covariance (docs/method.md step 2).

All functions work in the **laser frame** (sensor at the origin), where a point is
``r (cos b, sin b)`` for a beam at angle ``b`` and only its range ``r`` is noisy; the
caller moves the result into the robot frame. Beams are in increasing angle order; a
piece of consecutive beams is given by inclusive end indices ``[a, b]``, a fitted range
by half-open ``[first, stop)``. Everything is vectorised over segments (cumulative
moments, ``reduceat``), so the cost is a few dozen numpy calls per scan, not per segment.

A line is ``(rho, alpha)``: the points ``p`` with ``p · (cos alpha, sin alpha) = rho`` and
``rho >= 0`` (the normal points from the sensor to the line).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A beam at grazing incidence has almost no noise across the wall; this floor on
# |cos(incidence)| keeps unmodelled effects (beam width, wall texture) from giving such
# a beam an unbounded weight in the line tests.
_ACROSS_FLOOR = 0.1
# Two lines meeting at less than this angle (rad) have no usable vertex for placing a
# breakpoint.
_MIN_MEETING_ANGLE = np.radians(10.0)


def _nonzero(mask: np.ndarray) -> np.ndarray:
    """Indices where a 1-D mask is true (``flatnonzero`` without its ``ravel``)."""
    return mask.nonzero()[0]


def xy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``(N, 2)`` array of the columns ``x``, ``y`` (cheaper than ``column_stack``)."""
    out = np.empty((len(x), 2))
    out[:, 0] = x
    out[:, 1] = y
    return out


@dataclass(frozen=True, eq=False)
class Beams:
    """The usable beams of one scan with what every step reuses (laser frame).

    Attributes:
        angles, ranges, sigma: ``(N,)`` beam angle (rad, increasing), range (m) and range
            std (m).
        x, y: ``(N,)`` the points, m; ``c``, ``s``: ``(N,)`` cos and sin of the beam angle.
        moments: ``(N + 1, 9)`` cumulative ``1, x, y, xx, yy, xy`` and range-noise scatter
            ``sigma² cc, sigma² ss, sigma² cs``, starting at zero: the moments of any
            piece are a difference of two rows.
    """

    angles: np.ndarray
    ranges: np.ndarray
    sigma: np.ndarray
    x: np.ndarray
    y: np.ndarray
    c: np.ndarray
    s: np.ndarray
    moments: np.ndarray

    @classmethod
    def from_polar(cls, angles: np.ndarray, ranges: np.ndarray, sigma: np.ndarray) -> Beams:
        """Beams at ``angles (N,)`` rad with ``ranges (N,)`` m and range stds ``sigma (N,)`` m."""
        c, s = np.cos(angles), np.sin(angles)
        x, y = ranges * c, ranges * s
        var = sigma * sigma
        terms = np.empty((len(x) + 1, 9))
        terms[0] = 0.0
        for column, values in enumerate((1.0, x, y, x * x, y * y, x * y, var * c * c,
                                         var * s * s, var * c * s)):
            terms[1:, column] = values
        np.cumsum(terms, axis=0, out=terms)
        return cls(angles=angles, ranges=ranges, sigma=sigma, x=x, y=y, c=c, s=s,
                   moments=terms)

    def __len__(self) -> int:
        return len(self.x)

    @property
    def points(self) -> np.ndarray:
        """``(N, 2)`` the points, m."""
        return xy(self.x, self.y)


# ---------------------------------------------------------------------------- clusters


def breakpoint_clusters(
    beams: Beams,
    index: np.ndarray,
    incidence: float,
    noise_sigmas: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Split the beams into clusters at missing beams and at range jumps.

    The adaptive breakpoint detector of Borges & Aldon (2004): neighbours ``n-1, n`` stay
    in one cluster when ``|p_n - p_{n-1}| <= r sin(dphi) / sin(incidence - dphi) + k sigma``,
    the distance of two beams on a wall seen at the shallowest accepted incidence, plus
    the range noise. ``r`` is the nearer of the two ranges, so the result does not depend
    on the direction of the scan.

    Args:
        beams: the usable beams.
        index: ``(N,)`` each beam's index in its scan (a jump = a missing beam).
        incidence: the shallowest incidence (rad) of a wall kept in one cluster.
        noise_sigmas: the range-noise allowance ``k``, in range stds.

    Returns:
        ``(first, stop)``: ``(C,)`` int arrays, cluster ``c`` is beams ``[first[c], stop[c])``.
    """
    n = len(beams)
    if n == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    dphi = np.diff(beams.angles)
    near = np.minimum(beams.ranges[1:], beams.ranges[:-1])
    step = np.hypot(np.diff(beams.x), np.diff(beams.y))
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = near * np.sin(dphi) / np.sin(incidence - dphi)
    threshold = reach + noise_sigmas * np.maximum(beams.sigma[1:], beams.sigma[:-1])
    joined = (np.diff(index) == 1) & (dphi < incidence) & (step <= threshold)
    cuts = _nonzero(~joined) + 1
    first = np.concatenate(([0], cuts)).astype(np.intp)
    stop = np.concatenate((cuts, [n])).astype(np.intp)
    return first, stop


# ------------------------------------------------------------------- grouped helpers


def shared_ends(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For pieces with inclusive ends ``a, b`` ``(K,)``: whether each shares its first
    beam with the previous piece, and its last beam with the next one."""
    before = np.zeros(len(a), dtype=bool)
    after = np.zeros(len(a), dtype=bool)
    joint = a[1:] == b[:-1]
    before[1:] = joint
    after[:-1] = joint
    return before, after


def _group_indices(first: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray]:
    """The concatenated ``arange(first[g], stop[g])`` (non-empty groups), the group of each
    entry, and where each group starts in it."""
    counts = stop - first
    starts = np.cumsum(counts) - counts
    group = np.repeat(np.arange(len(first)), counts)
    index = np.arange(group.size) + (first - starts)[group]
    return index, group, starts


def _group_argmax(values: np.ndarray, group: np.ndarray, starts: np.ndarray) -> tuple[
        np.ndarray, np.ndarray]:
    """Per group: the maximum of ``values`` and the position (into ``values``) of its first
    occurrence; ``group`` is sorted, its groups non-empty and starting at ``starts``."""
    maxima = np.maximum.reduceat(values, starts)
    hits = _nonzero(values == maxima[group])
    first_hit = np.searchsorted(group[hits], np.arange(len(starts)))
    return maxima, hits[first_hit]


# ------------------------------------------------------------------ total least squares


def _lines_from_moments(m: np.ndarray) -> tuple[np.ndarray, ...]:
    """Bias-corrected total-least-squares lines of beam groups from summed moments ``(G, 9)``.

    Range noise along the beam is anisotropic: it adds ``sum sigma_i² b_i b_iᵀ`` (``b_i`` the
    beam direction) to the expected scatter of the points, which turns the plain TLS
    normal by up to ``12 sigma² / L²`` rad — a bias as large as the line's own std on a
    short wall seen obliquely. The expected noise scatter is therefore subtracted before
    the direction is taken (the "adjusted" errors-in-variables estimator), which makes
    the fit consistent. Returns ``rho, alpha, mean_x, mean_y, num, den`` where
    ``2 alpha = atan2(num, den)`` (before the flip that makes ``rho >= 0``).
    """
    n, sx, sy, sxx, syy, sxy, nxx, nyy, nxy = m.T
    mean_x, mean_y = sx / n, sy / n
    centring = 1.0 - 1.0 / n
    num = -2.0 * (sxy - n * mean_x * mean_y - centring * nxy)
    den = (syy - n * mean_y * mean_y - centring * nyy) - (sxx - n * mean_x * mean_x
                                                          - centring * nxx)
    alpha = 0.5 * np.arctan2(num, den)
    signed = mean_x * np.cos(alpha) + mean_y * np.sin(alpha)
    rho = np.abs(signed)
    alpha += np.pi * (signed < 0)
    return rho, alpha, mean_x, mean_y, num, den


def _line_gradients(beams: Beams, first: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray,
                                                                                 ...]:
    """Lines of the ranges ``[first, stop)`` and, per fitted beam, ``d(rho, alpha) / d r_i``.

    With ``N = -2 Sxy`` and ``D = Syy - Sxx`` (noise-corrected; the correction does not
    depend on the ranges: ``sigma`` is taken as given), ``alpha = atan2(N, D) / 2`` and
    ``rho = mean · (cos alpha, sin alpha)``; the chain rule through ``x_i = r_i cos b_i``,
    ``y_i = r_i sin b_i`` gives the gradients.

    Returns ``rho (K,), alpha (K,), index (P,), starts (K,), g_rho (P,), g_alpha (P,)``:
    the fitted beams, where each segment's start in them, and their gradients.
    """
    m = beams.moments
    rho, alpha, mean_x, mean_y, num, den = _lines_from_moments(m[stop] - m[first])
    index, group, starts = _group_indices(first, stop)
    count = (stop - first).astype(float)
    dx = beams.x[index] - mean_x[group]
    dy = beams.y[index] - mean_y[group]
    scale = 1.0 / np.maximum(num * num + den * den, 1e-300)
    num_s, den_s = (num * scale)[group], (den * scale)[group]
    da_dx = num_s * dx - den_s * dy
    da_dy = -(den_s * dx + num_s * dy)
    c, s = np.cos(alpha), np.sin(alpha)
    along = (-mean_x * s + mean_y * c)[group]  # d rho / d alpha at a fixed centroid
    c_n, s_n = (c / count)[group], (s / count)[group]
    cos_b, sin_b = beams.c[index], beams.s[index]
    g_alpha = da_dx * cos_b + da_dy * sin_b
    g_rho = c_n * cos_b + s_n * sin_b + along * g_alpha
    return rho, alpha, index, starts, g_rho, g_alpha


def fit_lines(
    beams: Beams,
    first: np.ndarray,
    stop: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bias-corrected total-least-squares lines and their covariance from the range noise.

    The covariance is the first-order propagation ``C = sum_i sigma_i² g_i g_iᵀ`` with the
    analytic gradient ``g_i = d(rho, alpha) / d r_i`` of the fit with respect to each range
    (Arras & Siegwart 1997; Pfister et al. 2003); the ranges are independent.

    Args:
        beams: the beams (laser frame).
        first, stop: ``(K,)`` half-open index ranges with at least two beams each.

    Returns:
        ``rho (K,)`` m (>= 0), ``alpha (K,)`` rad (not wrapped), ``cov (K, 2, 2)`` of
        ``(rho, alpha)``.
    """
    cov = np.empty((len(first), 2, 2))
    if not len(first):
        return np.zeros(0), np.zeros(0), cov
    rho, alpha, index, starts, g_rho, g_alpha = _line_gradients(beams, first, stop)
    sigma = beams.sigma[index]
    g_rho *= sigma
    g_alpha *= sigma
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
    beams = Beams.from_polar(np.asarray(angles, float), np.asarray(ranges, float),
                             np.asarray(sigma, float))
    rho, alpha, _, _, g_rho, g_alpha = _line_gradients(beams, np.array([0]),
                                                       np.array([len(beams)]))
    return float(rho[0]), float(alpha[0]), np.vstack((g_rho, g_alpha))


# ----------------------------------------------------------------------- line test


def chi2_quantile(dof: np.ndarray, z: float) -> np.ndarray:
    """The chi-square quantile of ``dof`` degrees of freedom at the normal quantile ``z``
    (Wilson & Hilferty 1931, vectorised; at probability 0.999 within 2 % of the exact
    value from 3 dof on and within 3.1 % below — close enough for a line test)."""
    dof = np.maximum(np.asarray(dof, dtype=float), 1.0)
    h = 2.0 / (9.0 * dof)
    return dof * (1.0 - h + z * np.sqrt(h)) ** 3


def line_misfit(beams: Beams, lo: np.ndarray, hi: np.ndarray, sigmas: float,
                z: float) -> np.ndarray:
    """How badly the beams ``[lo, hi]`` (inclusive, ``(G,)``) fit one line: at most 1 for
    a straight wall, 0 for fewer than three beams.

    The line is the beams' own (bias-corrected TLS) fit. Two tests against the noise
    model, both must pass: no point farther from the line than ``sigmas`` of its range
    std, and the sum of squared residuals, each in units of the point's noise across the
    line (``sigma_i |cos(beam_i - alpha)|``), inside the chi-square quantile of ``n - 2``
    dof at the normal quantile ``z``. The score is the larger of the two ratios.
    """
    count = hi + 1 - lo
    score = np.zeros(len(lo))
    testable = count >= 3
    if not testable.any():
        return score
    lo, hi, count = lo[testable], hi[testable], count[testable]
    m = beams.moments
    rho, alpha, *_ = _lines_from_moments(m[hi + 1] - m[lo])
    index, group, starts = _group_indices(lo, hi + 1)
    cos_a, sin_a = np.cos(alpha)[group], np.sin(alpha)[group]
    residual = np.abs(beams.x[index] * cos_a + beams.y[index] * sin_a - rho[group])
    sigma = beams.sigma[index]
    worst = np.maximum.reduceat(residual / sigma, starts) / sigmas
    across = np.abs(beams.c[index] * cos_a + beams.s[index] * sin_a)
    normalised = residual / (sigma * np.maximum(across, _ACROSS_FLOOR))
    chi2 = np.add.reduceat(normalised * normalised, starts)
    score[testable] = np.maximum(worst, chi2 / chi2_quantile(count - 2, z))
    return score


# ----------------------------------------------------------------------------- split


def split(
    beams: Beams,
    first: np.ndarray,
    stop: np.ndarray,
    sigmas: float,
    z: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Iterative end-point fit: split every cluster until each piece is a line.

    A piece ``[a, b]`` (inclusive) is split at its point farthest from the chord ``p_a p_b``
    (in stds of the point's and the chord's noise) while that point is more than
    ``sigmas`` stds off the chord or the piece fails the line test of
    :func:`line_misfit`; the two halves share the split point. All pieces of one depth
    are split at once.

    Args:
        beams: the beams (laser frame).
        first, stop: ``(C,)`` the clusters as half-open index ranges.
        sigmas: the distance threshold in stds; ``z``: the normal quantile of the
            chi-square test.

    Returns:
        ``(a, b)``: ``(K,)`` inclusive end indices of the pieces, in beam order;
        neighbouring pieces of one cluster share an end index.
    """
    x, y, var = beams.x, beams.y, beams.sigma ** 2
    done_a: list[np.ndarray] = []
    done_b: list[np.ndarray] = []
    a = np.asarray(first, dtype=np.intp)
    b = np.asarray(stop, dtype=np.intp) - 1
    is_first = np.zeros(len(beams), dtype=bool)
    is_last = np.zeros(len(beams), dtype=bool)
    is_first[a] = True
    is_last[b] = True
    # Pieces that pass the distance test wait here for the (costlier) line test, which is
    # run on all of them at once when no piece is left to split by distance.
    held: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    while a.size or held:
        if not a.size:
            ha, hb, hk = (np.concatenate(parts) for parts in zip(*held, strict=True))
            held = []
            # a split point may belong to either wall, so the line test leaves it out
            bad = line_misfit(beams, ha + ~is_first[ha], hb - ~is_last[hb], sigmas, z) > 1.0
            done_a.append(ha[~bad])
            done_b.append(hb[~bad])
            a = np.concatenate((ha[bad], hk[bad]))
            b = np.concatenate((hk[bad], hb[bad]))
            continue
        has_inside = b - a >= 2
        if not has_inside.all():
            done_a.append(a[~has_inside])
            done_b.append(b[~has_inside])
            a, b = a[has_inside], b[has_inside]
            if not a.size:
                continue
        index, group, starts = _group_indices(a + 1, b)
        xa, ya = x[a], y[a]
        dx, dy = x[b] - xa, y[b] - ya
        # squared distance to the chord over the squared threshold: k² (var_i + mean var)
        cross = (x[index] * dy[group] - y[index] * dx[group]
                 - (xa * dy - ya * dx)[group])
        ratio = cross * cross / ((dx * dx + dy * dy + 1e-24)[group] * (
            var[index] + (0.5 * (var[a] + var[b]))[group]))
        worst, at = _group_argmax(ratio, group, starts)
        k = index[at]
        cut = worst > sigmas * sigmas
        # (all points exactly on the chord: nowhere to split, and the piece is a line)
        on_chord = worst <= 0.0
        done_a.append(a[on_chord])
        done_b.append(b[on_chord])
        wait = ~cut & ~on_chord
        if wait.any():
            held.append((a[wait], b[wait], k[wait]))
        a, b = np.concatenate((a[cut], k[cut])), np.concatenate((k[cut], b[cut]))
    a = np.concatenate(done_a) if done_a else np.zeros(0, dtype=np.intp)
    b = np.concatenate(done_b) if done_b else np.zeros(0, dtype=np.intp)
    order = np.lexsort((b, a))
    return a[order], b[order]


# ----------------------------------------------------------------------------- merge


def _may_merge(beams: Beams, a: np.ndarray, b: np.ndarray, pair: np.ndarray, lo: np.ndarray,
               hi: np.ndarray, sigmas: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidate pairs whose two pieces could be one line, by a cheap test first.

    From the moments alone: the direction std of a piece is at most ``sigma_rms / sqrt(S)``
    (``S`` the scatter along it), since the noise across a line is at most the range
    noise. Pieces whose directions differ by more than ``2 sigmas`` of that cannot pass
    the full test, which then runs only on the rest (the few pairs a split cut too
    finely).
    """
    m = beams.moments
    parts = np.concatenate((m[b[pair] + 1] - m[a[pair]], m[b[pair + 1] + 1] - m[a[pair + 1]]))
    _, alpha, mean_x, mean_y, num, den = _lines_from_moments(parts)
    n = parts[:, 0]
    total = parts[:, 3] + parts[:, 4] - n * (mean_x * mean_x + mean_y * mean_y)
    along = 0.5 * (total + np.hypot(num, den))  # the larger eigenvalue of the scatter
    var_alpha = (parts[:, 6] + parts[:, 7]) / n / np.maximum(along, 1e-300)
    half = len(pair)
    turn = np.abs(np.angle(np.exp(2j * (alpha[:half] - alpha[half:])))) / 2  # mod pi
    ok = turn <= 2.0 * sigmas * np.sqrt(var_alpha[:half] + var_alpha[half:])
    return pair[ok], lo[ok], hi[ok]


def merge(beams: Beams, a: np.ndarray, b: np.ndarray, sigmas: float,
          z: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge neighbouring pieces (sharing an end point) that together are one line.

    Two neighbours merge when their union passes the line test of :func:`line_misfit`
    (the split's; the union's outer ends, where shared with further pieces, are left out
    of the test as in the split); of overlapping candidates the better fitting pair
    merges first, and the test is repeated until nothing merges.

    Args:
        beams: the beams (laser frame).
        a, b: ``(K,)`` inclusive end indices of the pieces, as :func:`split` returns them.
        sigmas, z: the thresholds of the line test (the split's).

    Returns:
        ``(a, b)`` of the merged pieces.
    """
    # score[j] is the misfit of the union of pieces j and j + 1 (inf: they cannot merge,
    # NaN: not tested yet); a merge leaves the scores of untouched pairs as they are.
    score = np.full(max(len(a) - 1, 0), np.nan)
    while len(score):
        shared_before, shared_after = shared_ends(a, b)
        pending = _nonzero(np.isnan(score))
        if pending.size:
            score[pending] = np.inf
            pair = pending[shared_after[pending]]
            lo = a[pair] + shared_before[pair]
            hi = b[pair + 1] - shared_after[pair + 1]
            pair, lo, hi = _may_merge(beams, a, b, pair, lo, hi, sigmas)
            if pair.size:
                score[pair] = line_misfit(beams, lo, hi, sigmas, z)
        # a pair merges when it fits and fits better than the overlapping pairs beside it
        left = np.concatenate(([np.inf], score[:-1]))
        right = np.concatenate((score[1:], [np.inf]))
        chosen = _nonzero((score <= 1.0) & (score < left) & (score <= right))
        if not chosen.size:
            break
        b = b.copy()
        b[chosen] = b[chosen + 1]
        removed = np.zeros(len(a), dtype=bool)
        removed[chosen + 1] = True
        touched = removed.copy()
        touched[chosen] = True
        new_index = np.arange(len(a)) - np.cumsum(removed)
        a, b = a[~removed], b[~removed]
        kept_pairs = _nonzero(~touched[:-1] & ~touched[1:])
        carried = score[kept_pairs]
        score = np.full(len(a) - 1, np.nan)
        score[new_index[kept_pairs]] = carried
    return a, b


# -------------------------------------------------------------- breakpoint refinement


def dissolve_short(a: np.ndarray, b: np.ndarray, min_beams: int) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Remove pieces of fewer than ``min_beams`` beams that sit between two neighbours.

    The split often cuts the few beams at a vertex into a piece of their own (two cuts a
    beam apart); such a piece is too short to be a wall and would keep its neighbours
    from meeting in a corner. The neighbours are joined in the middle of it instead
    (:func:`refine_breakpoints` then moves the joint to their vertex).

    Args:
        a, b: ``(K,)`` inclusive end indices of the pieces (neighbours share an end).
        min_beams: the fewest beams of a piece that stays.

    Returns:
        ``(a, b)`` without the dissolved pieces.
    """
    shared_before, shared_after = shared_ends(a, b)
    short = (b + 1 - a < min_beams) & shared_before & shared_after
    if not short.any():
        return a, b
    a, b = a.copy(), b.copy()
    k = 0
    while k < len(a):
        if not short[k]:
            k += 1
            continue
        run_end = k
        while run_end + 1 < len(a) and short[run_end + 1]:
            run_end += 1
        joint = (a[k] + b[run_end]) // 2
        b[k - 1] = joint  # pieces k - 1 and run_end + 1 exist: the run is shared on both sides
        a[run_end + 1] = joint
        k = run_end + 1
    return a[~short], b[~short]



def refine_breakpoints(
    beams: Beams,
    a: np.ndarray,
    b: np.ndarray,
    drop: int,
    sigmas: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place each shared breakpoint at the vertex and leave its ambiguous beams out.

    The split puts a breakpoint at the point farthest from a chord, which depends on that
    point's noise, and any rule that drops points by their own noisy positions selects
    on the noise and biases the fits. So both are decided from the lines alone:

    1. the two neighbours are fitted without the ``drop`` beams around their shared
       beam; where their lines meet (at more than 10°), the breakpoint moves to the beam
       pointing closest to the vertex — beam angles are exact;
    2. a beam is ambiguous when the point where it meets its own line lies within
       ``sigmas`` stds (of its noise across the other line) of the neighbour's line; the
       ambiguous beams next to the breakpoint, and at least ``drop``, are left out of the
       fit. At most half of a segment is left out.

    Args:
        beams: the beams (laser frame).
        a, b: ``(K,)`` inclusive end indices of the pieces (neighbours share an end).
        drop: the fewest beams left out at a shared breakpoint (the shared one + more).
        sigmas: the ambiguity threshold in stds.

    Returns:
        ``(a, b, drop_first, drop_last)``: the pieces with moved breakpoints, and how
        many beams to leave out of each fit at its start and at its end.
    """
    k = len(a)
    shared_before, shared_after = shared_ends(a, b)
    drop_first = np.where(shared_before, drop, 0)
    drop_last = np.where(shared_after, drop, 0)
    first, stop = a + drop_first, b + 1 - drop_last
    fits = stop - first >= 3
    joint = _nonzero(shared_after[:-1] & fits[:-1] & fits[1:])
    if not joint.size:
        return a, b, drop_first, drop_last
    m = beams.moments
    safe_first = np.where(fits, first, a)
    safe_stop = np.where(fits, stop, np.minimum(a + 3, b + 1))
    rho, alpha, *_ = _lines_from_moments(m[safe_stop] - m[safe_first])
    cos_a, sin_a = np.cos(alpha), np.sin(alpha)

    # 1. the breakpoint at the beam nearest to the vertex of the two lines
    i, j = joint, joint + 1
    det = cos_a[i] * sin_a[j] - sin_a[i] * cos_a[j]
    meets = np.abs(det) > np.sin(_MIN_MEETING_ANGLE)
    with np.errstate(divide="ignore", invalid="ignore"):
        vx = (sin_a[j] * rho[i] - sin_a[i] * rho[j]) / det
        vy = (cos_a[i] * rho[j] - cos_a[j] * rho[i]) / det
    angles = beams.angles
    old = b[i]
    # the bearing of the vertex, unwrapped next to the old breakpoint's beam
    bearing = angles[old] + np.angle(np.exp(1j * (np.arctan2(vy, vx) - angles[old])))
    new = np.clip(np.searchsorted(angles, bearing), 1, len(angles) - 1)
    new -= np.abs(angles[new - 1] - bearing) <= np.abs(angles[new] - bearing)
    # it stays strictly inside both pieces, each keeping at least half of its beams
    low = np.maximum(a[i] + 1, old - (old - a[i]) // 2)
    high = np.minimum(b[j] - 1, old + (b[j] - old) // 2)
    moved = np.where(meets & (new >= low) & (new <= high), new, old)
    a, b = a.copy(), b.copy()
    b[i] = moved
    a[j] = moved

    # 2. the ambiguous beams beside each breakpoint, from the lines
    length = b + 1 - a
    index, group, starts = _group_indices(a, b + 1)
    local = index - a[group]
    has_next = np.zeros(k, dtype=bool)
    has_prev = np.zeros(k, dtype=bool)
    has_next[i] = meets
    has_prev[j] = meets
    nxt = np.minimum(group + 1, k - 1)
    prv = np.maximum(group - 1, 0)
    cos_b, sin_b = beams.c[index], beams.s[index]
    limit = sigmas * beams.sigma[index]
    with np.errstate(divide="ignore", invalid="ignore"):
        # where the beam meets its own segment's line (noise-free along the beam)
        reach = rho[group] / (cos_b * cos_a[group] + sin_b * sin_a[group])
        qx, qy = reach * cos_b, reach * sin_b
        across_next = np.maximum(np.abs(cos_b * cos_a[nxt] + sin_b * sin_a[nxt]),
                                 _ACROSS_FLOOR)
        across_prev = np.maximum(np.abs(cos_b * cos_a[prv] + sin_b * sin_a[prv]),
                                 _ACROSS_FLOOR)
        near_next = has_next[group] & (reach > 0) & (
            np.abs(qx * cos_a[nxt] + qy * sin_a[nxt] - rho[nxt]) < limit * across_next)
        near_prev = has_prev[group] & (reach > 0) & (
            np.abs(qx * cos_a[prv] + qy * sin_a[prv] - rho[prv]) < limit * across_prev)
    nearest_next = np.minimum.reduceat(np.where(near_next, local, length[group]), starts)
    farthest_prev = np.maximum.reduceat(np.where(near_prev, local, -1), starts)
    cap = length // 2
    drop_last = np.where(shared_after,
                         np.maximum(drop, np.minimum(length - nearest_next, cap)), 0)
    drop_first = np.where(shared_before,
                          np.maximum(drop, np.minimum(farthest_prev + 1, cap)), 0)
    return a, b, drop_first, drop_last
