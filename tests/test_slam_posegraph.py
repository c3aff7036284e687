"""The pose-graph solver on synthetic graphs with known solutions (issue 16)."""

from __future__ import annotations

import math
import time

import numpy as np

from algos import se2
from algos.posegraph import LOOP, PoseGraph, PoseGraphParams, gate_information
from tests.product_params import posegraph

PRM = posegraph(max_iterations=30, epsilon=1e-6, dcs_phi=1.0)
INFO = np.diag([1 / 0.05**2, 1 / 0.05**2, 1 / 0.02**2])


def _gate(dist: float) -> np.ndarray:
    return gate_information(INFO * 10, dist, 0.02, 0.005)


def _square(n_side: int = 10, step: float = 1.0):
    """Truth of a square walk, back to the start (4 sides of n_side steps)."""
    truth = [np.zeros(3)]
    for side in range(4):
        for k in range(n_side):
            turn = math.pi / 2 if k == n_side - 1 else 0.0
            truth.append(se2.compose(truth[-1], [step, 0.0, turn]))
    return np.array(truth)


def _noisy_graph(truth: np.ndarray, rng: np.random.Generator, prm: PoseGraphParams = PRM) -> PoseGraph:
    g = PoseGraph(prm)
    g.add_node(truth[0])
    for k in range(1, len(truth)):
        z = se2.between(truth[k - 1], truth[k]) + rng.normal(0, [0.05, 0.05, 0.02])
        g.add_node(se2.compose(g.poses[-1], z))
        g.add_edge(k - 1, k, z, INFO)
    return g


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    X = rng.normal(0, 1, (2, 3))
    z = rng.normal(0, 1, (1, 3))
    i, j = np.array([0]), np.array([1])
    A, B = PoseGraph._jacobians(X, i, j, z)
    for node, J in ((0, A), (1, B)):
        for k in range(3):
            d = np.zeros_like(X)
            d[node, k] = 1e-6
            num = (PoseGraph.residuals(X + d, i, j, z) - PoseGraph.residuals(X - d, i, j, z)) / 2e-6
            assert np.allclose(num[0], J[0][:, k], atol=1e-6)


def test_square_loop_converges_to_truth_and_the_anchor_stays() -> None:
    rng = np.random.default_rng(0)
    truth = _square()
    g = _noisy_graph(truth, rng)
    odo_err = np.linalg.norm(g.pose_array()[:, :2] - truth[:, :2], axis=1)
    drift = odo_err[-1]
    g.add_edge(0, len(truth) - 1, se2.between(truth[0], truth[-1]), INFO * 10, kind=LOOP, gate_information=_gate(40))
    before = g.chi2()
    st = g.optimize()
    X = g.pose_array()
    err = np.linalg.norm(X[:, :2] - truth[:, :2], axis=1)
    assert drift > 0.3  # the odometry alone did not close the square
    assert st.converged and g.chi2() < before
    assert np.array_equal(X[0], truth[0])  # gauge: the first node does not move
    # the best estimate from one loop is not the truth, but much nearer to it than the odometry
    assert err.max() < 0.5 * odo_err.max() and err[-1] < 0.03


def test_a_false_loop_is_downweighted_and_does_not_bend_the_map() -> None:
    rng = np.random.default_rng(2)
    truth = _square()
    g = _noisy_graph(truth, rng)
    n = len(truth)
    g.add_edge(0, n - 1, se2.between(truth[0], truth[-1]), INFO * 10, kind=LOOP, gate_information=_gate(40))
    g.add_edge(5, 25, [0.0, 0.0, 0.0], INFO * 10, kind=LOOP, gate_information=_gate(20))  # false: those two are ~7 m apart
    g.optimize()
    X = g.pose_array()
    assert g.edge_scales()[-1] < 0.05 and g.last.downweighted == 1
    assert np.linalg.norm(X[5, :2] - X[25, :2]) > 5.0
    err = np.linalg.norm(X[:, :2] - truth[:, :2], axis=1)
    assert err.max() < 0.6
    # without the kernel the same false edge pulls the two places together
    g2 = _noisy_graph(truth, np.random.default_rng(2), posegraph(max_iterations=30, epsilon=1e-6, dcs_phi=0.0))
    g2.add_edge(0, n - 1, se2.between(truth[0], truth[-1]), INFO * 10, kind=LOOP)
    g2.add_edge(5, 25, [0.0, 0.0, 0.0], INFO * 10, kind=LOOP)
    g2.optimize()
    X2 = g2.pose_array()
    assert np.linalg.norm(X2[5, :2] - X2[25, :2]) < 3.0


def test_incremental_reoptimisation_and_bounded_iterations() -> None:
    rng = np.random.default_rng(3)
    truth = _square(20, 0.5)
    g = _noisy_graph(truth, rng)
    st = g.optimize(max_iterations=2)
    assert st.iterations <= 2  # no loop yet: already at its minimum (odometry chain)
    g.add_edge(0, len(truth) - 1, se2.between(truth[0], truth[-1]), INFO * 10, kind=LOOP, gate_information=_gate(40))
    st = g.optimize(max_iterations=1)
    assert st.iterations == 1 and st.chi2_after < st.chi2_before


def test_a_big_graph_solves_quickly() -> None:
    """3,500 poses / ~3,900 edges (the scale issue 16 quotes): one solve well under a few seconds."""
    rng = np.random.default_rng(4)
    k = np.arange(3500)
    truth = np.stack([10 * np.cos(k * 2 * math.pi / 350), 10 * np.sin(k * 2 * math.pi / 350),
                      se2.wrap(k * 2 * math.pi / 350 + math.pi / 2)], axis=1)  # ten laps of a circle
    g = _noisy_graph(truth, rng)
    odo_err = np.linalg.norm(g.pose_array()[:, :2] - truth[:, :2], axis=1)
    for a in range(0, 3500 - 350, 9):
        g.add_edge(a, a + 350, se2.between(truth[a], truth[a + 350]), INFO, kind=LOOP,
                   gate_information=gate_information(INFO, 2 * math.pi * 10, 0.02, 0.005))
    assert len(g.ei) >= 3800
    t0 = time.perf_counter()
    st = g.optimize()
    dt = time.perf_counter() - t0
    err = np.linalg.norm(g.pose_array()[:, :2] - truth[:, :2], axis=1)
    assert err.max() < 1.0 and err.max() < 0.1 * odo_err.max(), (err.max(), odo_err.max())
    assert dt < 5.0, (dt, st)  # generous under load; ~0.3-0.6 s when the machine is idle
