"""Tests for the numeric hold law (`etmpc_gym.mpc.hold.clipped_feedback`); the trigger's use of it and
`CandidateCheck` are tested in `tests/envs/test_hold.py`."""

from __future__ import annotations

import numpy as np
from two_link_problem import problem

from etmpc_gym.mpc.hold import clipped_feedback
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


def test_candidate_references_follow_the_plan_then_the_local_controller() -> None:
    from etmpc_gym.mpc.hold import candidate_references

    n, nu, nx = 4, 1, 2
    u_plan = np.arange(n, dtype=float).reshape(n, nu)
    x_plan = np.arange((n + 1) * nx, dtype=float).reshape(n + 1, nx)
    gains = np.full((n, nu, nx), 7.0)
    terminal = np.zeros((n, nu, nx))
    u_ref, x_ref, K = candidate_references(
        (u_plan, x_plan, gains), 1, np.array([9.0]), np.array([5.0, 5.0]), terminal
    )
    np.testing.assert_array_equal(u_ref[:, 0], [1, 2, 3, 9])
    np.testing.assert_array_equal(x_ref[:3], x_plan[1:4])
    np.testing.assert_array_equal(x_ref[3], [5, 5])
    assert np.all(K[:3] == 7) and np.all(K[3] == 0)
    local = candidate_references(None, 0, np.array([9.0]), np.array([5.0, 5.0]), terminal)
    assert np.all(local[0] == 9) and np.all(local[1] == 5) and not np.any(local[2])
    assert not np.shares_memory(K, terminal)  # the caller's gains stay untouched
