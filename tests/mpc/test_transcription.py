"""Tests for the NLP of the OCP (`etmpc_gym.mpc.transcription`)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from two_link_problem import problem

from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.symbolic import compact_rk4_step
from etmpc_gym.mpc.terminal import discrete_terminal
from etmpc_gym.mpc.transcription import gauss_newton_hessian, stage_jacobian, task_parameter, transcribe


def _transcription(**settings):
    robot, _, _, _, ocp = problem()
    s = MPCSettings(horizon=3, compile=False, **settings)
    term = discrete_terminal(ocp, samples=100)
    radii = np.outer([0.0, 0.1, 0.2, 0.3], np.ones(4))
    return s, term, transcribe(ocp, s, term, radii, np.zeros((4, 2)), robot.u_min, robot.u_max)


def test_layout_and_bounds() -> None:
    robot, cost, _, _, ocp = problem()
    s, term, tr = _transcription()
    assert tr.n_w == 3 * 6 + 4 and tr.n_g == 3 * 4 + 1  # the gaps, then V(x_N) <= alpha_v
    np.testing.assert_array_equal(tr.x_index[1], np.arange(6, 10))
    np.testing.assert_array_equal(tr.u_index[0], [4, 5])
    np.testing.assert_allclose(tr.bounds["lbx"][tr.x_index[2]], robot.x_min + 0.2)
    np.testing.assert_allclose(tr.bounds["ubx"][tr.u_index[1]], robot.u_max)
    assert np.all(np.isinf(tr.bounds["lbx"][tr.x_index[0]]))  # x_0 is fixed at every solve
    assert tr.bounds["ubg"][-1] == term.alpha_v and tr.bounds["lbg"][-1] == -np.inf
    w = np.empty(tr.n_w)
    w[tr.x_index], w[tr.u_index] = cost.x_goal, cost.u_goal
    assert float(tr.objective(w, [])) == 0.0
    w[tr.x_index[3]] += 0.1  # only x_N off the goal: the terminal cost
    assert float(tr.objective(w, [])) == pytest.approx(term.V(w[tr.x_index[3]]), rel=1e-14)
    hessian = np.array(gauss_newton_hessian(tr.nlp, ocp, s, term.P)(w, [], 1.0, np.zeros(tr.n_g)))
    np.testing.assert_allclose(hessian[-4:, -4:], 2 * term.P)
    np.testing.assert_allclose(hessian[:4, :4], 2 * cost.Q)


def test_parametric_reference() -> None:
    _, term, tr = _transcription(parametric=True)
    assert tr.bounds["p"].size == 4 * 4 + 3 * 2 + 16
    np.testing.assert_array_equal(tr.bounds["p"][-16:], term.P.ravel(order="F"))


def test_task_parameter_is_column_major() -> None:
    P = np.arange(4.0).reshape(2, 2)
    p = task_parameter(np.zeros((2, 2)), np.ones((1, 1)), P)
    np.testing.assert_array_equal(p, [0, 0, 0, 0, 1, 0, 2, 1, 3])


@pytest.mark.parametrize(
    "settings",
    [{}, {"parametric": True}, {"terminal": "cost"}, {"terminal": "none", "parametric": True}],
    ids=["set", "set-parametric", "cost", "none-parametric"],
)
def test_stage_linearisation_equals_the_ad_of_the_whole_nlp(settings) -> None:
    _, term, tr = _transcription(**settings)
    w, g = tr.nlp["x"], tr.nlp["g"]
    p = tr.nlp.get("p", ca.MX.sym("p", 0))
    f = tr.nlp["f"]
    reference = ca.Function("ref", [w, p], [f, ca.gradient(f, w), g, ca.jacobian(g, w)])
    lin = tr.linearisation
    # the QP solvers are built on the Jacobian's sparsity: the stage-wise one must have AD's
    assert lin.sparsity_out("jac_g_x") == reference.sparsity_out(3)
    rng = np.random.default_rng(3)
    for _ in range(3):
        point = rng.uniform(-1.0, 1.0, tr.n_w)
        param = tr.bounds.get("p", np.zeros(0)) + 0.1 * (p.numel() > 0)
        for ours, theirs in zip(lin(point, param), reference(point, param), strict=True):
            np.testing.assert_allclose(np.array(ours), np.array(theirs), rtol=1e-12, atol=1e-12)


def test_stage_jacobian_is_the_jacobian_of_the_rk4_step() -> None:
    _, _, f, _, ocp = problem()
    stage = stage_jacobian(f, ocp.dt)
    x, u = ca.MX.sym("x", 4), ca.MX.sym("u", 2)
    step = compact_rk4_step(f, ocp.dt)(x, u)
    reference = ca.Function("ref", [x, u], [step, ca.jacobian(step, ca.vertcat(x, u))])
    point = (np.array([0.3, -0.2, 1.0, -0.5]), np.array([2.0, -1.0]))
    for ours, theirs in zip(stage(*point), reference(*point), strict=True):
        np.testing.assert_allclose(np.array(ours), np.array(theirs), rtol=1e-12, atol=1e-14)
    assert stage.size_out(1) == (4, 6)


@pytest.mark.parametrize("settings", [{"linearisation": "nlp"}, {"backend": "ipopt"}], ids=["nlp", "ipopt"])
def test_the_nlp_linearisation_leaves_the_solvers_to_casadi(settings) -> None:
    _, _, tr = _transcription(**settings)
    assert tr.linearisation is None
