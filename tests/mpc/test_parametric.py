"""The parametric NMPC (`etmpc_gym.mpc.parametric`): the goal moves without a rebuild, the per-goal design."""

from __future__ import annotations

import numpy as np
import pytest

from etmpc_gym.dynamics import Plant
from etmpc_gym.mpc.goal_design import GoalTerminalDesign
from etmpc_gym.mpc.levels import inv_sqrt as _inv_sqrt
from etmpc_gym.mpc.levels import unit_samples as _unit_samples
from etmpc_gym.mpc.nmpc import RobustNMPC


@pytest.fixture(scope="module")
def mpc(two_link):
    return RobustNMPC(two_link, parametric=True)


def test_set_goal_keeps_the_solver_and_converges(two_link, mpc) -> None:
    solver = mpc._solver
    plant = Plant(two_link.model, mpc.settings.dt)
    for goal in ([0.4, -0.3, 0, 0], [-0.5, 0.6, 0, 0]):
        terminal = mpc.set_goal(goal)
        assert mpc._solver is solver
        np.testing.assert_array_equal(terminal.x_goal, goal)
        np.testing.assert_allclose(terminal.u_goal, mpc.gravity(np.array(goal[:2])))
        x = np.zeros(4)
        for _ in range(80):
            plan = mpc.solve(x)
            assert plan.success
            x = plant.nominal_step(x, plan.u[0])
        assert np.linalg.norm(x - goal) < 1e-4
    with pytest.raises(ValueError, match="x_goal"):
        mpc.set_goal([100.0, 0, 0, 0])
    with pytest.raises(ValueError, match="parametric"):
        RobustNMPC(two_link).set_goal([0.0, 0, 0, 0])


def test_parametric_nmpc_matches_the_fixed_one_at_the_robot_goal(two_link, mpc) -> None:
    fixed = RobustNMPC(two_link)
    mpc.set_goal(two_link.x_goal)
    mpc.reset()
    mpc.terminal = fixed.terminal  # the same P and level: the same OCP
    mpc._bounds["p"][-16:] = fixed.terminal.P.ravel(order="F")
    mpc._bounds["ubg"][-1] = fixed.terminal.alpha_v
    a, b = fixed.solve(two_link.x_start), mpc.solve(two_link.x_start)
    np.testing.assert_allclose(a.u, b.u, atol=1e-9)
    assert a.cost == pytest.approx(b.cost, rel=1e-9)


def test_goal_design_agrees_with_the_decrease(two_link, mpc) -> None:
    design: GoalTerminalDesign = mpc.goal_design
    assert 0 < design.level_scale <= 1
    # At the robot's goal it is no larger than the thorough design it is calibrated on.
    at_goal = design(two_link.x_goal, two_link.u_goal)
    assert at_goal.alpha <= mpc._nominal_terminal.alpha * (1 + 1e-9)
    rng = np.random.default_rng(5)
    for goal in ([0.5, -0.4, 0, 0], [-0.6, 0.9, 0, 0]):
        term = mpc.set_goal(goal)
        assert 0 < term.alpha_v <= term.alpha
        # Fresh samples of Phi: the decrease V(F(x, h(x))) - V(x) <= -L(x, h(x)) and F(x, h(x)) in X_f.
        dX = _inv_sqrt(term.P) @ _unit_samples(rng, 4, 400) * np.sqrt(term.alpha)
        X = term.x_goal[:, None] + dX
        for x in X.T:
            u = term.h(x)
            x_next = np.asarray(mpc.F(x, u)).ravel()
            stage = mpc.cost(x, u)
            assert term.V(x_next) - term.V(x) <= -stage + 1e-9
            assert term.V(x_next) <= term.alpha_v * (1 + 1e-9)
            assert np.all((u >= two_link.u_min) & (u <= two_link.u_max))
