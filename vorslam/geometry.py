"""SE(2) geometry: poses ``(x, y, theta)`` in metres and radians, with Jacobians.

Notation of docs/method.md section 2: ``a ⊕ b`` composes poses (``b`` expressed in frame ``a``),
``⊖a`` inverts. Every function accepts a single pose ``(3,)`` or a stack ``(..., 3)``
and broadcasts; Jacobians are returned for single poses as ``(3, 3)`` arrays (stacked
inputs give ``(..., 3, 3)``). Angles are wrapped to ``(-pi, pi]`` by :func:`wrap_angle`.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (rad) to ``(-pi, pi]``; works elementwise on arrays."""
    if isinstance(angle, float) and math.isfinite(angle):  # the same arithmetic on scalars
        return float(angle - TWO_PI * math.ceil((angle - math.pi) / TWO_PI))
    wrapped = angle - TWO_PI * np.ceil((np.asarray(angle) - np.pi) / TWO_PI)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊕ b``: pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape == b.shape == (3,):
        # One pose with another, the per-scan case (~10⁵ calls on a long log): the same
        # arithmetic on scalars, without the broadcasting and stacking of arrays.
        ax, ay, ath = a.tolist()
        bx, by, bth = b.tolist()
        c, s = float(np.cos(ath)), float(np.sin(ath))
        return np.array([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(ath + bth)])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    th = wrap_angle(a[..., 2] + b[..., 2])
    return np.stack(np.broadcast_arrays(x, y, th), axis=-1)


