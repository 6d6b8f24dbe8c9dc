"""Pose graph of the loop closer: edge Jacobians, loop correction, robustness to a wrong loop."""

from __future__ import annotations

import numpy as np
import pytest

from vorslam.geometry import compose, relative, wrap_angle
from vorslam.loops.graph import (
    KERNELS,
    LOOP,
    PoseGraph,
    edge_jacobians,
    edge_residuals,
    kernel_weights,
)

ODOMETRY_COV = np.diag([0.02**2, 0.02**2, np.radians(1.0) ** 2])
LOOP_COV = np.diag([0.01**2, 0.01**2, np.radians(0.3) ** 2])


def square_truth(side: int = 10, laps: int = 1) -> np.ndarray:
    """``(4·side·laps + 1, 3)`` poses 1 m apart around a side × side m square."""
    poses = [np.zeros(3)]
    for _ in range(laps * 4):
        for k in range(side):
            step = np.array([1.0, 0.0, np.pi / 2 if k == side - 1 else 0.0])
            poses.append(compose(poses[-1], step))
    return np.array(poses)


def drifted_chain(truth: np.ndarray, rng: np.random.Generator,
                  heading_bias: float = np.radians(0.6)) -> np.ndarray:
    """Odometry measurements ``(N-1, 3)``: the true steps with noise and a heading bias (the
    drift of real odometry)."""
    steps = relative(truth[:-1], truth[1:])
    noise = rng.normal(0.0, np.sqrt(np.diag(ODOMETRY_COV)), steps.shape)
    measured = steps + noise + np.array([0.0, 0.0, heading_bias])
    measured[:, 2] = wrap_angle(measured[:, 2])
    return measured


def build(truth: np.ndarray, steps: np.ndarray, kernel: str = "dcs") -> PoseGraph:
    graph = PoseGraph(kernel, 5.0)
    pose = truth[0].copy()
    graph.add_node(pose)
    for k, step in enumerate(steps):
        pose = compose(pose, step)
        graph.add_node(pose)
        graph.add_edge(k, k + 1, step, ODOMETRY_COV)
    return graph


def position_errors(graph: PoseGraph, truth: np.ndarray) -> np.ndarray:
    return np.hypot(*(graph.poses[:, :2] - truth[:, :2]).T)


def test_edge_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    eps = 1e-6
    for _ in range(50):
        xi = rng.normal(0.0, 3.0, 3)
        xj = rng.normal(0.0, 3.0, 3)
        z = rng.normal(0.0, 1.0, 3)
        xi[2], xj[2], z[2] = rng.uniform(-np.pi, np.pi, 3)
        jac_i, jac_j = edge_jacobians(xi, xj, z)
        for which, jac in ((0, jac_i[0]), (1, jac_j[0])):
            numeric = np.zeros((3, 3))
            for c in range(3):
                step = np.zeros(3)
                step[c] = eps
                plus = [xi + step, xj] if which == 0 else [xi, xj + step]
                minus = [xi - step, xj] if which == 0 else [xi, xj - step]
                diff = edge_residuals(*plus, z)[0] - edge_residuals(*minus, z)[0]
                diff[2] = wrap_angle(diff[2])
                numeric[:, c] = diff / (2 * eps)
            np.testing.assert_allclose(jac, numeric, atol=1e-6)


def test_residual_is_zero_for_a_met_edge():
    rng = np.random.default_rng(1)
    xi, z = rng.normal(size=3), rng.normal(size=3)
    xj = compose(xi, z)
    np.testing.assert_allclose(edge_residuals(xi, xj, z)[0], 0.0, atol=1e-12)


def test_one_loop_edge_straightens_a_drifted_square():
    truth = square_truth()
    steps = drifted_chain(truth, np.random.default_rng(2))
    graph = build(truth, steps)
    before = position_errors(graph, truth)
    last = len(truth) - 1
    graph.add_edge(0, last, relative(truth[0], truth[last]), LOOP_COV, LOOP)
    result = graph.optimize()
    after = position_errors(graph, truth)
    assert result.converged
    # The drift ends metres off; one loop brings every pose within decimetres.
    assert before.max() > 2.0, before.max()
    assert after.max() < 0.25 * before.max(), (before.max(), after.max())
    assert after.max() < 0.4, after.max()
    # The loop is met (within its own noise) after the optimisation.
    assert result.loop_chi2[0] < 1.0, result.loop_chi2


