"""A 2D pose graph: keyframe poses joined by relative-pose edges, solved by GTSAM's
Levenberg-Marquardt with a robust kernel on the loop edges (the loop closer's own graph,
used when the run has no factor-graph back end: ``backend.kind = "ekf"``).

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

import gtsam
import numpy as np

from vorslam.factors import KERNELS, between_noise
from vorslam.geometry import relative, relative_jacobians

ODOMETRY = 0
LOOP = 1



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
        """Levenberg-Marquardt (GTSAM, QR) over the edges, the loop edges robust when
        ``robust``; node 0 held by a tight prior (the gauge)."""
        if self._n <= 1 or len(edges["i"]) == 0:
            return poses, 0, True
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*poses[0]),
                                         gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
        for i, j, z, info, kind in zip(edges["i"], edges["j"], edges["z"], edges["info"],
                                       edges["kind"], strict=True):
            kernel = self.kernel if robust and kind == LOOP else "none"
            noise = between_noise(z, np.linalg.inv(info), kernel, self.kernel_scale)
            graph.add(gtsam.BetweenFactorPose2(int(i), int(j), gtsam.Pose2(*z), noise))
        values = gtsam.Values()
        for node, pose in enumerate(poses):
            values.insert(node, gtsam.Pose2(*map(float, pose)))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setAbsoluteErrorTol(0.0)
        params.setRelativeErrorTol(tolerance**2)
        params.setLinearSolverType("MULTIFRONTAL_QR")
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = optimizer.optimize()
        solved = np.array([[result.atPose2(n).x(), result.atPose2(n).y(),
                            result.atPose2(n).theta()] for n in range(self._n)])
        iterations = int(optimizer.iterations())
        return solved, iterations, iterations < max_iterations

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
