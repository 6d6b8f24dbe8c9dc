"""Importance weights in the log domain, the effective sample size and low-variance
resampling (Li et al. 2008, section II.C: resample only when ``N_eff < 0.6 N``)."""

from __future__ import annotations

import numpy as np


def normalise_log_weights(log_weights: np.ndarray) -> np.ndarray:
    """Log weights ``(N,)`` shifted so that ``sum(exp(w)) = 1`` (log-sum-exp, stable for
    any finite input and for ``-inf`` entries as long as one entry is finite).

    Raises ``ValueError`` when no weight is finite (NaN, or every particle impossible):
    the filter has lost track and a silent reset would hide it.
    """
    w = np.asarray(log_weights, dtype=float)
    if w.size == 0:
        raise ValueError("normalise_log_weights: no particle")
    if np.isnan(w).any() or np.isposinf(w).any():
        raise ValueError("normalise_log_weights: NaN or +inf log weight")
    peak = w.max()
    if not np.isfinite(peak):
        raise ValueError("normalise_log_weights: every particle has zero weight")
    shifted = w - peak
    return shifted - np.log(np.exp(shifted).sum())


def effective_sample_size(log_weights: np.ndarray) -> float:
    """``N_eff = 1 / sum(w_i²)`` of normalised weights given as logs ``(N,)``; in [1, N]."""
    w = np.exp(normalise_log_weights(log_weights))
    return float(1.0 / np.sum(w * w))


def needs_resampling(log_weights: np.ndarray, threshold: float) -> bool:
    """True when ``N_eff < threshold · N`` (Li et al. 2008: threshold 0.6)."""
    n = len(log_weights)
    return effective_sample_size(log_weights) < threshold * n


def systematic_resample(log_weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Low-variance (systematic) resampling: ``(N,)`` indices of the surviving particles,
    ascending.

    One uniform offset ``u ~ U[0, 1/N)`` and the comb ``u + k/N``: particle i is copied
    ``floor(N w_i)`` or ``ceil(N w_i)`` times, so a particle of weight at least ``1/N``
    (the heaviest always is) survives.
    """
    w = np.exp(normalise_log_weights(log_weights))
    n = len(w)
    cumulative = np.cumsum(w)
    cumulative[-1] = 1.0  # rounding must not push the last comb tooth past the end
    comb = (rng.random() + np.arange(n)) / n
    return np.searchsorted(cumulative, comb, side="right").astype(int)
