"""Corners at the intersection of two neighbouring lines, with first-order covariance.

Works in the laser frame (sensor at the origin, which is in free space). A corner joins
wall 1 (the earlier segment in beam order) and wall 2 (the next one). ``u1``, ``u2`` are
the unit directions from the vertex along each wall towards its far end:

* **concave** (a room corner): wall 2 leaves the vertex on the free side of wall 1
  (and vice versa); free space is the wedge between ``u1`` and ``u2``, so
  ``angle = acos(u1 · u2) < pi`` and ``phi`` is the direction of ``u1 + u2``;
* **convex** (a pillar or door edge): each wall leaves on the solid side of the other;
  free space is the reflex wedge, ``angle = 2 pi - acos(u1 · u2) > pi`` and ``phi`` is
  the direction of ``-(u1 + u2)``.

The covariance of ``(x, y, phi)`` is ``J blockdiag(C1, C2) Jᵀ`` with the analytic
Jacobian ``J = d(x, y, phi) / d(rho1, alpha1, rho2, alpha2)``; the two line fits use
disjoint points and are independent.
"""

from __future__ import annotations

import numpy as np

from segmentation._angles import wrap_angle


def intersect(rho1: np.ndarray, alpha1: np.ndarray, rho2: np.ndarray,
              alpha2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of line pairs and their Jacobians.

    Args:
        rho1, alpha1, rho2, alpha2: ``(M,)`` the two lines, m and rad.

    Returns:
        ``vertex (M, 2)`` m, and ``d vertex / d(rho1, alpha1, rho2, alpha2)`` ``(M, 2, 4)``.
        Parallel lines give non-finite values.
    """
    c1, s1, c2, s2 = np.cos(alpha1), np.sin(alpha1), np.cos(alpha2), np.sin(alpha2)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / (c1 * s2 - s1 * c2)
        # A = [[c1, s1], [c2, s2]], A^-1 = [[s2, -s1], [-c2, c1]] / det
        x = (s2 * rho1 - s1 * rho2) * inv_det
        y = (c1 * rho2 - c2 * rho1) * inv_det
        # A v = b: dv = A^-1 (db - dA v), and the k-th row of dA v is (t_k · v) d alpha_k
        # with t_k = (-sin alpha_k, cos alpha_k).
        t1v = -s1 * x + c1 * y
        t2v = -s2 * x + c2 * y
        jac = np.empty((len(x), 2, 4))
        jac[:, 0, 0] = s2 * inv_det
        jac[:, 1, 0] = -c2 * inv_det
        jac[:, 0, 2] = -s1 * inv_det
        jac[:, 1, 2] = c1 * inv_det
        jac[:, :, 1] = -jac[:, :, 0] * t1v[:, None]
        jac[:, :, 3] = -jac[:, :, 2] * t2v[:, None]
    vertex = np.empty((len(x), 2))
    vertex[:, 0] = x
    vertex[:, 1] = y
    return vertex, jac


def corner_jacobian(rho1: np.ndarray, alpha1: np.ndarray, rho2: np.ndarray,
                    alpha2: np.ndarray) -> np.ndarray:
    """``d(x, y, phi) / d(rho1, alpha1, rho2, alpha2)`` ``(M, 3, 4)`` of corners.

    ``phi`` is the direction of ``±(u1 + u2)`` with ``u_k = ±(-sin alpha_k, cos alpha_k)``
    of fixed sign near the estimate, so it turns by the mean of the two lines' turns.
    """
    return _with_phi_row(intersect(rho1, alpha1, rho2, alpha2)[1])


def _with_phi_row(jac_vertex: np.ndarray) -> np.ndarray:
    jac = np.zeros((len(jac_vertex), 3, 4))
    jac[:, :2, :] = jac_vertex
    jac[:, 2, 1] = 0.5
    jac[:, 2, 3] = 0.5
    return jac


def corners_from_lines(
    rho: np.ndarray,
    alpha: np.ndarray,
    cov: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    pairs: np.ndarray,
    min_angle: float,
    max_angle: float,
    max_gap: float,
) -> dict[str, np.ndarray]:
    """Corners of candidate pairs of neighbouring segments (laser frame).

    Args:
        rho, alpha: ``(K,)`` lines of the segments, m, rad; ``cov (K, 2, 2)`` their
            covariance.
        start, end: ``(K, 2)`` end points of each segment in beam order, m; ``end`` of
            wall 1 and ``start`` of wall 2 face the corner.
        pairs: ``(P, 2)`` segment indices ``(wall 1, wall 2)`` of the candidates.
        min_angle, max_angle: band (rad) of the angle between the two walls.
        max_gap: largest distance (m) from the vertex to the facing end of either wall.

    Returns:
        A dict of ``xy (M, 2)``, ``phi (M,)``, ``cov (M, 3, 3)``, ``convex (M,)`` bool,
        ``angle (M,)`` and ``pairs (M, 2)``, for the candidates that form a corner.
    """
    i, j = pairs[:, 0], pairs[:, 1]
    vertex, jac_vertex = intersect(rho[i], alpha[i], rho[j], alpha[j])
    c1, s1, c2, s2 = np.cos(alpha[i]), np.sin(alpha[i]), np.cos(alpha[j]), np.sin(alpha[j])
    with np.errstate(invalid="ignore"):
        # u_k: along wall k from the vertex towards its far end (t_k = (-s_k, c_k))
        far1, far2 = start[i] - vertex, end[j] - vertex
        sign1 = np.sign(-s1 * far1[:, 0] + c1 * far1[:, 1])
        sign2 = np.sign(-s2 * far2[:, 0] + c2 * far2[:, 1])
        u1x, u1y = -s1 * sign1, c1 * sign1
        u2x, u2y = -s2 * sign2, c2 * sign2
        between = np.arccos(np.clip(u1x * u2x + u1y * u2y, -1.0, 1.0))
        # The sensor side of line k is -n_k: a wall bending towards it is concave.
        side1 = c1 * u2x + s1 * u2y
        side2 = c2 * u1x + s2 * u1y
        gap1 = np.hypot(vertex[:, 0] - end[i, 0], vertex[:, 1] - end[i, 1])
        gap2 = np.hypot(vertex[:, 0] - start[j, 0], vertex[:, 1] - start[j, 1])
        concave = (side1 < 0) & (side2 < 0)
        convex = (side1 > 0) & (side2 > 0)
        ok = ((concave | convex) & (between >= min_angle) & (between <= max_angle)
              & (gap1 <= max_gap) & (gap2 <= max_gap))
    vertex, jac = vertex[ok], _with_phi_row(jac_vertex[ok])
    convex, between, i, j = convex[ok], between[ok], i[ok], j[ok]
    flip = np.where(convex, -1.0, 1.0)
    phi = np.arctan2(flip * (u1y[ok] + u2y[ok]), flip * (u1x[ok] + u2x[ok]))
    phi = np.asarray(wrap_angle(phi), dtype=float).reshape(-1)
    angle = np.where(convex, 2.0 * np.pi - between, between)
    lines_cov = np.zeros((len(i), 4, 4))
    lines_cov[:, :2, :2] = cov[i]
    lines_cov[:, 2:, 2:] = cov[j]
    corner_cov = jac @ lines_cov @ jac.transpose(0, 2, 1)
    corner_cov = 0.5 * (corner_cov + corner_cov.transpose(0, 2, 1))
    return {"xy": vertex, "phi": phi, "cov": corner_cov, "convex": convex, "angle": angle,
            "pairs": np.stack((i, j), axis=1)}
