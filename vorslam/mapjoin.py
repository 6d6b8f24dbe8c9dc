"""Local maps and map joining (Tardós et al. 2002; Neira's "scaling problem" lecture).

A local map is an :class:`vorslam.ekf.EKF` started at the robot's pose with zero
covariance: its base frame ``B`` is that pose, its state ``[x_r; f_1 .. f_m]`` is in ``B``
and it shares no information with any other map. The global map (any map whose robot
estimate is the pose where the next local map starts) has its robot at ``B``'s pose in
the world, with the covariance and correlations the global filter gives it.

:func:`join` stacks the two, moves the local map into the global frame through that robot
pose (``b ⊕ x``; ``b`` then correlates the joined features with the old ones), pairs the
features seen in both with the joint-compatibility test, imposes each pairing as an EKF
update with the measurement ``f_global − f_local = 0`` and removes the local copies. The
cost is O(d² (k + 1)) for the d-dimensional joined state and k pairings, paid once per
local map instead of O(n²) at every step.

:class:`MapJoiner` keeps the closed maps of a run and joins them sequentially or in
divide-and-conquer order (maps built from equally many local maps are joined pairwise,
like a binary counter). Nothing here reads files or prints.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular

from vorslam.association.jcbb import branch_and_bound
from vorslam.chi2 import chi2_ppf
from vorslam.ekf import EKF, subtract_outer
from vorslam.geometry import compose, compose_jacobians, compose_with_covariance, wrap_angle

# Variance (m², rad²) of the identity measurement f_global − f_local = 0: exact to the
# micrometre, yet S = H P Hᵀ + ε I stays positive definite when two copies of a feature
# are already almost perfectly correlated.
IDENTITY_VARIANCE = 1e-12

Compatible = Callable[[int, int], bool]
"""``compatible(global_id, local_id)``: whether two features' descriptors (kind, opening
angle) allow them to be one corner."""


@dataclass(frozen=True)
class JoinConfig:
    """The joint-compatibility test of a join.

    ``gate_probability``: chi-square probability of the individual (3 dof) and joint
    (3k dof) gates; ``max_distance`` (m): pairs farther apart than this in the stacked
    estimate are never paired, however uncertain (inf: only the gate decides);
    ``max_nodes``: JCBB's node limit.
    """

    gate_probability: float = 0.99
    max_distance: float = float("inf")
    max_nodes: int = 20000


@dataclass(frozen=True)
class JoinResult:
    """A joined map and what became of the local map's features.

    ``ids`` maps every local feature id to its id in ``map`` (a paired feature to the
    global feature that survives, the others to themselves or a fresh id when theirs was
    taken); ``pairs`` lists the ``(local id, global id)`` identities imposed; ``nis`` is
    their joint NIS; ``truncated`` says whether JCBB's node limit stopped the search.
    """

    map: EKF
    ids: dict[int, int]
    pairs: list[tuple[int, int]]
    nis: float
    truncated: bool


def start_local_map(capacity: int = 64, first_id: int = 0) -> EKF:
    """A new local map: the robot at the origin of its own base frame, zero covariance."""
    return EKF(np.zeros(3), np.zeros((3, 3)), capacity=capacity, first_id=first_id)


def transform_state(base: np.ndarray, local_x: np.ndarray) -> np.ndarray:
    """The local state ``(3 + 3m,)`` (base frame) in the global frame: every pose ``b ⊕ ·``.

    ``base (3,)`` is the local map's base pose in the global frame."""
    poses = np.asarray(local_x, dtype=float).reshape(-1, 3)
    return compose(np.asarray(base, dtype=float), poses).reshape(-1)


