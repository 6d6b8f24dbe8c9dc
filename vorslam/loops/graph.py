"""A 2D pose graph: keyframe poses joined by relative-pose edges, solved by sparse
Gauss-Newton (Levenberg-Marquardt safeguarded) with a robust kernel on the loop edges.

Nodes are world-frame poses ``(x, y, theta)`` (m, rad). An edge ``(i, j, z, Σ)`` measures
the pose of node ``j`` in the frame of node ``i``: ``z ≈ ⊖x_i ⊕ x_j``. Its residual is

    e_ij = ⊖z ⊕ (⊖x_i ⊕ x_j)            (3,), zero when the edge is met exactly,

weighted by the information ``Σ⁻¹``. The first node is held fixed (the gauge). Odometry
edges enter the cost in plain least squares; loop edges, which may be wrong, through a
robust kernel of their squared Mahalanobis residual ``s = eᵀ Σ⁻¹ e`` (iteratively
reweighted least squares):

- ``"dcs"``: dynamic covariance scaling (Agarwal et al. 2013), the closed form of
  switchable constraints: the information is scaled by ``w = min(1, 2Φ / (Φ + s))²``;
- ``"cauchy"``: ``w = 1 / (1 + s / c²)``;
- ``"huber"``: ``w = min(1, c / sqrt(s))``;
- ``"none"``: plain least squares.

A robust kernel cannot tell a right loop from a wrong one while both carry the full drift
of the loop as residual (at the odometry estimate every right loop is an "outlier"), so
:meth:`PoseGraph.optimize` first solves the plain least-squares problem from the current
estimate and then, from that solution, the robust one: a right loop agrees with the chain
and the other loops and keeps a small residual, a wrong one stands out and is switched off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from vorslam.geometry import relative, relative_jacobians, wrap_angle

ODOMETRY = 0
LOOP = 1

KERNELS = ("none", "huber", "cauchy", "dcs")


def edge_residuals(poses_i: np.ndarray, poses_j: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Residuals ``(E, 3)`` ``⊖z ⊕ (⊖x_i ⊕ x_j)`` of edges with world poses ``(E, 3)`` of
    their two nodes and measurements ``z`` ``(E, 3)`` (node j in node i's frame)."""
    return relative(measured, relative(poses_i, poses_j)).reshape(-1, 3)


