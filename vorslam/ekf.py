"""EKF-SLAM over corner features: state ``X = [x_r; f_1; ...; f_n]`` (docs/method.md section 2).

The state vector and covariance live in buffers whose capacity grows geometrically, so
adding a feature copies nothing but its own rows; the active parts are views. Every
operation keeps ``P`` exactly symmetric (see :func:`subtract_outer`) and only touches what
it must:

* prediction touches the robot rows and columns (O(n)),
* a batched update of m observations costs O(m n²) (``P − W S Wᵀ`` with the sparse
  observation Jacobian, as a blocked symmetric rank-3m update; a literal Joseph form
  would be O(n³)),
* augmentation writes the new feature's rows and columns (O(n)).

Features have stable integer ids that survive removals; ``slot`` is the position of a
feature in the state (its block starts at ``3 + 3 * slot``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular

from vorslam.geometry import (
    compose,
    compose_jacobians,
    relative,
    relative_jacobians,
    wrap_angle,
)
from vorslam.params import param

ROBOT = slice(0, 3)
# Rows per block of the symmetric rank-k update: large enough for BLAS to be efficient,
# small enough for the block of P to stay in cache (measured: 128 beats 64 and 256 at
# n = 500 features, and is 2x faster than one full-size product with its temporary).
_UPDATE_BLOCK_ROWS = 128


def subtract_outer(P: np.ndarray, k_mat: np.ndarray, block: int = _UPDATE_BLOCK_ROWS) -> None:
    """In place ``P ← P − K Kᵀ`` for symmetric ``P (d, d)`` and ``K (d, r)``, keeping P exactly
    symmetric.

    The upper block triangle is updated one row block at a time (half the flops, no d×d
    temporary) and mirrored into the lower one; the diagonal blocks are averaged with
    their transposes, so the result is symmetric to the last bit.
    """
    d = P.shape[0]
    for r0 in range(0, d, block):
        r1 = min(d, r0 + block)
        P[r0:r1, r0:] -= k_mat[r0:r1] @ k_mat[r0:].T
        diagonal = P[r0:r1, r0:r1]
        diagonal[...] = 0.5 * (diagonal + diagonal.T)
        P[r1:, r0:r1] = P[r0:r1, r1:].T


@dataclass(frozen=True)
class EKFConfig:
    """EKF: process-noise models and state storage."""

    motion_model: str = param(
        "auto", unit="", choices=("auto", "constant", "proportional"),
        doc="process-noise model: 'constant' per step (the paper's), 'proportional' to the "
            "motion, 'auto' = constant for simulated logs, proportional for real ones")
    q_xy: float = param(0.01, unit="m", min=0.0,
                        doc="constant model: std of the x and y odometry increment per step")
    q_theta: float = param(float(np.deg2rad(4.0)), unit="rad", min=0.0,
                           doc="constant model: std of the heading increment per step")
    alpha_trans: float = param(0.05, unit="m/m", min=0.0,
                               doc="proportional model: translation std per metre travelled")
    alpha_trans_per_rot: float = param(0.01, unit="m/rad", min=0.0,
                                       doc="proportional model: translation std per radian turned")
    alpha_rot: float = param(0.05, unit="rad/rad", min=0.0,
                             doc="proportional model: heading std per radian turned")
    alpha_rot_per_trans: float = param(float(np.deg2rad(2.0)), unit="rad/m", min=0.0,
                                       doc="proportional model: heading std per metre travelled")
    floor_xy: float = param(0.002, unit="m", min=0.0,
                            doc="proportional model: translation std added every step")
    floor_theta: float = param(float(np.deg2rad(0.2)), unit="rad", min=0.0,
                               doc="proportional model: heading std added every step")
    initial_capacity: int = param(64, unit="features", min=1,
                                  doc="features the state has room for before it grows (x2)")
    local_map_features: int = param(
        0, unit="features", min=0,
        doc="map joining (Neira's local maps): close the current local map when it holds "
            "this many features, join it into the global map and start a new one at the "
            "robot; 0 = one global map (the full EKF)")
    local_map_distance: float = param(
        0.0, unit="m", min=0.0,
        doc="map joining: also close the local map when the robot travelled this far in "
            "it; 0 = no distance limit")
    map_joining: str = param(
        "sequential", unit="", choices=("sequential", "tree"),
        doc="order of the joins: 'sequential' (each local map into the global one) or "
            "'tree' (divide and conquer: maps of equal size joined pairwise)")
    join_max_features: int = param(
        0, unit="features", min=0,
        doc="map joining: a joined map that holds this many features takes no more joins; "
            "the next local maps make a new one chained to it through its robot (memory "
            "O(n * this) instead of O(n^2); the corners on both sides of a boundary stay "
            "twice); 0 = one joined map")
    join_gate_probability: float = param(
        0.999, unit="", min=0.5, max=0.999999,
        doc="map joining: chi-square probability of the individual and joint gates that "
            "pair the features of two maps (wider than association's: a missed pair stays "
            "a duplicate for good, a false one must pass the joint test of all the pairs)")

    # The paper: constant Q = diag(0.01², 0.01², (4°)²) for every log.
    PAPER = {"motion_model": "constant"}


def constant_motion_noise(config: EKFConfig) -> np.ndarray:
    """The paper's per-step process noise ``diag(q_xy², q_xy², q_theta²)`` (3, 3).

    In the frame of the odometry increment."""
    return np.diag([config.q_xy**2, config.q_xy**2, config.q_theta**2])


def proportional_motion_noise(config: EKFConfig, increment: np.ndarray) -> np.ndarray:
    """Process noise (3, 3) in the increment frame, stds growing with the motion ``increment``."""
    distance = float(np.hypot(increment[0], increment[1]))
    turn = abs(float(wrap_angle(increment[2])))
    sigma_xy = config.floor_xy + config.alpha_trans * distance + config.alpha_trans_per_rot * turn
    sigma_th = config.floor_theta + config.alpha_rot * turn + config.alpha_rot_per_trans * distance
    return np.diag([sigma_xy**2, sigma_xy**2, sigma_th**2])


def motion_noise(config: EKFConfig, increment: np.ndarray, simulated: bool) -> np.ndarray:
    """The configured process noise (3, 3) for one odometry ``increment`` (m, rad)."""
    model = config.motion_model
    if model == "auto":
        model = "constant" if simulated else "proportional"
    if model == "constant":
        return constant_motion_noise(config)
    return proportional_motion_noise(config, increment)


@dataclass(frozen=True)
class UpdateResult:
    """What one batched update did: innovations ``(m, 3)`` and their joint NIS."""

    innovation: np.ndarray
    nis: float


class EKF:
    """The EKF-SLAM state and covariance with stable feature ids."""

    def __init__(
        self,
        pose: np.ndarray,
        pose_covariance: np.ndarray | None = None,
        capacity: int = 64,
        first_id: int = 0,
    ) -> None:
        capacity = max(int(capacity), 1)
        dim = 3 + 3 * capacity
        self._x = np.zeros(dim)
        self._P = np.zeros((dim, dim))
        self._x[ROBOT] = np.asarray(pose, dtype=float)
        self._x[2] = wrap_angle(self._x[2])
        if pose_covariance is not None:
            cov = np.asarray(pose_covariance, dtype=float)
            self._P[ROBOT, ROBOT] = 0.5 * (cov + cov.T)
        self._n = 0
        self._ids: list[int] = []
        self._slot_of: dict[int, int] = {}
        # Local maps of one run draw their ids from one sequence (map joining keeps them).
        self._next_id = int(first_id)

    # ------------------------------------------------------------------ access
    @property
    def dim(self) -> int:
        """Dimension of the active state, ``3 + 3 n``."""
        return 3 + 3 * self._n

    @property
    def num_features(self) -> int:
        """Number of features n in the state."""
        return self._n

    @property
    def capacity(self) -> int:
        """Features the buffers can hold before they grow."""
        return (len(self._x) - 3) // 3

    @property
    def x(self) -> np.ndarray:
        """The active state ``(3 + 3n,)`` (a view: do not resize)."""
        return self._x[: self.dim]

    @property
    def P(self) -> np.ndarray:  # noqa: N802 - the conventional name
        """The active covariance ``(3 + 3n, 3 + 3n)`` (a view)."""
        d = self.dim
        return self._P[:d, :d]

    @property
    def robot(self) -> np.ndarray:
        """The robot pose ``(3,)`` in the world frame (a copy)."""
        return self._x[ROBOT].copy()

    @property
    def robot_covariance(self) -> np.ndarray:
        """The robot pose covariance ``(3, 3)`` (a copy)."""
        return self._P[ROBOT, ROBOT].copy()

    @property
    def ids(self) -> np.ndarray:
        """Feature ids in slot order ``(n,)``."""
        return np.asarray(self._ids, dtype=int)

    @property
    def next_id(self) -> int:
        """The id the next added feature will get."""
        return self._next_id

    def slot(self, feature_id: int) -> int:
        """The state slot of a feature id (KeyError if unknown)."""
        return self._slot_of[int(feature_id)]

    def has(self, feature_id: int) -> bool:
        """True if the feature id is in the state."""
        return int(feature_id) in self._slot_of

    def features(self) -> np.ndarray:
        """All features ``(n, 3)`` as ``(x, y, phi)`` in the world frame (a view)."""
        return self._x[3 : self.dim].reshape(-1, 3)

    def feature(self, feature_id: int) -> np.ndarray:
        """One feature ``(3,)`` in the world frame (a copy)."""
        s = 3 + 3 * self.slot(feature_id)
        return self._x[s : s + 3].copy()

    def feature_covariance(self, feature_id: int) -> np.ndarray:
        """The marginal covariance ``(3, 3)`` of one feature (a copy)."""
        s = 3 + 3 * self.slot(feature_id)
        return self._P[s : s + 3, s : s + 3].copy()

    def feature_covariances(self) -> np.ndarray:
        """Marginal covariances ``(n, 3, 3)`` of all features."""
        idx = 3 + 3 * np.arange(self._n)[:, None] + np.arange(3)[None, :]
        return self._P[idx[:, :, None], idx[:, None, :]]

    # ------------------------------------------------------------------ predict
    def predict(self, increment: np.ndarray, noise: np.ndarray) -> None:
        """``x_r ← x_r ⊕ u`` with ``noise`` (3, 3) the covariance of ``u`` (paper eqs. 3-4)."""
        robot = self._x[ROBOT]
        jac_robot, jac_increment = compose_jacobians(robot, increment)
        self._x[ROBOT] = compose(robot, increment)
        self.propagate_robot(jac_robot, jac_increment @ noise @ jac_increment.T)

    def propagate_robot(self, jac_robot: np.ndarray, added: np.ndarray) -> None:
        """``P ← F P Fᵀ + added`` where F is identity except the robot block ``jac_robot``."""
        d = self.dim
        P = self._P
        rows = jac_robot @ P[ROBOT, 3:d]
        P[ROBOT, 3:d] = rows
        P[3:d, ROBOT] = rows.T
        rr = jac_robot @ P[ROBOT, ROBOT] @ jac_robot.T + added
        P[ROBOT, ROBOT] = 0.5 * (rr + rr.T)

    def set_robot(self, pose: np.ndarray) -> None:
        """Overwrite the robot pose estimate (covariance untouched)."""
        self._x[ROBOT] = pose
        self._x[2] = wrap_angle(self._x[2])

    def set_features(self, slots: np.ndarray, features_world: np.ndarray) -> None:
        """Overwrite the estimates of the features in ``slots`` ``(k,)`` with
        ``features_world`` ``(k, 3)`` (covariance untouched; phi wrapped)."""
        slots = np.asarray(slots, dtype=int).reshape(-1)
        if len(slots) == 0:
            return
        values = np.asarray(features_world, dtype=float).reshape(-1, 3).copy()
        values[:, 2] = wrap_angle(values[:, 2])
        rows = 3 + 3 * slots[:, None] + np.arange(3)
        self._x[rows] = values

    # ------------------------------------------------------------------ observe
    def predict_observations(
        self, slots: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted observations and their covariances without sensor noise (paper eq. 12).

        Returns ``z_hat (k, 3)`` = ``⊖x_r ⊕ f_i`` in the robot frame and ``H P Hᵀ`` ``(k, 3, 3)``
        for the features in ``slots`` (all by default).
        """
        if slots is None:
            slots = np.arange(self._n)
        slots = np.asarray(slots, dtype=int)
        robot = self._x[ROBOT]
        starts = 3 + 3 * slots
        feats = self._x[starts[:, None] + np.arange(3)]
        z_hat = relative(robot, feats)
        h_r, h_f = relative_jacobians(robot, feats)
        idx = starts[:, None] + np.arange(3)[None, :]
        p_rr = self._P[ROBOT, ROBOT]
        p_rf = self._P[0:3][:, idx].transpose(1, 0, 2)  # (k, 3, 3): P[r, f_i]
        p_ff = self._P[idx[:, :, None], idx[:, None, :]]
        cross = h_r @ p_rf @ h_f.transpose(0, 2, 1)
        s = (h_r @ p_rr @ h_r.transpose(0, 2, 1) + cross + cross.transpose(0, 2, 1)
             + h_f @ p_ff @ h_f.transpose(0, 2, 1))
        return z_hat, 0.5 * (s + s.transpose(0, 2, 1))

    def _observation_jacobian_parts(
        self, slots: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        robot = self._x[ROBOT]
        starts = 3 + 3 * slots
        feats = self._x[starts[:, None] + np.arange(3)]
        h_r, h_f = relative_jacobians(robot, feats)
        return relative(robot, feats), h_r, h_f

    def _cross_covariance(self, slots: np.ndarray, h_r: np.ndarray, h_f: np.ndarray) -> np.ndarray:
        """``P Hᵀ`` (dim, 3m) for the sparse H of observations of ``slots``: O(m n)."""
        d = self.dim
        P = self._P
        m = len(slots)
        pht = np.empty((d, 3 * m))
        for k, slot in enumerate(slots):
            s = 3 + 3 * int(slot)
            pht[:, 3 * k : 3 * k + 3] = P[:d, ROBOT] @ h_r[k].T + P[:d, s : s + 3] @ h_f[k].T
        return pht

    def update(
        self, feature_ids: np.ndarray, z: np.ndarray, noise: np.ndarray
    ) -> UpdateResult:
        """Batched update with m observations ``z (m, 3)`` of ``feature_ids`` (paper eqs. 6-10).

        ``noise`` is ``(m, 3, 3)``, the observation covariances in the robot frame. The
        covariance update is ``P − W S Wᵀ`` computed as ``P − K Kᵀ`` with
        ``K = P Hᵀ L⁻ᵀ`` and ``S = L Lᵀ`` (O(m n²)), so ``P`` stays exactly symmetric.
        """
        slots = np.array([self.slot(i) for i in feature_ids], dtype=int)
        z = np.asarray(z, dtype=float).reshape(-1, 3)
        noise = np.asarray(noise, dtype=float).reshape(-1, 3, 3)
        m = len(slots)
        if m == 0:
            return UpdateResult(np.zeros((0, 3)), 0.0)
        if len(set(slots.tolist())) != m:
            raise ValueError("update: a feature may be observed at most once per update")
        z_hat, h_r, h_f = self._observation_jacobian_parts(slots)
        innovation = z - z_hat
        innovation[:, 2] = wrap_angle(innovation[:, 2])
        pht = self._cross_covariance(slots, h_r, h_f)
        # H P Hᵀ: rows of P Hᵀ at the robot and feature indices, combined per block.
        s = np.empty((3 * m, 3 * m))
        robot_rows = pht[ROBOT]
        for k, slot in enumerate(slots):
            start = 3 + 3 * int(slot)
            s[3 * k : 3 * k + 3] = h_r[k] @ robot_rows + h_f[k] @ pht[start : start + 3]
        for k in range(m):
            s[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] += noise[k]
        s = 0.5 * (s + s.T)
        lower = np.linalg.cholesky(s)
        nu = innovation.reshape(-1)
        whitened = solve_triangular(lower, nu, lower=True)
        k_mat = solve_triangular(lower, pht.T, lower=True).T  # P Hᵀ L⁻ᵀ, (dim, 3m)
        d = self.dim
        self._x[:d] += k_mat @ whitened
        self._x[2] = wrap_angle(self._x[2])
        feature_phi = self._x[5:d:3]
        feature_phi[:] = wrap_angle(feature_phi)
        subtract_outer(self._P[:d, :d], k_mat)
        return UpdateResult(innovation, float(whitened @ whitened))

    def update_robot(self, measured_pose: np.ndarray, noise: np.ndarray) -> float:
        """Update with a measurement ``(3,)`` of the robot pose (world frame); returns the NIS."""
        innovation = np.asarray(measured_pose, dtype=float) - self._x[ROBOT]
        innovation[2] = wrap_angle(innovation[2])
        d = self.dim
        pht = self._P[:d, ROBOT].copy()
        s = pht[ROBOT] + noise
        s = 0.5 * (s + s.T)
        lower = np.linalg.cholesky(s)
        whitened = solve_triangular(lower, innovation, lower=True)
        k_mat = solve_triangular(lower, pht.T, lower=True).T
        self._x[:d] += k_mat @ whitened
        self._x[2] = wrap_angle(self._x[2])
        feature_phi = self._x[5:d:3]
        feature_phi[:] = wrap_angle(feature_phi)
        subtract_outer(self._P[:d, :d], k_mat)
        return float(whitened @ whitened)

    # ------------------------------------------------------------------ augment
    def _grow(self) -> None:
        old = self.capacity
        new_dim = 3 + 3 * (2 * old)
        d = self.dim
        x = np.zeros(new_dim)
        P = np.zeros((new_dim, new_dim))
        x[:d] = self._x[:d]
        P[:d, :d] = self._P[:d, :d]
        self._x, self._P = x, P

    def augment(self, z: np.ndarray, noise: np.ndarray, feature_id: int | None = None) -> int:
        """Add the feature ``x_r ⊕ z`` observed as ``z (3,)`` with covariance ``noise (3, 3)``.

        The new rows of ``P`` are the full cross-covariance from the Jacobians of ``x_r ⊕ z``
        (docs/method.md step 8). Returns the new feature's id.
        """
        if self._n == self.capacity:
            self._grow()
        d = self.dim
        robot = self._x[ROBOT]
        jac_robot, jac_z = compose_jacobians(robot, z)
        feature = compose(robot, z)
        P = self._P
        cross = jac_robot @ P[ROBOT, :d]  # (3, d)
        ff = jac_robot @ P[ROBOT, ROBOT] @ jac_robot.T + jac_z @ noise @ jac_z.T
        self._x[d : d + 3] = feature
        P[d : d + 3, :d] = cross
        P[:d, d : d + 3] = cross.T
        P[d : d + 3, d : d + 3] = 0.5 * (ff + ff.T)
        if feature_id is None:
            feature_id = self._next_id
        feature_id = int(feature_id)
        if feature_id in self._slot_of:
            raise ValueError(f"augment: feature id {feature_id} already exists")
        self._next_id = max(self._next_id, feature_id + 1)
        self._slot_of[feature_id] = self._n
        self._ids.append(feature_id)
        self._n += 1
        return feature_id

    def remove(self, feature_id: int) -> None:
        """Remove a feature from the state (its rows and columns; O(n²) copy)."""
        slot = self.slot(feature_id)
        d = self.dim
        keep = np.r_[0:3 + 3 * slot, 3 + 3 * slot + 3 : d]
        self._x[: d - 3] = self._x[keep]
        self._P[: d - 3, : d - 3] = self._P[np.ix_(keep, keep)]
        del self._ids[slot]
        self._n -= 1
        self._slot_of = {fid: k for k, fid in enumerate(self._ids)}

    # ------------------------------------------------------------------ tests
    def distinctness(self, z: np.ndarray, noise: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """Position-only squared distances ``(k,)`` of the new corner ``x_r ⊕ z`` to features.

        Paper eqs. 13-14: ``D`` = position of ``x_r ⊕ z`` minus that of ``f_i`` (2 DOF,
        world frame) with ``C_D = B P Bᵀ + (∂D/∂z) R (∂D/∂z)ᵀ``; returns ``Dᵀ C_D⁻¹ D``.
        """
        slots = np.asarray(slots, dtype=int)
        if len(slots) == 0:
            return np.zeros(0)
        robot = self._x[ROBOT]
        jac_robot, jac_z = compose_jacobians(robot, z)
        new_position = compose(robot, z)[:2]
        b_r = jac_robot[:2]
        b_z = jac_z[:2]
        starts = 3 + 3 * slots
        pos_idx = starts[:, None] + np.arange(2)[None, :]
        positions = self._x[pos_idx]
        diff = new_position[None, :] - positions
        p_rr = self._P[ROBOT, ROBOT]
        p_rf = self._P[0:3][:, pos_idx].transpose(1, 0, 2)  # (k, 3, 2)
        p_ff = self._P[pos_idx[:, :, None], pos_idx[:, None, :]]
        br_prf = b_r @ p_rf  # (k, 2, 2)
        cov = (b_r @ p_rr @ b_r.T + b_z @ noise @ b_z.T)[None] - br_prf \
            - br_prf.transpose(0, 2, 1) + p_ff
        return np.einsum("ki,kij,kj->k", diff, np.linalg.inv(cov), diff)

    def robot_nees(self, true_pose: np.ndarray) -> float:
        """NEES of the robot pose against the true pose (3 DOF)."""
        error = self._x[ROBOT] - np.asarray(true_pose, dtype=float)
        error[2] = wrap_angle(error[2])
        factor = cho_factor(self._P[ROBOT, ROBOT])
        return float(error @ cho_solve(factor, error))

    # ------------------------------------------------------------------ state io
    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole filter as plain arrays (for saving)."""
        return {
            "x": self.x.copy(),
            "P": self.P.copy(),
            "ids": self.ids,
            "next_id": np.array(self._next_id),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray], capacity: int | None = None) -> EKF:
        """Rebuild a filter saved by :meth:`state_dict`."""
        x = np.asarray(state["x"], dtype=float)
        n = (len(x) - 3) // 3
        ekf = cls(x[:3], capacity=max(capacity or 1, n, 1))
        d = len(x)
        ekf._x[:d] = x
        ekf._P[:d, :d] = np.asarray(state["P"], dtype=float)
        ekf._ids = [int(i) for i in state["ids"]]
        ekf._slot_of = {fid: k for k, fid in enumerate(ekf._ids)}
        ekf._n = n
        ekf._next_id = int(state["next_id"])
        return ekf