def compose_jacobians(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(J1, J2)`` of ``a ⊕ b`` with respect to ``a`` and ``b``, each ``(..., 3, 3)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape == b.shape == (3,):
        # Single poses (~10⁵ calls per 1000 scans in the loop closer's propagation): the
        # array code's arithmetic on scalars (tested bit-identical).
        _, _, ath = a.tolist()
        bx, by, _ = b.tolist()
        c, s = float(np.cos(ath)), float(np.sin(ath))
        return (np.array([[1.0, 0.0, -s * bx - c * by], [0.0, 1.0, c * bx - s * by],
                          [0.0, 0.0, 1.0]]),
                np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
    shape = np.broadcast_shapes(a.shape, b.shape)[:-1]
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    j1 = np.zeros(shape + (3, 3))
    j1[..., 0, 0] = 1.0
    j1[..., 1, 1] = 1.0
    j1[..., 2, 2] = 1.0
    j1[..., 0, 2] = -s * b[..., 0] - c * b[..., 1]
    j1[..., 1, 2] = c * b[..., 0] - s * b[..., 1]
    j2 = np.zeros(shape + (3, 3))
    j2[..., 0, 0] = c
    j2[..., 0, 1] = -s
    j2[..., 1, 0] = s
    j2[..., 1, 1] = c
    j2[..., 2, 2] = 1.0
    return j1, j2


def compose_with_covariance(a: np.ndarray, cov_a: np.ndarray, b: np.ndarray,
                            cov_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a ⊕ b`` ``(3,)`` and its first-order covariance ``(3, 3)``, ``a`` and ``b``
    independent with covariances ``cov_a`` and ``cov_b`` (``b`` in ``a``'s frame)."""
    jac_a, jac_b = compose_jacobians(a, b)
    return compose(a, b), jac_a @ cov_a @ jac_a.T + jac_b @ cov_b @ jac_b.T


def inverse(a: np.ndarray) -> np.ndarray:
    """``⊖a``: the inverse pose, so that ``a ⊕ ⊖a = 0``."""
    a = np.asarray(a, dtype=float)
    if a.shape == (3,):  # a single pose: the same arithmetic on scalars, as in compose
        ax, ay, ath = a.tolist()
        c, s = float(np.cos(ath)), float(np.sin(ath))
        # The heading wrapped as wrap_angle wraps arrays (np.ceil keeps the sign of a zero,
        # math.ceil does not: wrap_angle(-0.0) is -0.0 on a float, 0.0 on an array).
        th = -ath
        if math.isfinite(th):
            th = float(th - TWO_PI * np.ceil((th - np.pi) / TWO_PI))
        else:
            th = float(wrap_angle(np.asarray(th)))
        return np.array([-c * ax - s * ay, s * ax - c * ay, th])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    th = wrap_angle(-a[..., 2])
    return np.stack(np.broadcast_arrays(x, y, th), axis=-1)


def inverse_jacobian(a: np.ndarray) -> np.ndarray:
    """Jacobian of ``⊖a`` with respect to ``a``, ``(..., 3, 3)``."""
    a = np.asarray(a, dtype=float)
    if a.shape == (3,):  # a single pose: the array code's arithmetic on scalars
        ax, ay, ath = a.tolist()
        c, s = float(np.cos(ath)), float(np.sin(ath))
        return np.array([[-c, -s, s * ax - c * ay], [s, -c, c * ax + s * ay],
                         [0.0, 0.0, -1.0]])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    j = np.zeros(a.shape[:-1] + (3, 3))
    j[..., 0, 0] = -c
    j[..., 0, 1] = -s
    j[..., 0, 2] = s * a[..., 0] - c * a[..., 1]
    j[..., 1, 0] = s
    j[..., 1, 1] = -c
    j[..., 1, 2] = c * a[..., 0] + s * a[..., 1]
    j[..., 2, 2] = -1.0
    return j


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``⊖a ⊕ b``: pose ``b`` expressed in frame ``a`` (paper eq. 12: ``a = x_r``, ``b = f_i``)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape == b.shape == (3,):
        # The single-pose case, as in compose.
        ax, ay, ath = a.tolist()
        bx, by, bth = b.tolist()
        c, s = float(np.cos(ath)), float(np.sin(ath))
        dx, dy = bx - ax, by - ay
        return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(bth - ath)])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    x = c * dx + s * dy
    y = -s * dx + c * dy
    th = wrap_angle(b[..., 2] - a[..., 2])
    return np.stack(np.broadcast_arrays(x, y, th), axis=-1)


def relative_jacobians(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(Ja, Jb)`` of ``⊖a ⊕ b`` w.r.t. ``a`` and ``b``, each ``(..., 3, 3)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape == b.shape == (3,):  # single poses: the array code's arithmetic on scalars
        ax, ay, ath = a.tolist()
        bx, by, _ = b.tolist()
        c, s = float(np.cos(ath)), float(np.sin(ath))
        dx, dy = bx - ax, by - ay
        return (np.array([[-c, -s, -s * dx + c * dy], [s, -c, -c * dx - s * dy],
                          [0.0, 0.0, -1.0]]),
                np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]))
    shape = np.broadcast_shapes(a.shape, b.shape)[:-1]
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    ja = np.zeros(shape + (3, 3))
    ja[..., 0, 0] = -c
    ja[..., 0, 1] = -s
    ja[..., 0, 2] = -s * dx + c * dy
    ja[..., 1, 0] = s
    ja[..., 1, 1] = -c
    ja[..., 1, 2] = -c * dx - s * dy
    ja[..., 2, 2] = -1.0
    jb = np.zeros(shape + (3, 3))
    jb[..., 0, 0] = c
    jb[..., 0, 1] = s
    jb[..., 1, 0] = -s
    jb[..., 1, 1] = c
    jb[..., 2, 2] = 1.0
    return ja, jb


def rotation(theta: float) -> np.ndarray:
    """The ``(2, 2)`` rotation matrix of angle ``theta`` (rad)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``pose ⊕ p`` for ``(N, 2)`` points given in the frame ``pose``; returns ``(N, 2)``."""
    pose = np.asarray(pose, dtype=float)
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    out = np.empty_like(points)
    out[:, 0] = pose[0] + c * points[:, 0] - s * points[:, 1]
    out[:, 1] = pose[1] + s * points[:, 0] + c * points[:, 1]
    return out


def inverse_transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``⊖pose ⊕ p``: ``(N, 2)`` points given in the parent frame, expressed in frame ``pose``."""
    pose = np.asarray(pose, dtype=float)
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx = points[:, 0] - pose[0]
    dy = points[:, 1] - pose[1]
    out = np.empty_like(points)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    return out


def transform_points_jacobians(
    pose: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of ``pose ⊕ p``: ``(N, 2, 3)`` w.r.t. the pose and ``(2, 2)`` w.r.t. each point."""
    pose = np.asarray(pose, dtype=float)
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    j_pose = np.zeros((len(points), 2, 3))
    j_pose[:, 0, 0] = 1.0
    j_pose[:, 1, 1] = 1.0
    j_pose[:, 0, 2] = -s * points[:, 0] - c * points[:, 1]
    j_pose[:, 1, 2] = c * points[:, 0] - s * points[:, 1]
    return j_pose, rotation(pose[2])


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """The ``(3, 3)`` homogeneous matrix of a pose."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([[c, -s, pose[0]], [s, c, pose[1]], [0.0, 0.0, 1.0]])


def matrix_to_pose(matrix: np.ndarray) -> np.ndarray:
    """The pose ``(3,)`` of a ``(3, 3)`` homogeneous matrix."""
    return np.array([matrix[0, 2], matrix[1, 2], np.arctan2(matrix[1, 0], matrix[0, 0])])


def yaw_to_quaternion(theta: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` as ``(qx, qy, qz, qw)`` of rotations by ``theta`` about z."""
    theta = np.asarray(theta, dtype=float)
    half = 0.5 * theta
    zeros = np.zeros_like(half)
    return np.stack((zeros, zeros, np.sin(half), np.cos(half)), axis=-1)


def quaternion_to_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw angles (rad) of quaternions ``(..., 4)`` given as ``(qx, qy, qz, qw)``."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
