"""Tests for the numeric hold law (`etmpc_gym.mpc.local_control.clipped_feedback`); the trigger's use of it
and `CandidateCheck` are tested in `tests/trigger/test_hold.py` and `test_cost_check.py`."""

from __future__ import annotations

import numpy as np
from two_link_problem import problem

from etmpc_gym.mpc.local_control import clipped_feedback
from etmpc_gym.mpc.terminal import discrete_terminal


def test_clipped_feedback_is_the_clipped_local_controller() -> None:
    robot, *_, ocp = problem()
    term = discrete_terminal(ocp, samples=200)
    rng = np.random.default_rng(0)
    X = term.x_goal + rng.standard_normal((50, robot.nx))
    u = clipped_feedback(X, term.x_goal, term.u_goal, term.K, robot.u_min, robot.u_max)
    np.testing.assert_array_equal(u, np.clip(term.h(X), robot.u_min, robot.u_max))
    assert np.any(u == robot.u_max) or np.any(u == robot.u_min)  # some inputs saturate
    one = clipped_feedback(X[0], term.x_goal, term.u_goal, term.K, robot.u_min, robot.u_max)
    np.testing.assert_array_equal(one, u[0])
    plan_law = clipped_feedback(X[1], X[0], u[0], term.K, robot.u_min, robot.u_max)
    np.testing.assert_array_equal(plan_law, np.clip(u[0] + term.K @ (X[1] - X[0]), robot.u_min, robot.u_max))