def edge_jacobians(poses_i: np.ndarray, poses_j: np.ndarray, measured: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(E, 3, 3)`` of :func:`edge_residuals` w.r.t. ``x_i`` and ``x_j``."""
    between = relative(poses_i, poses_j)
    d_between_i, d_between_j = relative_jacobians(poses_i, poses_j)
    _, d_residual = relative_jacobians(measured, between)
    return (np.einsum("...ab,...bc->...ac", d_residual, d_between_i).reshape(-1, 3, 3),
            np.einsum("...ab,...bc->...ac", d_residual, d_between_j).reshape(-1, 3, 3))


def kernel_weights(squared: np.ndarray, kernel: str, scale: float) -> np.ndarray:
    """IRLS weights ``(E,)`` of squared Mahalanobis residuals ``(E,)`` for a robust kernel.

    ``scale`` is Φ for ``"dcs"`` and ``c`` (in sigmas) for ``"cauchy"`` and ``"huber"``.
    """
    squared = np.maximum(np.asarray(squared, dtype=float), 0.0)
    if kernel == "none":
        return np.ones_like(squared)
    if kernel == "dcs":
        return np.minimum(1.0, 2.0 * scale / (scale + squared)) ** 2
    if kernel == "cauchy":
        return 1.0 / (1.0 + squared / scale**2)
    if kernel == "huber":
        with np.errstate(divide="ignore"):
            return np.minimum(1.0, scale / np.sqrt(squared))
    raise ValueError(f"unknown robust kernel {kernel!r}; kernels: {', '.join(KERNELS)}")


@dataclass(frozen=True)
class OptimizationResult:
    """The outcome of :meth:`PoseGraph.optimize`.

    Attributes:
        iterations: Gauss-Newton iterations run (both phases).
        initial_cost: robust cost before, final_cost: after (sum of weighted squared
            Mahalanobis residuals; the kernel's weights at the final estimate).
        converged: the last step was below the tolerance.
        loop_chi2: ``(L,)`` squared Mahalanobis residuals of the loop edges at the end.
        loop_weights: ``(L,)`` their robust weights at the end (1 = fully trusted).
    """

    iterations: int
    initial_cost: float
    final_cost: float
    converged: bool
    loop_chi2: np.ndarray
    loop_weights: np.ndarray


class _HessianPattern:
    """The sparsity of ``H`` ``(3F, 3F)`` and ``g`` ``(3F,)`` of the edges ``(i, j)`` over the
    ``F`` free nodes (node 0 is the gauge), found once per solve: each Gauss-Newton
    iteration only sums the edges' blocks into it."""

    def __init__(self, i: np.ndarray, j: np.ndarray, n_free: int) -> None:
        self.size = 3 * n_free
        rows, cols, keeps = [], [], []
        for a_nodes, b_nodes in ((i, i), (i, j), (j, i), (j, j)):
            keep = (a_nodes > 0) & (b_nodes > 0)
            rr = 3 * (a_nodes[keep] - 1)[:, None, None] + np.arange(3)[None, :, None]
            cc = 3 * (b_nodes[keep] - 1)[:, None, None] + np.arange(3)[None, None, :]
            rows.append(np.broadcast_to(rr, (len(rr), 3, 3)).ravel())
            cols.append(np.broadcast_to(cc, (len(cc), 3, 3)).ravel())
            keeps.append(keep)
        self._keeps = keeps
        rows_all, cols_all = np.concatenate(rows), np.concatenate(cols)
        # Row-major unique entries: CSR order, which for a symmetric matrix is also its CSC.
        entries, self._slot = np.unique(rows_all * self.size + cols_all, return_inverse=True)
        self._indices = (entries % self.size).astype(np.int32)
        counts = np.bincount(entries // self.size, minlength=self.size)
        self._indptr = np.concatenate(([0], np.cumsum(counts))).astype(np.int32)
        self._entries = len(entries)
        self._g_index = [(3 * (nodes[nodes > 0] - 1))[:, None] + np.arange(3)
                         for nodes in (i, j)]
        self._g_keep = [i > 0, j > 0]

    def matrix(self, h_ii: np.ndarray, h_ij: np.ndarray, h_jj: np.ndarray
               ) -> scipy.sparse.csc_matrix:
        """``H`` from the per-edge blocks ``(E, 3, 3)`` (``h_ji = h_ijᵀ``)."""
        blocks = (h_ii, h_ij, np.transpose(h_ij, (0, 2, 1)), h_jj)
        values = np.concatenate([block[keep].ravel()
                                 for block, keep in zip(blocks, self._keeps, strict=True)])
        data = np.bincount(self._slot, weights=values, minlength=self._entries)
        return scipy.sparse.csc_matrix((data, self._indices, self._indptr),
                                       shape=(self.size, self.size))

    def gradient(self, g_i: np.ndarray, g_j: np.ndarray) -> np.ndarray:
        """``g`` from the per-edge parts ``(E, 3)`` of the two nodes."""
        out = np.zeros(self.size)
        for index, keep, part in zip(self._g_index, self._g_keep, (g_i, g_j), strict=True):
            np.add.at(out, index, part[keep])
        return out


class PoseGraph:
    """Poses ``(N, 3)`` and relative-pose edges; see the module docstring.

    Args:
        kernel: robust kernel of the loop edges (:data:`KERNELS`).
        kernel_scale: its scale (Φ for ``dcs``, c in sigmas otherwise).
    """

    def __init__(self, kernel: str = "dcs", kernel_scale: float = 1.0) -> None:
        if kernel not in KERNELS:
            raise ValueError(f"unknown robust kernel {kernel!r}; kernels: {', '.join(KERNELS)}")
        self.kernel = kernel
        self.kernel_scale = float(kernel_scale)
        self._poses = np.zeros((0, 3))
        self._n = 0
        self.edge_i: list[int] = []
        self.edge_j: list[int] = []
        self.edge_z: list[np.ndarray] = []
        self.edge_info: list[np.ndarray] = []
        self.edge_kind: list[int] = []
        self.edge_active: list[bool] = []

    # ------------------------------------------------------------------ building

    @property
    def num_nodes(self) -> int:
        """Number of nodes."""
        return self._n

    @property
    def num_edges(self) -> int:
        """Number of edges (active or not)."""
        return len(self.edge_i)

    @property
    def poses(self) -> np.ndarray:
        """``(N, 3)`` node poses, world frame (a view; do not write)."""
        return self._poses[: self._n]

    def add_node(self, pose_world: np.ndarray) -> int:
        """Add a node at ``pose_world`` ``(3,)``; returns its index."""
        if self._n == len(self._poses):
            grown = np.zeros((max(16, 2 * len(self._poses)), 3))
            grown[: self._n] = self._poses[: self._n]
            self._poses = grown
        self._poses[self._n] = np.asarray(pose_world, dtype=float).reshape(3)
        self._n += 1
        return self._n - 1

    def set_pose(self, node: int, pose_world: np.ndarray) -> None:
        """Move node ``node`` to ``pose_world`` ``(3,)``."""
        self._poses[node] = np.asarray(pose_world, dtype=float).reshape(3)

    def add_edge(self, i: int, j: int, measured: np.ndarray, covariance: np.ndarray,
                 kind: int = ODOMETRY) -> int:
        """Add the edge ``z ≈ ⊖x_i ⊕ x_j`` with ``(3, 3)`` SPD covariance; returns its index."""
        if not (0 <= i < self._n and 0 <= j < self._n) or i == j:
            raise ValueError(f"edge ({i}, {j}) needs two distinct existing nodes")
        covariance = np.asarray(covariance, dtype=float).reshape(3, 3)
        covariance = 0.5 * (covariance + covariance.T)
        info = np.linalg.inv(covariance)
        np.linalg.cholesky(info)  # raises LinAlgError unless SPD
        self.edge_i.append(int(i))
        self.edge_j.append(int(j))
        self.edge_z.append(np.asarray(measured, dtype=float).reshape(3).copy())
        self.edge_info.append(0.5 * (info + info.T))
        self.edge_kind.append(int(kind))
        self.edge_active.append(True)
        return len(self.edge_i) - 1

    def edge_arrays(self, active_only: bool = True) -> dict[str, np.ndarray]:
        """The edges as arrays ``i, j (E,)``, ``z (E, 3)``, ``info (E, 3, 3)``, ``kind (E,)``,
        ``index (E,)`` (their edge numbers)."""
        index = np.arange(self.num_edges)
        if active_only:
            index = index[np.asarray(self.edge_active, dtype=bool)] if len(index) else index
        take = index.tolist()
        return {
            "i": np.array([self.edge_i[k] for k in take], dtype=np.intp),
            "j": np.array([self.edge_j[k] for k in take], dtype=np.intp),
            "z": np.array([self.edge_z[k] for k in take]).reshape(-1, 3),
            "info": np.array([self.edge_info[k] for k in take]).reshape(-1, 3, 3),
            "kind": np.array([self.edge_kind[k] for k in take], dtype=np.intp),
            "index": index,
        }

    # ------------------------------------------------------------------ solving

    def chi2(self, poses: np.ndarray | None = None) -> np.ndarray:
        """Squared Mahalanobis residuals ``(E_active,)`` of the active edges."""
        poses = self.poses if poses is None else poses
        edges = self.edge_arrays()
        residual = edge_residuals(poses[edges["i"]], poses[edges["j"]], edges["z"])
        return np.einsum("ea,eab,eb->e", residual, edges["info"], residual)

    def _weights(self, squared: np.ndarray, kind: np.ndarray, robust: bool) -> np.ndarray:
        weights = np.ones(len(squared))
        if robust:
            loop = kind == LOOP
            weights[loop] = kernel_weights(squared[loop], self.kernel, self.kernel_scale)
        return weights

    def _solve(self, poses: np.ndarray, edges: dict[str, np.ndarray], robust: bool,
               max_iterations: int, tolerance: float) -> tuple[np.ndarray, int, bool]:
        """Levenberg-Marquardt safeguarded Gauss-Newton with IRLS weights; node 0 fixed."""
        n_free = self._n - 1
        if n_free <= 0 or len(edges["i"]) == 0:
            return poses, 0, True
        i, j, z, info, kind = edges["i"], edges["j"], edges["z"], edges["info"], edges["kind"]
        damping = 0.0
        converged = False
        iterations = 0

        def cost_of(p: np.ndarray, weights: np.ndarray | None = None) -> tuple[float, np.ndarray]:
            r = edge_residuals(p[i], p[j], z)
            sq = np.einsum("ea,eab,eb->e", r, info, r)
            w = self._weights(sq, kind, robust) if weights is None else weights
            return float(np.sum(w * sq)), sq

        pattern = _HessianPattern(i, j, n_free)
        for iterations in range(1, max_iterations + 1):  # noqa: B007 - reported
            residual = edge_residuals(poses[i], poses[j], z)
            squared = np.einsum("ea,eab,eb->e", residual, info, residual)
            weights = self._weights(squared, kind, robust)
            cost = float(np.sum(weights * squared))
            jac_i, jac_j = edge_jacobians(poses[i], poses[j], z)
            w_info = info * weights[:, None, None]
            # Blocks of H = Σ Jᵀ W J and g = Σ Jᵀ W e per edge (stacked matmul: einsum
            # with three operands is several times slower here); node 0 is the gauge.
            jt_w_i = np.matmul(np.transpose(jac_i, (0, 2, 1)), w_info)
            jt_w_j = np.matmul(np.transpose(jac_j, (0, 2, 1)), w_info)
            hessian = pattern.matrix(np.matmul(jt_w_i, jac_i), np.matmul(jt_w_i, jac_j),
                                     np.matmul(jt_w_j, jac_j))
            gradient = pattern.gradient(np.matmul(jt_w_i, residual[:, :, None])[:, :, 0],
                                        np.matmul(jt_w_j, residual[:, :, None])[:, :, 0])
            diagonal = hessian.diagonal()
            step_taken = False
            for _ in range(8):
                system = hessian
                if damping > 0.0:
                    system = hessian + scipy.sparse.diags(damping * np.maximum(diagonal, 1e-9))
                # H is symmetric: a minimum-degree ordering of H + Hᵀ fills in less than
                # SuperLU's default (COLAMD of HᵀH's pattern) and factors faster.
                step = scipy.sparse.linalg.spsolve(system.tocsc(), -gradient,
                                                   permc_spec="MMD_AT_PLUS_A")
                if not np.all(np.isfinite(step)):
                    damping = max(1e-4, 10.0 * damping)
                    continue
                candidate = poses.copy()
                candidate[1:] += step.reshape(-1, 3)
                candidate[1:, 2] = wrap_angle(candidate[1:, 2])
                # The IRLS step minimises the cost with the weights held; judge it so.
                new_cost, _ = cost_of(candidate, weights)
                if new_cost <= cost * (1.0 + 1e-12) or np.max(np.abs(step)) < tolerance:
                    poses = candidate
                    damping = 0.0 if damping <= 1e-4 else 0.1 * damping
                    step_taken = True
                    break
                damping = max(1e-4, 10.0 * damping)
            if not step_taken:
                converged = True  # no descent left: a (local) minimum
                break
            if np.max(np.abs(step)) < tolerance:
                converged = True
                break
        return poses, iterations, converged

    def optimize(self, max_iterations: int = 30, tolerance: float = 1e-6,
                 robust: bool = True) -> OptimizationResult:
        """Adjust the node poses (node 0 fixed) to minimise the edge cost.

        Plain least squares from the current poses first; then, if ``robust`` and the
        kernel is not ``"none"``, the robust problem from that solution (see the module
        docstring). ``tolerance`` bounds the last step (m and rad).
        """
        edges = self.edge_arrays()
        poses = self.poses.copy()
        squared0 = self.chi2(poses)
        weights0 = self._weights(squared0, edges["kind"], robust)
        initial_cost = float(np.sum(weights0 * squared0))
        poses, it_ls, converged = self._solve(poses, edges, False, max_iterations, tolerance)
        iterations = it_ls
        if robust and self.kernel != "none" and np.any(edges["kind"] == LOOP):
            poses, it_robust, converged = self._solve(poses, edges, True, max_iterations,
                                                      tolerance)
            iterations += it_robust
        self._poses[: self._n] = poses
        squared = self.chi2(poses)
        weights = self._weights(squared, edges["kind"], robust)
        loop = edges["kind"] == LOOP
        return OptimizationResult(iterations=iterations, initial_cost=initial_cost,
                                  final_cost=float(np.sum(weights * squared)),
                                  converged=converged, loop_chi2=squared[loop],
                                  loop_weights=weights[loop])

    def deactivate(self, edge: int) -> None:
        """Take edge ``edge`` out of the cost (kept for the record)."""
        self.edge_active[edge] = False

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, np.ndarray]:
        """Plain numpy arrays that :meth:`from_state_dict` reads back."""
        edges = self.edge_arrays(active_only=False)
        return {
            "graph_poses": self.poses.copy(),
            "graph_edge_i": edges["i"], "graph_edge_j": edges["j"],
            "graph_edge_z": edges["z"], "graph_edge_info": edges["info"],
            "graph_edge_kind": edges["kind"],
            "graph_edge_active": np.array(self.edge_active, dtype=bool),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray], kernel: str = "dcs",
                        kernel_scale: float = 1.0) -> PoseGraph:
        """The graph saved by :meth:`state_dict`."""
        graph = cls(kernel, kernel_scale)
        for pose in np.asarray(state["graph_poses"], dtype=float).reshape(-1, 3):
            graph.add_node(pose)
        for k in range(len(state["graph_edge_i"])):
            graph.edge_i.append(int(state["graph_edge_i"][k]))
            graph.edge_j.append(int(state["graph_edge_j"][k]))
            graph.edge_z.append(np.array(state["graph_edge_z"][k], dtype=float))
            graph.edge_info.append(np.array(state["graph_edge_info"][k], dtype=float))
            graph.edge_kind.append(int(state["graph_edge_kind"][k]))
            graph.edge_active.append(bool(state["graph_edge_active"][k]))
        return graph
