"""SE(2) pose-graph solver: hand values, Jacobians vs finite differences, properties, degenerate graphs, robustness."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydra_env.collab.pose_graph import (
    PoseGraph,
    PoseGraphConfig,
    edge_jacobians,
    edge_residuals,
    robust_weights,
    solve_pose_graph,
)
from hydra_env.geometry.transforms import se2_compose, se2_relative, wrap_angle

coord = st.floats(-100, 100, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
pose_st = st.tuples(coord, coord, angle).map(np.array)


def graph(agents, landmarks, edges, z, agent_fixed=None, landmark_fixed=None, info=None) -> PoseGraph:
    agents, landmarks = np.asarray(agents, float), np.asarray(landmarks, float)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    return PoseGraph(
        agent_poses=agents, agent_fixed=np.zeros(len(agents), bool) if agent_fixed is None else agent_fixed,
        landmark_poses=landmarks,
        landmark_fixed=np.ones(len(landmarks), bool) if landmark_fixed is None else landmark_fixed,
        edge_agent=e[:, 0], edge_landmark=e[:, 1], measurements=np.asarray(z, float).reshape(-1, 3),
        information=np.tile(np.eye(3), (len(e), 1, 1)) if info is None else info)


def random_graph(rng: np.random.Generator, n_agents: int = 3, n_landmarks: int = 8, per_agent: int = 5,
                 fixed_landmarks: bool = True, noise: float = 0.05):
    """Truth, a graph with noisy measurements of it and initial poses perturbed by 0.4 m / 0.4 deg-ish."""
    lm = np.c_[rng.uniform(-40, 40, (n_landmarks, 2)), rng.uniform(-np.pi, np.pi, n_landmarks)]
    truth = np.c_[rng.uniform(-20, 20, (n_agents, 2)), rng.uniform(-np.pi, np.pi, n_agents)]
    edges = [(i, k) for i in range(n_agents) for k in rng.choice(n_landmarks, per_agent, replace=False)]
    e = np.array(edges)
    z = se2_relative(truth[e[:, 0]], lm[e[:, 1]])
    z[:, :2] += rng.normal(0, noise, (len(e), 2))
    z[:, 2] = wrap_angle(z[:, 2] + rng.normal(0, noise / 10, len(e)))
    init = truth + np.c_[rng.normal(0, 0.4, (n_agents, 2)), np.radians(rng.normal(0, 0.4, n_agents))]
    lm_init = lm if fixed_landmarks else lm + np.c_[rng.normal(0, 0.3, (n_landmarks, 2)), np.zeros(n_landmarks)]
    return truth, lm, graph(init, lm_init, e, z, landmark_fixed=np.full(n_landmarks, fixed_landmarks))


# ---------------------------------------------------------------------------------------------
# Residuals and Jacobians
# ---------------------------------------------------------------------------------------------


def test_residual_hand_value():
    # Agent at (1, 2) facing +y; landmark 3 m ahead of it (0, 3 in the common frame), turned by 0.3 rad.
    # In the agent's frame the landmark is at (3, 0) with yaw 0.3; z = (3.1, -0.2, 0.25) -> r = (0.1, -0.2, -0.05).
    g = graph([[1.0, 2.0, np.pi / 2]], [[1.0, 5.0, np.pi / 2 + 0.3]], [(0, 0)], [3.1, -0.2, 0.25])
    np.testing.assert_allclose(edge_residuals(g), [[0.1, -0.2, -0.05]], atol=1e-12)


def test_residual_yaw_is_wrapped():
    # z yaw = pi - 0.01, h yaw = -pi + 0.01: the difference is -0.02 (not 2 pi - 0.02).
    g = graph([[0.0, 0.0, 0.0]], [[2.0, 0.0, -np.pi + 0.01]], [(0, 0)], [2.0, 0.0, np.pi - 0.01])
    np.testing.assert_allclose(edge_residuals(g), [[0.0, 0.0, -0.02]], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobians_match_central_differences(seed):
    rng = np.random.default_rng(seed)
    _, _, g = random_graph(rng, fixed_landmarks=False)
    ja, jl = edge_jacobians(g)
    eps = 1e-6
    for which, poses, jac, idx in (("agent", g.agent_poses, ja, g.edge_agent),
                                   ("landmark", g.landmark_poses, jl, g.edge_landmark)):
        for node in range(len(poses)):
            for d in range(3):
                plus, minus = poses.copy(), poses.copy()
                plus[node, d] += eps
                minus[node, d] -= eps
                kw = "agent_poses" if which == "agent" else "landmark_poses"
                rp, rm = edge_residuals(g, **{kw: plus}), edge_residuals(g, **{kw: minus})
                numeric = (rp - rm) / (2 * eps)
                numeric[:, 2] = wrap_angle(rp[:, 2] - rm[:, 2]) / (2 * eps)
                analytic = np.where((idx == node)[:, None], jac[:, :, d], 0.0)
                np.testing.assert_allclose(analytic, numeric, atol=1e-6, err_msg=f"{which} {node} coord {d}")


@settings(max_examples=60, deadline=None)
@given(pose_st, pose_st)
def test_residual_zero_at_truth(agent, landmark):
    z = se2_relative(agent, landmark)
    g = graph([agent], [landmark], [(0, 0)], z)
    np.testing.assert_allclose(edge_residuals(g), 0.0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Solving
# ---------------------------------------------------------------------------------------------


def test_one_agent_two_landmarks_solved_exactly():
    truth = np.array([3.0, -1.0, 0.7])
    lm = np.array([[10.0, 4.0, 0.2], [-6.0, 8.0, -2.5]])
    z = se2_relative(np.tile(truth, (2, 1)), lm)
    g = graph([truth + [0.5, -0.4, np.radians(5)]], lm, [(0, 0), (0, 1)], z)
    res = solve_pose_graph(g)
    assert not res.degenerate and res.converged and res.reason == ""
    np.testing.assert_allclose(res.agent_poses[0], truth, atol=1e-9)
    np.testing.assert_array_equal(res.landmark_poses, lm)  # fixed
    assert res.final_cost < 1e-18 < res.initial_cost
    assert 1 <= res.iterations <= 10
    assert np.all(np.linalg.eigvalsh(res.covariance[0]) > 0)


def test_covariance_is_inverse_information_of_the_agent():
    # AG-PGO shape (landmarks fixed): covariance = (sum_e J_e^T Omega_e J_e)^-1 at the solution.
    rng = np.random.default_rng(3)
    _, _, g = random_graph(rng, n_agents=2, per_agent=6)
    g = PoseGraph(g.agent_poses, np.array([True, False]), g.landmark_poses, g.landmark_fixed, g.edge_agent,
                  g.edge_landmark, g.measurements, g.information * 4.0)
    res = solve_pose_graph(g)
    ja, _ = edge_jacobians(g, agent_poses=res.agent_poses)
    sel = g.edge_agent == 1
    h = np.einsum("eji,ejk,ekl->il", ja[sel], g.information[sel], ja[sel])
    np.testing.assert_allclose(res.covariance[1], np.linalg.inv(h), rtol=1e-8, atol=1e-12)
    np.testing.assert_array_equal(res.covariance[0], np.zeros((3, 3)))  # fixed agent
    np.testing.assert_array_equal(res.agent_poses[0], g.agent_poses[0])


def test_full_graph_with_free_landmarks_recovers_truth_from_exact_data():
    # CoAlign shape: agent 0 fixed, agents 1-2 and all landmarks variable, exact measurements.
    rng = np.random.default_rng(4)
    truth = np.array([[0.0, 0.0, 0.0], [12.0, -5.0, 0.4], [-8.0, 9.0, -2.0]])
    lm = np.c_[rng.uniform(-30, 30, (10, 2)), rng.uniform(-np.pi, np.pi, 10)]
    e = np.array([(i, k) for i in range(3) for k in range(10) if (i + k) % 3 != 2 or i == 0])
    z = se2_relative(truth[e[:, 0]], lm[e[:, 1]])
    init = truth + np.r_[[[0, 0, 0]], [[0.4, -0.3, 0.01], [-0.3, 0.5, -0.008]]]
    lm_init = lm + np.c_[rng.normal(0, 0.3, (10, 2)), rng.normal(0, 0.01, 10)]
    g = graph(init, lm_init, e, z, agent_fixed=np.array([True, False, False]), landmark_fixed=np.zeros(10, bool))
    res = solve_pose_graph(g)
    assert res.converged and not res.degenerate
    np.testing.assert_allclose(res.agent_poses, truth, atol=1e-7)
    np.testing.assert_allclose(res.landmark_poses, lm, atol=1e-7)


@settings(max_examples=12, deadline=None)
@given(pose_st, st.integers(0, 10_000))
def test_solution_is_invariant_to_a_global_transform(transform, seed):
    rng = np.random.default_rng(seed)
    _, _, g = random_graph(rng, n_agents=3, n_landmarks=6, per_agent=6, fixed_landmarks=False)  # all see all
    g = PoseGraph(g.agent_poses, np.array([True, False, False]), g.landmark_poses, g.landmark_fixed, g.edge_agent,
                  g.edge_landmark, g.measurements, g.information)
    moved = PoseGraph(se2_compose(transform, g.agent_poses), g.agent_fixed, se2_compose(transform, g.landmark_poses),
                      g.landmark_fixed, g.edge_agent, g.edge_landmark, g.measurements, g.information)
    a, b = solve_pose_graph(g), solve_pose_graph(moved)
    assert not a.degenerate and not b.degenerate
    expect = se2_compose(transform, a.agent_poses)
    np.testing.assert_allclose(b.agent_poses[:, :2], expect[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(b.agent_poses[:, 2] - expect[:, 2]), 0.0, atol=1e-8)
    assert b.final_cost == pytest.approx(a.final_cost, rel=1e-6, abs=1e-12)


def test_zero_yaw_information_coordinate_is_held():
    # A variable landmark whose edges carry no yaw information (a pedestrian): its yaw stays, the rest solves.
    truth = np.array([[0.0, 0.0, 0.0], [5.0, 1.0, 0.3]])
    lm = np.array([[10.0, 0.0, 1.0], [0.0, 10.0, -1.0], [8.0, 8.0, 2.0]])
    e = np.array([(i, k) for i in range(2) for k in range(3)])
    z = se2_relative(truth[e[:, 0]], lm[e[:, 1]])
    info = np.tile(np.eye(3), (len(e), 1, 1))
    info[e[:, 1] == 2, 2, 2] = 0.0
    lm_init = lm + [[0.2, 0.1, 0.0], [-0.1, 0.2, 0.0], [0.3, -0.2, 0.5]]
    g = graph(truth + [[0, 0, 0], [0.3, -0.2, 0.01]], lm_init, e, z, agent_fixed=np.array([True, False]),
              landmark_fixed=np.zeros(3, bool), info=info)
    res = solve_pose_graph(g)
    assert not res.degenerate and res.converged
    assert res.landmark_poses[2, 2] == lm_init[2, 2]
    np.testing.assert_allclose(res.agent_poses[1], truth[1], atol=1e-7)
    np.testing.assert_allclose(res.landmark_poses[:, :2], lm[:, :2], atol=1e-7)


# ---------------------------------------------------------------------------------------------
# Robust kernels
# ---------------------------------------------------------------------------------------------


def test_robust_weights_hand_values():
    rho, w = robust_weights(np.array([0.25, 4.0]), "huber", 1.0)
    np.testing.assert_allclose(rho, [0.25, 3.0])  # inside: e2; outside: 2 * 2 * 1 - 1
    np.testing.assert_allclose(w, [1.0, 0.5])
    rho, w = robust_weights(np.array([3.0]), "cauchy", 1.0)
    np.testing.assert_allclose(rho, [np.log(4.0)])
    np.testing.assert_allclose(w, [0.25])
    rho, w = robust_weights(np.array([3.0]), "none", 1.0)
    np.testing.assert_allclose((rho, w), ([3.0], [1.0]))


def test_robust_kernel_rejects_gross_outliers():
    # 3 agents x 15 of 30 fixed landmarks, 0.05 m noise, 10% of edges displaced by 3 m.
    rng = np.random.default_rng(7)
    truth, _, g = random_graph(rng, n_agents=3, n_landmarks=30, per_agent=15)
    z = g.measurements.copy()
    out = rng.permutation(len(z)) < round(0.1 * len(z))  # exactly 10%: 4 or 5 of 45
    ang = rng.uniform(0, 2 * np.pi, len(z))
    z[out, :2] += 3.0 * np.c_[np.cos(ang[out]), np.sin(ang[out])]
    g = PoseGraph(g.agent_poses, g.agent_fixed, g.landmark_poses, g.landmark_fixed, g.edge_agent, g.edge_landmark, z,
                  g.information)

    def err(kernel):
        res = solve_pose_graph(g, PoseGraphConfig(kernel=kernel, kernel_delta=0.5))
        pos = np.linalg.norm(res.agent_poses[:, :2] - truth[:, :2], axis=1).mean()
        return pos, np.degrees(np.abs(wrap_angle(res.agent_poses[:, 2] - truth[:, 2]))).mean(), res

    pos_c, yaw_c, res_c = err("cauchy")
    pos_n, _, _ = err("none")
    pos_h, _, _ = err("huber")
    assert pos_c < 0.1 and yaw_c < 0.1 and res_c.iterations <= 20 and res_c.converged
    assert pos_c < pos_h < pos_n and pos_n > 0.15
    assert np.all(res_c.edge_weights[out] < 0.1) and np.all(res_c.edge_weights[~out] > 0.5)


# ---------------------------------------------------------------------------------------------
# Degenerate graphs
# ---------------------------------------------------------------------------------------------


def _assert_degenerate(g: PoseGraph, fragment: str):
    res = solve_pose_graph(g)
    assert res.degenerate and not res.converged and fragment in res.reason
    np.testing.assert_array_equal(res.agent_poses, g.agent_poses)
    np.testing.assert_array_equal(res.landmark_poses, g.landmark_poses)
    assert res.covariance is None and res.iterations == 0
    assert np.isfinite(res.initial_cost) and np.isfinite(res.final_cost)
    return res


def test_no_edges():
    g = graph([[1.0, 2.0, 0.3]], [[5.0, 5.0, 0.0]], np.zeros((0, 2)), np.zeros((0, 3)), info=np.zeros((0, 3, 3)))
    _assert_degenerate(g, "no edges")


def test_one_edge():
    g = graph([[1.0, 2.0, 0.3]], [[5.0, 5.0, 0.0]], [(0, 0)], [4.0, 3.0, -0.3])
    _assert_degenerate(g, "single edge")


def test_variable_node_without_edges():
    lm = [[5.0, 5.0, 0.0], [-5.0, 5.0, 0.0]]
    g = graph([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], lm, [(0, 0), (0, 1)], se2_relative(np.zeros((2, 3)), np.array(lm)))
    _assert_degenerate(g, "variable agent 1 has no edges")


@pytest.mark.parametrize("field", ["measurements", "agent_poses", "information", "landmark_poses"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input(field, bad):
    _, _, g = random_graph(np.random.default_rng(0))
    arrays = {k: getattr(g, k).copy() for k in ("agent_poses", "agent_fixed", "landmark_poses", "landmark_fixed",
                                                   "edge_agent", "edge_landmark", "measurements", "information")}
    arrays[field].reshape(-1)[1] = bad
    g = PoseGraph(**arrays)
    res = solve_pose_graph(g)
    assert res.degenerate and "non-finite" in res.reason and field in res.reason
    finite_in = {"agent_poses": np.isfinite(g.agent_poses), "landmark_poses": np.isfinite(g.landmark_poses)}
    assert np.all(np.isfinite(res.agent_poses) == finite_in["agent_poses"])  # no NaN that was not in the input
    assert np.all(np.isfinite(res.landmark_poses) == finite_in["landmark_poses"])
    assert np.isfinite(res.final_cost)


def test_free_component_without_fixed_node_is_singular():
    # Everything variable: the whole graph can slide and turn (gauge freedom).
    rng = np.random.default_rng(1)
    _, _, g = random_graph(rng, fixed_landmarks=False)
    _assert_degenerate(g, "singular")


def test_single_point_without_yaw_information_is_singular():
    # Two position-only observations of one landmark: the agent can turn about it.
    info = np.tile(np.diag([1.0, 1.0, 0.0]), (2, 1, 1))
    g = graph([[0.0, 0.0, 0.0]], [[5.0, 0.0, 0.0], [5.0, 0.0, 1.0]], [(0, 0), (0, 1)],
              [[5.0, 0.0, 0.0], [5.0, 0.0, 1.0]], info=info)
    _assert_degenerate(g, "singular")


def test_all_nodes_fixed_is_a_trivial_solve():
    lm = np.array([[5.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    g = graph([[0.0, 0.0, 0.0]], lm, [(0, 0), (0, 1)], se2_relative(np.zeros((2, 3)), lm),
              agent_fixed=np.array([True]))
    res = solve_pose_graph(g)
    assert not res.degenerate and res.converged and res.stop_reason == "no_variables" and res.iterations == 0


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def test_config_and_graph_validation_name_the_field():
    with pytest.raises(ValueError, match=r"PoseGraphConfig\.kernel .*'tukey'"):
        PoseGraphConfig(kernel="tukey")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"PoseGraphConfig\.max_iterations"):
        PoseGraphConfig(max_iterations=0)
    with pytest.raises(ValueError, match=r"PoseGraphConfig\.kernel_delta"):
        PoseGraphConfig(kernel_delta=-1.0)
    with pytest.raises(ValueError, match=r"PoseGraph\.measurements"):
        graph([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], [(0, 0)], np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"PoseGraph\.edge_landmark"):
        graph([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], [(0, 3)], np.zeros(3))
