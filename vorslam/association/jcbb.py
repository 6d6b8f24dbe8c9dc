"""Joint compatibility: the joint NIS of a set of pairings, and the joint compatibility
branch and bound search (JCBB, Neira & Tardós 2001) over the individually compatible pairs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vorslam.association.config import AssociationConfig
from vorslam.association.gating import Gating, Observations
from vorslam.ekf import EKF
from vorslam.geometry import relative, relative_jacobians, wrap_angle


class JointCompatibility:
    """Joint NIS of pairings ``(observation j, feature slot s)`` under the current EKF.

    The joint innovation of a set of pairs has covariance ``S_H = H_H P H_Hᵀ + R_H``, whose
    off-diagonal blocks (the correlations through the robot pose and the map) are what
    makes the test joint. Blocks are computed on demand and cached.
    """

    def __init__(self, ekf: EKF, observations: Observations) -> None:
        self._ekf = ekf
        self._obs = observations
        self._robot = ekf.robot
        self._jac: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._block: dict[tuple[int, int, int, int], np.ndarray] = {}

    def _feature(self, slot: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cached = self._jac.get(slot)
        if cached is None:
            start = 3 + 3 * slot
            feature = self._ekf.x[start : start + 3]
            h_r, h_f = relative_jacobians(self._robot, feature)
            cached = (relative(self._robot, feature), h_r, h_f)
            self._jac[slot] = cached
        return cached

    def innovation(self, j: int, slot: int) -> np.ndarray:
        """Innovation ``(3,)`` of observation j against the feature in ``slot``."""
        z_hat = self._feature(slot)[0]
        nu = self._obs.z[j] - z_hat
        nu[2] = wrap_angle(nu[2])
        return nu

    def _cov_block(self, a: tuple[int, int], b: tuple[int, int]) -> np.ndarray:
        key = (a[0], a[1], b[0], b[1])
        cached = self._block.get(key)
        if cached is not None:
            return cached
        P = self._ekf.P
        _, hr_a, hf_a = self._feature(a[1])
        _, hr_b, hf_b = self._feature(b[1])
        sa, sb = 3 + 3 * a[1], 3 + 3 * b[1]
        block = (hr_a @ P[0:3, 0:3] @ hr_b.T + hr_a @ P[0:3, sb : sb + 3] @ hf_b.T
                 + hf_a @ P[sa : sa + 3, 0:3] @ hr_b.T
                 + hf_a @ P[sa : sa + 3, sb : sb + 3] @ hf_b.T)
        if a[0] == b[0]:
            block = block + self._obs.cov[a[0]]
        self._block[key] = block
        self._block[(b[0], b[1], a[0], a[1])] = block.T
        return block

    def nis(self, pairs: list[tuple[int, int]]) -> float:
        """Joint NIS ``νᵀ S⁻¹ ν`` of the pairs (3 degrees of freedom per pair)."""
        k = len(pairs)
        if k == 0:
            return 0.0
        nu = np.concatenate([self.innovation(j, s) for j, s in pairs])
        s = np.empty((3 * k, 3 * k))
        for p, a in enumerate(pairs):
            for q in range(p, k):
                block = self._cov_block(a, pairs[q])
                s[3 * p : 3 * p + 3, 3 * q : 3 * q + 3] = block
                s[3 * q : 3 * q + 3, 3 * p : 3 * p + 3] = block.T
        try:
            return float(nu @ np.linalg.solve(s, nu))
        except np.linalg.LinAlgError:
            return float("inf")


@dataclass(frozen=True)
class JCBBResult:
    """The best joint hypothesis: ``assigned (m,)`` feature slots or -1, its joint NIS,
    the number of nodes expanded and whether the node limit stopped the search."""

    assigned: np.ndarray
    nis: float
    nodes: int
    truncated: bool


def jcbb(
    ekf: EKF,
    observations: Observations,
    gating: Gating,
    config: AssociationConfig,
    cost: dict[tuple[int, int], float] | None = None,
    cost_margin: float = 0.0,
) -> JCBBResult:
    """The largest jointly compatible set of pairings (ties: smallest total ``cost``, then
    smallest joint NIS).

    ``cost`` maps a pair ``(observation j, feature slot)`` to a non-negative score, smaller
    better (VorSLAM: its shape scores); a pair without one costs 0. Two hypotheses of one
    size whose total costs differ by no more than ``cost_margin`` count as equally good
    shapes: the smaller joint NIS wins (each candidate is compared with the best so far).
    Observations are
    explored in order of increasing number of candidates, which prunes earlier; a branch
    is cut when even pairing every remaining observation could not beat the best
    hypothesis found. Each feature pairs with at most one observation.
    """
    costs = cost or {}
    m = len(observations)
    joint = JointCompatibility(ekf, observations)
    order = sorted(range(m), key=lambda j: len(gating.candidates[j]))
    order = [j for j in order if len(gating.candidates[j])]
    gates = [0.0] + [config.joint_gate(3 * k) for k in range(1, len(order) + 1)]
    best_pairs: list[tuple[int, int]] = []
    best_key = (float("inf"), float("inf"))  # (total cost, joint NIS) of the best
    nodes = 0
    truncated = False

    def search(level: int, pairs: list[tuple[int, int]], used: set[int], nis: float,
               total: float) -> None:
        nonlocal best_pairs, best_key, nodes, truncated
        if nodes >= config.jcbb_max_nodes:
            truncated = True
            return
        nodes += 1
        if level == len(order):
            if len(pairs) > len(best_pairs) or (len(pairs) == len(best_pairs)
                                                and _better(total, nis, best_key)):
                best_pairs, best_key = list(pairs), (total, nis)
            return
        j = order[level]
        for slot in gating.candidates[j]:
            slot = int(slot)
            if slot in used:
                continue
            trial = pairs + [(j, slot)]
            trial_nis = joint.nis(trial)
            if trial_nis < gates[len(trial)]:
                search(level + 1, trial, used | {slot}, trial_nis,
                       total + costs.get((j, slot), 0.0))
        # Leaving j unpaired only helps if the rest could still match the best (ties are
        # explored: they may have a smaller cost or joint NIS).
        if len(pairs) + (len(order) - level - 1) >= len(best_pairs):
            search(level + 1, pairs, used, nis, total)

    def _better(total: float, nis: float, best: tuple[float, float]) -> bool:
        if abs(total - best[0]) > cost_margin:
            return total < best[0]
        return nis < best[1]

    search(0, [], set(), 0.0, 0.0)
    best_nis = best_key[1]
    assigned = -np.ones(m, dtype=int)
    for j, slot in best_pairs:
        assigned[j] = slot
    return JCBBResult(assigned, best_nis if best_pairs else 0.0, nodes, truncated)
