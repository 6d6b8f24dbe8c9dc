"""The few SE(2) helpers ``scanmatch`` needs (a leaf package keeps its own: docs/method.md
section 4).

Poses are ``(3,)`` arrays ``(x, y, theta)`` in metres and radians; ``a ⊕ b`` expresses pose
``b`` (given in frame ``a``) in ``a``'s parent frame. Angles are wrapped to ``(-pi, pi]``
by :func:`wrap_angle`, the one angle helper of this package (same formula as
``vorslam.geometry.wrap_angle``).
"""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (rad) to ``(-pi, pi]``; works elementwise on arrays."""
    wrapped = angle - TWO_PI * np.ceil((np.asarray(angle) - np.pi) / TWO_PI)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


def rotation(theta: float) -> np.ndarray:
    """The ``(2, 2)`` rotation matrix of angle ``theta`` (rad)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` given in frame ``pose`` expressed in the pose's parent frame."""
    points = np.asarray(points, dtype=float)
    return points @ rotation(pose[2]).T + np.asarray(pose[:2], dtype=float)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊕ b`` for single poses ``(3,)``."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1],
                     wrap_angle(a[2] + b[2])])


def inverse(a: np.ndarray) -> np.ndarray:
    """``⊖a`` for a single pose ``(3,)``."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap_angle(-a[2])])


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``⊖a ⊕ b``: pose ``b`` expressed in frame ``a``."""
    return compose(inverse(a), b)


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """The ``(4, 4)`` homogeneous 3D transform of a planar pose (z = 0, no roll or pitch)."""
    matrix = np.eye(4)
    matrix[:2, :2] = rotation(pose[2])
    matrix[:2, 3] = pose[:2]
    return matrix


def pose_from_matrix(matrix: np.ndarray) -> np.ndarray:
    """The planar pose ``(3,)`` of a ``(4, 4)`` transform (its projection onto SE(2))."""
    return np.array([matrix[0, 3], matrix[1, 3],
                     float(np.arctan2(matrix[1, 0], matrix[0, 0]))])