def test_consistent_chain_is_left_where_it_is():
    truth = square_truth(side=5)
    steps = relative(truth[:-1], truth[1:])
    graph = build(truth, steps)
    graph.optimize()
    np.testing.assert_allclose(graph.poses, truth, atol=1e-9)


def loops_for_two_laps(truth: np.ndarray, per_lap: int) -> list[tuple[int, int]]:
    """Loop edges of a second lap onto the first: every fifth pose."""
    return [(k, k + per_lap) for k in range(0, per_lap, 5)]


@pytest.mark.parametrize("kernel", ["dcs", "cauchy"])
def test_a_wrong_loop_does_not_bend_the_graph(kernel):
    side = 10
    truth = square_truth(side=side, laps=2)
    per_lap = 4 * side
    steps = drifted_chain(truth, np.random.default_rng(3))
    loops = loops_for_two_laps(truth, per_lap)

    def solved(with_outlier: bool, kernel_name: str) -> np.ndarray:
        graph = build(truth, steps, kernel_name)
        for i, j in loops:
            graph.add_edge(i, j, relative(truth[i], truth[j]), LOOP_COV, LOOP)
        if with_outlier:
            # A look-alike place: 3 m and 30 degrees off.
            i, j = 12, 12 + per_lap
            wrong = compose(relative(truth[i], truth[j]), np.array([3.0, 0.0, np.radians(30)]))
            graph.add_edge(i, j, wrong, LOOP_COV, LOOP)
        graph.optimize()
        return graph.poses.copy()

    clean = solved(False, kernel)
    robust = solved(True, kernel)
    plain = solved(True, "none")
    shift_robust = np.hypot(*(robust[:, :2] - clean[:, :2]).T).max()
    shift_plain = np.hypot(*(plain[:, :2] - clean[:, :2]).T).max()
    # Least squares is dragged by the wrong loop; the robust kernel is not.
    assert shift_plain > 0.3, shift_plain
    assert shift_robust < 0.03, shift_robust
    assert np.hypot(*(clean[:, :2] - truth[:, :2]).T).max() < 0.3


def test_kernel_weights():
    squared = np.array([0.0, 1.0, 5.0, 20.0, 1e4])
    dcs = kernel_weights(squared, "dcs", 5.0)
    np.testing.assert_allclose(dcs[:3], 1.0)             # full weight up to Φ
    assert np.all(np.diff(dcs) <= 0.0) and dcs[-1] < 1e-3
    for name in KERNELS:
        weights = kernel_weights(squared, name, 5.0)
        assert np.all((weights > 0.0) & (weights <= 1.0)), name
        assert np.all(np.diff(weights) <= 1e-15), name
    with pytest.raises(ValueError, match="unknown robust kernel"):
        kernel_weights(squared, "tukey", 1.0)


def test_graph_state_round_trip():
    truth = square_truth(side=4)
    graph = build(truth, drifted_chain(truth, np.random.default_rng(4)))
    graph.add_edge(0, len(truth) - 1, relative(truth[0], truth[-1]), LOOP_COV, LOOP)
    graph.deactivate(graph.num_edges - 1)
    state = graph.state_dict()
    assert all(isinstance(v, np.ndarray) for v in state.values())
    copy = PoseGraph.from_state_dict(state, "dcs", 5.0)
    graph.optimize()
    copy.optimize()
    np.testing.assert_array_equal(graph.poses, copy.poses)
    assert copy.edge_active == graph.edge_active


def test_edges_need_spd_covariance_and_existing_nodes():
    graph = PoseGraph()
    graph.add_node(np.zeros(3))
    graph.add_node(np.ones(3))
    with pytest.raises(ValueError):
        graph.add_edge(0, 2, np.zeros(3), np.eye(3))
    with pytest.raises(np.linalg.LinAlgError):
        graph.add_edge(0, 1, np.zeros(3), -np.eye(3))
