"""Individual compatibility (the Mahalanobis gate with descriptors), nearest neighbour, and
the distinctness test that a new corner must pass (docs/method.md steps 4 and 8)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vorslam.association.config import AssociationConfig
from vorslam.ekf import EKF
from vorslam.geometry import wrap_angle


@dataclass(frozen=True)
class Observations:
    """Corners observed in one scan, in the robot frame.

    Attributes:
        z: ``(m, 3)`` corners ``(x, y, phi)`` in the robot frame (m, rad).
        cov: ``(m, 3, 3)`` their covariances.
        kind: ``(m,)`` ``"concave"`` or ``"convex"``.
        angle: ``(m,)`` opening of free space at the vertex, rad in (0, 2π).
        angle_var: ``(m,)`` variance of ``angle`` (rad²), from the two walls' line fits;
            zeros when unknown.
    """

    z: np.ndarray
    cov: np.ndarray
    kind: np.ndarray
    angle: np.ndarray
    angle_var: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.angle_var is None:
            object.__setattr__(self, "angle_var", np.zeros(len(self.angle)))

    def __len__(self) -> int:
        return len(self.z)

    @classmethod
    def empty(cls) -> Observations:
        """No observation."""
        return cls(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, dtype="<U7"), np.zeros(0),
                   np.zeros(0))

    def subset(self, index: np.ndarray) -> Observations:
        """The observations at ``index``."""
        return Observations(self.z[index], self.cov[index], self.kind[index], self.angle[index],
                            self.angle_var[index])


@dataclass
class Gating:
    """Individually compatible candidates of every observation.

    ``candidates[j]`` are feature slots sorted by increasing ``d2[j]`` (squared Mahalanobis
    distance of the innovation), all inside the gate and with compatible descriptors.
    """

    candidates: list[np.ndarray] = field(default_factory=list)
    d2: list[np.ndarray] = field(default_factory=list)

    def nearest(self) -> np.ndarray:
        """The NN proposal of every observation: a feature slot, or -1 without candidate."""
        return np.array([c[0] if len(c) else -1 for c in self.candidates], dtype=int)

    def nearest_d2(self) -> np.ndarray:
        """``D²`` of the NN proposal (inf without candidate)."""
        return np.array([d[0] if len(d) else np.inf for d in self.d2])


def individual_compatibility(
    ekf: EKF,
    observations: Observations,
    feature_kind: np.ndarray,
    feature_angle: np.ndarray,
    config: AssociationConfig,
    gate: float | None = None,
    eligible: np.ndarray | None = None,
    feature_angle_var: np.ndarray | None = None,
) -> Gating:
    """Gated candidates of every observation among the map features (paper eq. 12 model).

    A feature is a candidate for an observation when its ``kind`` is the same, its opening
    ``angle`` differs by at most ``max(angle_tolerance, angle_sigmas · σ)`` (σ² the sum of
    both angle variances; ``feature_angle_var`` in slot order), and the squared Mahalanobis
    distance
    of the innovation ``z − (⊖x_r ⊕ f_i)`` with ``S = H P Hᵀ + R`` is below ``gate``
    (default ``chi²(3, gate_probability)``). ``feature_kind``/``feature_angle`` are in slot
    order; ``eligible`` (boolean, slot order) restricts the features considered.
    """
    m = len(observations)
    gating = Gating()
    n = ekf.num_features
    if n == 0 or m == 0:
        gating.candidates = [np.zeros(0, dtype=int) for _ in range(m)]
        gating.d2 = [np.zeros(0) for _ in range(m)]
        return gating
    gate = config.gate() if gate is None else gate
    robot = ekf.robot
    features = ekf.features()
    obs_range = np.hypot(observations.z[:, 0], observations.z[:, 1])
    reach = float(obs_range.max()) + config.candidate_range
    near = np.hypot(features[:, 0] - robot[0], features[:, 1] - robot[1]) <= reach
    if eligible is not None:
        near &= eligible
    slots = np.flatnonzero(near)
    if len(slots) == 0:
        gating.candidates = [np.zeros(0, dtype=int) for _ in range(m)]
        gating.d2 = [np.zeros(0) for _ in range(m)]
        return gating
    z_hat, s_base = ekf.predict_observations(slots)
    innovation = observations.z[:, None, :] - z_hat[None, :, :]  # (m, k, 3)
    innovation[..., 2] = wrap_angle(innovation[..., 2])
    s = s_base[None, :, :, :] + observations.cov[:, None, :, :]  # (m, k, 3, 3)
    d2 = np.einsum("mki,mki->mk", innovation, np.linalg.solve(s, innovation[..., None])[..., 0])
    same_kind = observations.kind[:, None] == feature_kind[slots][None, :]
    angle_var = observations.angle_var[:, None] + (
        0.0 if feature_angle_var is None else feature_angle_var[slots][None, :])
    tolerance = np.maximum(config.angle_tolerance, config.angle_sigmas * np.sqrt(angle_var))
    angle_ok = np.abs(observations.angle[:, None] - feature_angle[slots][None, :]) <= tolerance
    ok = same_kind & angle_ok & (d2 < gate)
    for j in range(m):
        inside = np.flatnonzero(ok[j])
        order = inside[np.argsort(d2[j, inside], kind="stable")]
        gating.candidates.append(slots[order])
        gating.d2.append(d2[j, order])
    return gating


def nearest_neighbour(gating: Gating) -> tuple[np.ndarray, np.ndarray]:
    """Gated NN with at most one observation per feature (docs/method.md step 4).

    Returns ``(assigned, conflict)``: ``assigned (m,)`` the feature slot of every
    observation or -1; ``conflict (m,)`` True where the observation lost its NN feature to
    another observation with a smaller distance (it is then ``rejected``).
    """
    nearest = gating.nearest()
    d2 = gating.nearest_d2()
    assigned = nearest.copy()
    conflict = np.zeros(len(nearest), dtype=bool)
    for slot in np.unique(nearest[nearest >= 0]):
        rivals = np.flatnonzero(nearest == slot)
        if len(rivals) > 1:
            winner = rivals[np.argmin(d2[rivals])]
            losers = rivals[rivals != winner]
            assigned[losers] = -1
            conflict[losers] = True
    return assigned, conflict


def is_distinct(
    ekf: EKF,
    z: np.ndarray,
    cov: np.ndarray,
    config: AssociationConfig,
    radius: float = 3.0,
) -> tuple[bool, int]:
    """Whether the corner ``z`` (robot frame) is distinct from every nearby feature.

    Paper eqs. 13-14, position only (2 DOF; kind and phi ignored): the corner fails when
    its position lies inside ``chi²(2, new_feature_probability)`` of a feature within
    ``radius`` m. Returns ``(distinct, slot of the closest offending feature or -1)``.
    """
    n = ekf.num_features
    if n == 0:
        return True, -1
    robot = ekf.robot
    c, s = np.cos(robot[2]), np.sin(robot[2])
    world = robot[:2] + np.array([c * z[0] - s * z[1], s * z[0] + c * z[1]])
    positions = ekf.features()[:, :2]
    slots = np.flatnonzero(np.hypot(*(positions - world).T) <= radius)
    if len(slots) == 0:
        return True, -1
    d2 = ekf.distinctness(z, cov, slots)
    inside = d2 < config.distinct_gate()
    if not inside.any():
        return True, -1
    return False, int(slots[inside][np.argmin(d2[inside])])
