"""Tests for the per-goal terminal design (`etmpc_gym.mpc.goal_design`); its use by `set_goal` is tested in
`tests/mpc/test_parametric.py`."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pinocchio as pin
import pytest
from two_link_problem import DT, problem

from etmpc_gym.mpc.goal_design import GoalTerminalDesign
from etmpc_gym.mpc.levels import inv_sqrt, unit_samples
from etmpc_gym.mpc.symbolic import compact_rk4_step
from etmpc_gym.mpc.terminal import discrete_terminal


@cache
def design() -> GoalTerminalDesign:
    _, _, f, _, ocp = problem()
    return GoalTerminalDesign(replace(ocp, F=compact_rk4_step(f, DT)), compile=False)


@pytest.mark.parametrize("q_goal", [(0.0, 0.0), (0.5, -0.4)])
def test_decrease_holds_on_fresh_samples(q_goal) -> None:
    robot, cost, _, F, _ = problem()
    x_goal = np.r_[q_goal, 0.0, 0.0]
    u_goal = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), x_goal[:2])
    term = design()(x_goal, u_goal)
    assert 0 < term.alpha_v <= term.alpha and term.time_model == "discrete"
    dX = inv_sqrt(term.P) @ unit_samples(np.random.default_rng(2), 4, 300) * np.sqrt(term.alpha)
    for x in (x_goal[:, None] + dX).T:
        u = term.h(x)
        x_next = np.asarray(F(x, u)).ravel()
        stage = (x - x_goal) @ cost.Q @ (x - x_goal) + (u - u_goal) @ cost.R @ (u - u_goal)
        assert term.V(x_next) - term.V(x) <= -stage + 1e-9
        assert term.V(x_next) <= term.alpha_v * (1 + 1e-9)
        assert np.all((u >= robot.u_min) & (u <= robot.u_max))


def test_no_larger_than_the_thorough_design_at_the_goal() -> None:
    _, cost, _, _, ocp = problem()
    fast = design()(cost.x_goal, cost.u_goal)
    thorough = discrete_terminal(ocp)
    np.testing.assert_allclose(fast.P, thorough.P, rtol=1e-8)
    # The same P, and at this goal the box binds before the decrease: both find the box's level.
    assert fast.alpha == pytest.approx(thorough.alpha, rel=1e-12)
    assert 0 < fast.alpha_v <= fast.alpha


def test_goal_outside_the_box_is_rejected() -> None:
    robot = problem()[0]
    with pytest.raises(ValueError, match="x_goal must lie strictly inside"):
        design()(robot.x_max + 1.0, np.zeros(2))
    with pytest.raises(ValueError, match="u_goal must have shape"):
        design()(robot.x_goal, np.zeros(3))
