"""Evolution-strategy moves against sample impoverishment (Li et al. 2008, section II.D).

After a resampling many particles are copies of a few. Crossover mixes the poses of
random pairs, ``c1 = κ s1 + (1 − κ) s2 + τ`` (``κ ~ U[0, 1]``, ``τ ~ N(0, Σ)``); a child is
kept when its likelihood beats both parents', else with probability
``p(z | c) / max(p(z | s1), p(z | s2))``. Mutation adds ``σ ~ N(0, Σ)`` to one pose and
keeps it when the likelihood rises, else with probability ``p(z | c) / p(z | s)``. The
probabilities of crossover and mutation adapt to the fitness (eq. 19).

A child keeps its first parent's map and associations; the fitness is
:func:`vorslam.fastslam.gaussian.observation_log_likelihood` with that map. The particle's
map was already updated with its pre-move pose (the paper's order: landmarks, resampling,
then ES); the move is small (``Σ`` of about a centimetre) next to the map's uncertainty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vorslam.fastslam.gaussian import Matched, observation_log_likelihood
from vorslam.geometry import wrap_angle


@dataclass(frozen=True)
class EvolutionResult:
    """New poses ``(N, 3)`` and what was tried and kept."""

    poses: np.ndarray
    moved: np.ndarray  # (N,) bool: the pose of this particle changed
    crossovers_tried: int
    crossovers_kept: int
    mutations_tried: int
    mutations_kept: int


def adaptive_probability(fitness: np.ndarray, high: float, low: float, decreasing: bool,
                         population: np.ndarray | None = None) -> np.ndarray:
    """Adaptive probabilities of Li et al. 2008, eq. 19 for fitness values ``(k,)`` in (0, 1].

    The mean and maximum are those of ``population`` (default ``fitness`` itself). Below
    the mean fitness the probability is ``high``. At or above it, crossover
    (``decreasing=True``) falls linearly from ``high`` at the mean to ``low`` at the
    maximum; mutation (``decreasing=False``) rises from ``low`` at the mean to ``high`` at
    the maximum, as the paper's formula reads.
    """
    fitness = np.asarray(fitness, dtype=float)
    population = fitness if population is None else np.asarray(population, dtype=float)
    f_max, f_avg = float(population.max()), float(population.mean())
    span = f_max - f_avg
    if span <= 0.0:
        return np.full(fitness.shape, high if decreasing else low)
    ratio = np.clip((fitness - f_avg) / span, 0.0, 1.0)
    ramp = high - (high - low) * ratio if decreasing else high - (high - low) * (1.0 - ratio)
    return np.where(fitness >= f_avg, ramp, high)


def _blend(a: np.ndarray, b: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """``κ a + (1 − κ) b`` for poses ``(k, 3)``, the heading along the shorter arc."""
    diff = a - b
    diff[:, 2] = wrap_angle(diff[:, 2])
    out = b + kappa[:, None] * diff
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def evolve(poses: np.ndarray, matched: Matched, rng: np.random.Generator,
           crossover: tuple[float, float], mutation: tuple[float, float],
           sigma: np.ndarray) -> EvolutionResult:
    """One round of crossover then mutation over all particles (see the module docstring).

    Args:
        poses: ``(N, 3)`` particle poses, world frame.
        matched: every particle's associated observations and (updated) features.
        rng: the filter's random generator.
        crossover: ``(p_c1, p_c2)`` of eq. 19.
        mutation: ``(p_m1, p_m2)`` of eq. 19.
        sigma: ``(3,)`` standard deviations of ``τ`` and ``σ`` (m, m, rad).
    """
    poses = np.array(poses, dtype=float)
    n = len(poses)
    moved = np.zeros(n, dtype=bool)
    fitness = observation_log_likelihood(poses, matched)
    tried = kept = 0
    if n >= 2:
        order = rng.permutation(n)[: 2 * (n // 2)].reshape(-1, 2)
        first, second = order[:, 0], order[:, 1]
        likelihood = np.exp(fitness - fitness.max())
        pair_fit = np.maximum(likelihood[first], likelihood[second])
        probability = adaptive_probability(pair_fit, *crossover, decreasing=True,
                                           population=likelihood)
        go = rng.random(len(order)) < probability
        kappa = rng.random(len(order))
        first, second, kappa = first[go], second[go], kappa[go]
        tried = 2 * len(first)
        if len(first):
            child_a = _blend(poses[first], poses[second], kappa)
            child_b = _blend(poses[second], poses[first], kappa)
            child_a += rng.standard_normal(child_a.shape) * sigma
            child_b += rng.standard_normal(child_b.shape) * sigma
            owners = np.concatenate((first, second))
            children = np.concatenate((child_a, child_b))
            children[:, 2] = wrap_angle(children[:, 2])
            child_fit = observation_log_likelihood(children, matched.subset(owners))
            parents_best = np.maximum(fitness[first], fitness[second])
            bar = np.concatenate((parents_best, parents_best))
            accept = (child_fit > bar) | (rng.random(len(owners)) < np.exp(
                np.minimum(child_fit - bar, 0.0)))
            kept = int(accept.sum())
            poses[owners[accept]] = children[accept]
            fitness[owners[accept]] = child_fit[accept]
            moved[owners[accept]] = True
    likelihood = np.exp(fitness - fitness.max())
    probability = adaptive_probability(likelihood, *mutation, decreasing=False)
    go = np.flatnonzero(rng.random(n) < probability)
    mutated_kept = 0
    if len(go):
        candidates = poses[go] + rng.standard_normal((len(go), 3)) * sigma
        candidates[:, 2] = wrap_angle(candidates[:, 2])
        cand_fit = observation_log_likelihood(candidates, matched.subset(go))
        accept = (cand_fit > fitness[go]) | (rng.random(len(go)) < np.exp(
            np.minimum(cand_fit - fitness[go], 0.0)))
        mutated_kept = int(accept.sum())
        poses[go[accept]] = candidates[accept]
        moved[go[accept]] = True
    return EvolutionResult(poses, moved, tried, kept, int(len(go)), mutated_kept)