def transform_jacobians(base: np.ndarray, local_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`transform_state`: ``(3 + 3m, 3)`` w.r.t. ``base`` and the
    ``(m + 1, 3, 3)`` diagonal blocks w.r.t. ``local_x`` (each pose depends on itself only)."""
    poses = np.asarray(local_x, dtype=float).reshape(-1, 3)
    jac_base, jac_local = compose_jacobians(np.asarray(base, dtype=float), poses)
    return np.asarray(jac_base).reshape(-1, 3), np.asarray(jac_local).reshape(-1, 3, 3)


def _stack(global_map: EKF, local_map: EKF) -> tuple[np.ndarray, np.ndarray]:
    """The stacked state in the global frame ``[b ⊕ x_r; f_G; b ⊕ f_L]`` and its covariance.

    The two maps are independent, so ``P = J blkdiag(P_G, P_L) Jᵀ`` has only three kinds
    of blocks: the old features' (unchanged), the new part's rows against the old ones
    (``J_b P_G[b, :]``) and the new part with itself (``J_b P_bb J_bᵀ + J_l P_L J_lᵀ``)."""
    n, m = global_map.num_features, local_map.num_features
    d_g = 3 + 3 * n
    d = d_g + 3 * m
    base = global_map.robot
    jac_base, jac_local = transform_jacobians(base, local_map.x)
    p_g = global_map.P
    p_l = local_map.P
    x = np.empty(d)
    P = np.empty((d, d))
    new = np.r_[0:3, d_g:d]  # rows of the moved local part: robot, then its features
    x[3:d_g] = global_map.x[3:]
    x[new] = transform_state(base, local_map.x)
    x[5::3] = wrap_angle(x[5::3])
    P[3:d_g, 3:d_g] = p_g[3:, 3:]
    cross = jac_base @ p_g[0:3, 3:]  # (3 + 3m, 3n)
    blocks = p_l.reshape(m + 1, 3, m + 1, 3)
    local_part = np.einsum("aij,ajbk,blk->aibl", jac_local, blocks, jac_local).reshape(
        3 + 3 * m, 3 + 3 * m)
    local_part += jac_base @ p_g[0:3, 0:3] @ jac_base.T
    P[np.ix_(new, new)] = 0.5 * (local_part + local_part.T)
    P[new, 3:d_g] = cross
    P[3:d_g, new] = cross.T
    return x, P


@functools.lru_cache(maxsize=1024)
def _chi2_gate(probability: float, dof: int) -> float:
    """``chi²(dof)``'s ``probability`` quantile (JCBB asks for it at every node)."""
    return chi2_ppf(probability, dof)


def _candidates(x: np.ndarray, P: np.ndarray, n: int, m: int, global_ids: np.ndarray,
                local_ids: np.ndarray, compatible: Compatible | None, config: JoinConfig
                ) -> list[np.ndarray]:
    """Individually compatible global slots of every local feature, nearest first."""
    gate = _chi2_gate(config.gate_probability, 3)
    out = []
    if n == 0:
        return [np.zeros(0, dtype=int) for _ in range(m)]
    g_xy = x[3 : 3 + 3 * n].reshape(n, 3)[:, :2]
    # A pair farther apart than sqrt(gate) (σ_g + σ_l) (σ² the trace of a position
    # covariance, at least its largest eigenvalue) cannot pass the gate: a safe prefilter.
    diag = np.diagonal(P)
    g_sigma = np.sqrt(diag[3 : 3 + 3 * n : 3] + diag[4 : 4 + 3 * n : 3])
    l_sigma = np.sqrt(diag[3 + 3 * n :: 3] + diag[4 + 3 * n :: 3])
    for i in range(m):
        li = 3 + 3 * n + 3 * i
        reach = np.minimum(config.max_distance, np.sqrt(gate) * (g_sigma + l_sigma[i]) + 1e-9)
        near = np.flatnonzero(np.hypot(*(g_xy - x[li : li + 2]).T) <= reach)
        if compatible is not None:
            near = np.array([s for s in near
                             if compatible(int(global_ids[s]), int(local_ids[i]))], dtype=int)
        if len(near) == 0:
            out.append(np.zeros(0, dtype=int))
            continue
        gi = 3 + 3 * near[:, None] + np.arange(3)[None, :]  # (k, 3)
        nu = x[gi] - x[li : li + 3][None, :]
        nu[:, 2] = wrap_angle(nu[:, 2])
        s = (P[gi[:, :, None], gi[:, None, :]] + P[li : li + 3, li : li + 3][None]
             - P[gi][:, :, li : li + 3] - P[li : li + 3][:, gi].transpose(1, 0, 2))
        s = s + IDENTITY_VARIANCE * np.eye(3)
        d2 = np.einsum("ki,ki->k", nu, np.linalg.solve(s, nu[..., None])[..., 0])
        inside = d2 < gate
        out.append(near[inside][np.argsort(d2[inside], kind="stable")])
    return out


def _difference_rows(P: np.ndarray, g_idx: np.ndarray, l_idx: np.ndarray) -> np.ndarray:
    """``P Hᵀ`` ``(d, 3k)`` for ``H`` with +I at the global and −I at the local blocks."""
    return P[:, g_idx] - P[:, l_idx]


def _joint_nis(x: np.ndarray, P: np.ndarray, n: int) -> Callable[[list[tuple[int, int]]], float]:
    """The joint NIS of pairs ``(local feature i, global slot s)`` of the stacked map."""

    def nis(pairs: list[tuple[int, int]]) -> float:
        g_idx = np.concatenate([3 + 3 * s + np.arange(3) for _, s in pairs])
        l_idx = np.concatenate([3 + 3 * n + 3 * i + np.arange(3) for i, _ in pairs])
        nu = x[g_idx] - x[l_idx]
        nu[2::3] = wrap_angle(nu[2::3])
        s = (P[np.ix_(g_idx, g_idx)] + P[np.ix_(l_idx, l_idx)] - P[np.ix_(g_idx, l_idx)]
             - P[np.ix_(l_idx, g_idx)]) + IDENTITY_VARIANCE * np.eye(len(g_idx))
        try:
            return float(nu @ np.linalg.solve(s, nu))
        except np.linalg.LinAlgError:
            return float("inf")

    return nis


def _extend(pairs: list[tuple[int, int]], nis: float, candidates: list[np.ndarray],
            nis_of: Callable[[list[tuple[int, int]]], float], gate: Callable[[int], float]
            ) -> tuple[list[tuple[int, int]], float]:
    """Add to JCBB's pairs every left-out candidate pair with which the whole set is still
    jointly compatible. JCBB gates every partial set too, so a correct pair met early,
    while the set is small and its gate tight, can be cut although the full set passes;
    in a join such a miss is a duplicate for good."""
    pairs = list(pairs)
    used_local = {i for i, _ in pairs}
    used_global = {s for _, s in pairs}
    for i, options in enumerate(candidates):
        if i in used_local:
            continue
        for s in options:
            s = int(s)
            if s in used_global:
                continue
            trial = nis_of(pairs + [(i, s)])
            if trial < gate(3 * (len(pairs) + 1)):
                pairs.append((i, s))
                used_local.add(i)
                used_global.add(s)
                nis = trial
                break
    return pairs, nis


def impose_identities(x: np.ndarray, P: np.ndarray, g_idx: np.ndarray, l_idx: np.ndarray,
                      variance: float = IDENTITY_VARIANCE) -> None:
    """In place: the EKF update with ``x[g_idx] − x[l_idx] = 0`` (indices of whole feature
    blocks, ``(3k,)`` each) measured with ``variance`` (m², rad²); P stays symmetric."""
    if len(g_idx) == 0:
        return
    nu = x[l_idx] - x[g_idx]
    nu[2::3] = wrap_angle(nu[2::3])
    pht = _difference_rows(P, g_idx, l_idx)
    s = pht[g_idx] - pht[l_idx] + variance * np.eye(len(g_idx))
    lower = np.linalg.cholesky(0.5 * (s + s.T))
    k_mat = solve_triangular(lower, pht.T, lower=True).T
    x += k_mat @ solve_triangular(lower, nu, lower=True)
    x[2::3] = wrap_angle(x[2::3])
    subtract_outer(P, k_mat)


def join(global_map: EKF, local_map: EKF, compatible: Compatible | None = None,
         config: JoinConfig | None = None,
         known_pairs: list[tuple[int, int]] | None = None) -> JoinResult:
    """Join ``local_map`` (in its base frame) into ``global_map``, whose robot is that base.

    Returns the joined map in the global frame, its robot the local map's last robot pose;
    the inputs are not modified. ``compatible`` restricts the pairings by descriptor.
    ``known_pairs`` ``(local id, global id)``: the pairs a previous join of the same two
    maps found; kept without a new search when they are still jointly compatible."""
    config = config or JoinConfig()
    n, m = global_map.num_features, local_map.num_features
    x, P = _stack(global_map, local_map)
    global_ids, local_ids = global_map.ids, local_map.ids
    nis_of = _joint_nis(x, P, n)
    def gate(dof: int) -> float:
        return _chi2_gate(config.gate_probability, dof)

    pairs: list[tuple[int, int]] | None = None
    truncated = False
    if known_pairs:
        local_slot = {int(v): i for i, v in enumerate(local_ids)}
        global_slot = {int(v): s for s, v in enumerate(global_ids)}
        pairs = [(local_slot[a], global_slot[b]) for a, b in known_pairs
                 if a in local_slot and b in global_slot]
        nis = nis_of(pairs) if pairs else float("inf")
        if not (len(pairs) == len(known_pairs) and nis < gate(3 * len(pairs))):
            pairs = None
    if pairs is None:
        candidates = _candidates(x, P, n, m, global_ids, local_ids, compatible, config)
        pairs, nis, _, truncated = branch_and_bound(candidates, nis_of, gate, config.max_nodes)
        pairs, nis = _extend(pairs, nis, candidates, nis_of, gate)
    pairs = sorted(pairs)
    if pairs:
        g_idx = np.concatenate([3 + 3 * s + np.arange(3) for _, s in pairs])
        l_idx = np.concatenate([3 + 3 * n + 3 * i + np.arange(3) for i, _ in pairs])
        impose_identities(x, P, g_idx, l_idx)
    paired = {i: s for i, s in pairs}
    ids: dict[int, int] = {}
    taken = set(int(g) for g in global_ids)
    next_id = max(global_map.next_id, local_map.next_id)
    keep = list(range(3 + 3 * n))
    joined_ids = [int(g) for g in global_ids]
    for i, lid in enumerate(int(v) for v in local_ids):
        if i in paired:
            ids[lid] = int(global_ids[paired[i]])
            continue
        new_id = lid
        if new_id in taken:  # two maps that did not share an id sequence
            new_id = next_id
            next_id += 1
        taken.add(new_id)
        ids[lid] = new_id
        joined_ids.append(new_id)
        keep.extend(3 + 3 * n + 3 * i + np.arange(3))
    keep_idx = np.asarray(keep, dtype=int)
    P_kept = P[np.ix_(keep_idx, keep_idx)]
    state = {"x": x[keep_idx], "P": 0.5 * (P_kept + P_kept.T),
             "ids": np.asarray(joined_ids, dtype=int),
             "next_id": np.array(max(next_id, max(joined_ids, default=-1) + 1))}
    joined = EKF.from_state_dict(state, capacity=max(len(joined_ids), 1))
    identity_pairs = [(int(local_ids[i]), int(global_ids[s])) for i, s in pairs]
    return JoinResult(joined, ids, identity_pairs, float(nis) if pairs else 0.0, truncated)


def pairable_submap(global_map: EKF, local_map: EKF, config: JoinConfig | None = None) -> EKF:
    """The marginal of ``global_map`` on its robot and the features a join with
    ``local_map`` could pair (those within the individual gate's reach of a local feature,
    as :func:`join` prefilters them); the others are left out.

    Joining this submap instead of the whole map gives the same pairs and the same joined
    robot and local features (the identity update touches the subset only, and a Gaussian
    update of a subset leaves its marginal depending on the subset's prior alone), at a cost
    of O(n m) for the selection instead of O(n²) for the join."""
    config = config or JoinConfig()
    n, m = global_map.num_features, local_map.num_features
    keep = np.zeros(n, dtype=bool)
    if n and m:
        robot_only = EKF.from_state_dict({"x": global_map.x[:3], "P": global_map.P[:3, :3],
                                          "ids": np.zeros(0, dtype=int),
                                          "next_id": np.array(global_map.next_id)})
        x_l, p_l = _stack(robot_only, local_map)  # the moved local map: as in the join
        diag_g = np.diagonal(global_map.P)
        g_sigma = np.sqrt(diag_g[3::3] + diag_g[4::3])
        l_sigma = np.sqrt(np.diagonal(p_l)[3::3] + np.diagonal(p_l)[4::3])
        g_xy = global_map.x[3:].reshape(n, 3)[:, :2]
        l_xy = x_l[3:].reshape(m, 3)[:, :2]
        gate = _chi2_gate(config.gate_probability, 3)
        reach = np.minimum(config.max_distance,
                           np.sqrt(gate) * (g_sigma[:, None] + l_sigma[None, :]) + 1e-9)
        dist = np.hypot(g_xy[:, None, 0] - l_xy[None, :, 0], g_xy[:, None, 1] - l_xy[None, :, 1])
        keep = np.any(dist <= reach, axis=1)
    slots = np.flatnonzero(keep)
    idx = np.concatenate([np.arange(3), (3 + 3 * slots[:, None] + np.arange(3)).ravel()])
    return EKF.from_state_dict({"x": global_map.x[idx], "P": global_map.P[np.ix_(idx, idx)],
                                "ids": global_map.ids[slots],
                                "next_id": np.array(global_map.next_id)},
                               capacity=max(len(slots), 1))


def _marginal(ekf: EKF, ids: list[int]) -> EKF:
    """``ekf``'s marginal on its robot and the features ``ids`` (in that order)."""
    slots = np.array([ekf.slot(int(i)) for i in ids], dtype=int)
    idx = np.concatenate([np.arange(3), (3 + 3 * slots[:, None] + np.arange(3)).ravel()])
    return EKF.from_state_dict({"x": ekf.x[idx], "P": ekf.P[np.ix_(idx, idx)],
                                "ids": np.asarray(ids, dtype=int),
                                "next_id": np.array(ekf.next_id)},
                               capacity=max(len(ids), 1))


def robot_in_world(maps: list[EKF]) -> tuple[np.ndarray, np.ndarray]:
    """The robot ``(3,)`` and its covariance ``(3, 3)`` at the end of a chain of
    independent maps, each in the frame of the previous one's robot (the first in the world)."""
    pose = maps[0].robot
    cov = maps[0].robot_covariance
    for ekf in maps[1:]:
        pose, cov = compose_with_covariance(pose, cov, ekf.robot, ekf.robot_covariance)
    return pose, cov


def _resolve(ids: dict[int, int], later: dict[int, int]) -> dict[int, int]:
    """Compose two id maps: where ``ids``' targets went in a later join."""
    return {k: later.get(v, v) for k, v in ids.items()}


class MapJoiner:
    """The closed maps of a run, joined sequentially or in divide-and-conquer order.

    The stack holds independent maps, each in the frame of the previous map's final robot
    (the first in the world frame); sequential joining keeps one map, the tree order keeps
    at most log2(k) maps of 1, 2, 4, ... local maps each.

    ``max_features`` > 0 bounds the joined maps (the two-level map of Estrada, Neira and
    Tardós 2005 without its loop constraints): a map that holds that many features takes
    no more joins, the next local maps start a new one chained to it through its final
    robot. Memory is O(n · max_features) instead of O(n²) and a join costs at most
    O(max_features²) per pairing; the price is the identities between two such maps (the
    corners seen on both sides of their boundary stay twice, each copy with its own
    estimate). :meth:`world_features` reads such a stack without joining it.
    """

    def __init__(self, order: str = "sequential", compatible: Compatible | None = None,
                 config: JoinConfig | None = None, max_features: int = 0) -> None:
        if order not in ("sequential", "tree"):
            raise ValueError(f"map joining order must be 'sequential' or 'tree', got {order!r}")
        if max_features < 0:
            raise ValueError(f"map joining max_features must be >= 0, got {max_features}")
        self.order = order
        self.max_features = max_features
        self.compatible = compatible
        self.config = config or JoinConfig()
        self.maps: list[EKF] = []
        self._sizes: list[int] = []  # local maps joined into each stacked map
        self.joins = 0
        self.pairs = 0
        self._answer_pairs: tuple[tuple[int, ...] | None, list[tuple[int, int]]] = (None, [])

    def add(self, local_map: EKF) -> dict[int, int]:
        """Close ``local_map`` (in the frame of the previous map's robot; the first in the
        world): push it and join as the order says. Returns where every removed duplicate
        id went, over all the joins this call made (the caller merges their descriptors and
        dense maps into the survivors')."""
        self.maps.append(local_map)
        self._sizes.append(1)
        return self._reduce(lambda: self.order == "sequential"
                            or self._sizes[-1] >= self._sizes[-2])

    def collapse(self) -> dict[int, int]:
        """Join the whole stack into one map (the end of a run in tree order); returns
        where the removed duplicate ids went, as :meth:`add`."""
        return self._reduce(lambda: True)

    def _reduce(self, should_join: Callable[[], bool]) -> dict[int, int]:
        moved: dict[int, int] = {}
        while (len(self.maps) > 1 and should_join()
               and not (self.max_features and self.maps[-2].num_features >= self.max_features)):
            local = self.maps.pop()
            size = self._sizes.pop()
            result = join(self.maps[-1], local, self.compatible, self.config)
            self.joins += 1
            self.pairs += len(result.pairs)
            self.maps[-1] = result.map
            self._sizes[-1] += size
            removed = {k: v for k, v in result.ids.items() if k != v}
            moved = _resolve(moved, removed)
            moved.update(removed)
        return moved

    def state_dict(self) -> dict[str, np.ndarray]:
        """The stack as plain arrays (``--save``): every map's EKF state under ``{k}/``,
        the local maps joined into each (``sizes (k,)``), the order and the counters."""
        state: dict[str, np.ndarray] = {
            "order": np.array(self.order),
            "sizes": np.asarray(self._sizes, dtype=np.int64),
            "counts": np.array([self.joins, self.pairs, self.max_features], dtype=np.int64)}
        for k, ekf in enumerate(self.maps):
            state.update({f"{k}/{key}": v for key, v in ekf.state_dict().items()})
        key, pairs = self._answer_pairs
        state["answer_key"] = np.asarray(key or (), dtype=np.int64)
        state["answer_pairs"] = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        return state

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray], compatible: Compatible | None = None,
                        config: JoinConfig | None = None) -> MapJoiner:
        """Rebuild a stack saved by :meth:`state_dict` (``compatible`` and ``config`` are
        not saved: the caller's, as when it was made)."""
        counts = [int(v) for v in state["counts"]]
        joiner = cls(str(state["order"]), compatible, config,
                     max_features=counts[2] if len(counts) > 2 else 0)
        joiner._sizes = [int(v) for v in state["sizes"]]
        joiner.joins, joiner.pairs = counts[:2]
        for k in range(len(joiner._sizes)):
            part = {key.split("/", 1)[1]: v for key, v in state.items()
                    if key.startswith(f"{k}/")}
            joiner.maps.append(EKF.from_state_dict(part, capacity=max(len(part["ids"]), 1)))
        if len(state.get("answer_key", ())):
            joiner._answer_pairs = (tuple(int(v) for v in state["answer_key"]),
                                    [(int(a), int(b)) for a, b in state["answer_pairs"]])
        return joiner

    @property
    def next_id(self) -> int:
        """The first id no stacked map has used (the next local map's ``first_id``)."""
        return max((ekf.next_id for ekf in self.maps), default=0)

    def robot_in_world(self, current: EKF | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The robot pose and covariance in the world at the end of the stack (and of the
        open ``current`` local map)."""
        return robot_in_world(self.maps + ([current] if current is not None else []))

    def world_features(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every stacked map's features in the world without joining the stack: ids
        ``(n,)``, features ``(n, 3)`` and their marginal covariances ``(n, 3, 3)`` (each
        map's ``b ⊕ f``, ``b`` the chain of the previous maps' robots, independent of it)."""
        ids, feats, covs = [], [], []
        base, base_cov = np.zeros(3), np.zeros((3, 3))
        for ekf in self.maps:
            local = ekf.features()
            world = compose(base, local)
            jac_b, jac_f = compose_jacobians(base, local)
            covs.append(jac_b @ base_cov @ jac_b.transpose(0, 2, 1)
                        + jac_f @ ekf.feature_covariances() @ np.swapaxes(jac_f, 1, 2))
            world[:, 2] = wrap_angle(world[:, 2])
            feats.append(world)
            ids.append(ekf.ids)
            base, base_cov = compose_with_covariance(base, base_cov, ekf.robot,
                                                     ekf.robot_covariance)
        return (np.concatenate(ids), np.concatenate(feats).reshape(-1, 3),
                np.concatenate(covs).reshape(-1, 3, 3))

    def world_table(self, current: EKF | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map as :meth:`world_features` reads it once ``current`` (the open local
        map) is added and the stack joined as far as the order and ``max_features`` allow;
        nothing is modified (the joins make new maps)."""
        probe = MapJoiner(self.order, self.compatible, self.config, self.max_features)
        probe.maps, probe._sizes = list(self.maps), list(self._sizes)
        if current is not None:
            probe.add(current)
        probe.collapse()
        return probe.world_features()

    def robot_joined(self, current: EKF) -> tuple[np.ndarray, np.ndarray]:
        """The robot pose ``(3,)`` and covariance ``(3, 3)`` in the world that joining the
        open ``current`` local map into the stack would give (the on-line answer of map
        joining, as the full EKF's at every step), at a cost of O(n m): the join is made
        with the last map's :func:`pairable_submap` only; nothing is modified.

        Composing the last map's robot with ``current``'s (:meth:`robot_in_world`) is
        the estimate before the identities: the base pose keeps the uncertainty and the
        error it had when the local map was opened until the next join."""
        if not self.maps:
            return current.robot.copy(), current.robot_covariance.copy()
        # The pairs change when the open map gains a feature or the stack is joined: until
        # then the last search's pairs are kept (checked jointly again), JCBB is not rerun.
        key = (self.joins, len(self.maps), *(int(v) for v in current.ids))
        known = self._answer_pairs[1] if self._answer_pairs[0] == key else None
        result = None
        if known is not None:
            # The robot's marginal after the identities depends only on the prior of the
            # base, the paired features and the local robot: join those alone.
            tiny = join(_marginal(self.maps[-1], [g for _, g in known]),
                        _marginal(current, [loc for loc, _ in known]), self.compatible,
                        self.config, known_pairs=known)
            if tiny.pairs == known:
                result = tiny
        if result is None:
            sub = pairable_submap(self.maps[-1], current, self.config)
            result = join(sub, current, self.compatible, self.config, known_pairs=known)
        self._answer_pairs = (key, result.pairs)
        if len(self.maps) == 1:
            return result.map.robot.copy(), result.map.robot_covariance.copy()
        base, base_cov = robot_in_world(self.maps[:-1])
        return compose_with_covariance(base, base_cov, result.map.robot,
                                       result.map.robot_covariance)

    def joined(self, current: EKF | None = None) -> tuple[EKF, dict[int, int]]:
        """The whole map in the world frame (the stack and the open ``current`` map joined
        sequentially, nothing modified) and where the duplicate ids went."""
        maps = self.maps + ([current] if current is not None else [])
        if not maps:
            raise ValueError("MapJoiner.joined: no map yet")
        total = maps[0]
        moved: dict[int, int] = {}
        for newer in maps[1:]:
            result = join(total, newer, self.compatible, self.config)
            removed = {k: v for k, v in result.ids.items() if k != v}
            moved = _resolve(moved, removed)
            moved.update(removed)
            total = result.map
        return total, moved
