"""Tests for the validated OCP problem (`etmpc_gym.mpc.problem`)."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest
from two_link_problem import DT, problem


def test_fields_are_validated_copies() -> None:
    robot, cost, f, F, ocp = problem()
    assert (ocp.nx, ocp.nu, ocp.dt) == (4, 2, DT)
    np.testing.assert_array_equal(ocp.Q, cost.Q)
    np.testing.assert_array_equal(ocp.x_min, robot.x_min)
    assert ocp.F is F and ocp.f is f
    with pytest.raises(ValueError, match="read-only"):
        ocp.x_goal[0] = 1.0
    with pytest.raises(FrozenInstanceError):
        ocp.dt = 0.1  # type: ignore[misc]
    diagonal = replace(ocp, Q=np.diag(cost.Q))  # a diagonal is the matrix with that diagonal
    np.testing.assert_array_equal(diagonal.Q, np.diag(np.diag(cost.Q)))


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"Q": np.eye(3)}, r"Q must be \(4, 4\) or a diagonal of length 4, got shape \(3, 3\)"),
        ({"R": -np.eye(2)}, "R must be positive definite"),
        ({"x_goal": np.zeros(3)}, r"x_goal must have shape \(4,\)"),
        ({"u_min": [np.nan, 0.0]}, "u_min must be finite"),
        ({"x_max": -10 * np.ones(4)}, "x_min < x_max"),
        ({"u_goal": [1e3, 0.0]}, r"u_goal must lie strictly inside \[u_min, u_max\]"),
        ({"x_goal": [10.0, 0.0, 0.0, 0.0]}, r"x_goal must lie strictly inside \[x_min, x_max\]"),
        ({"dt": 0.0}, "dt must be"),
        ({"F": lambda x, u: x}, "F must be a casadi.Function"),
    ],
)
def test_bad_fields_are_named(changes: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        replace(problem()[4], **changes)


def test_f_and_F_must_agree_in_size() -> None:
    from etmpc_gym.mpc.symbolic import continuous_dynamics
    from etmpc_gym.robots import load_robot

    ocp = problem()[4]
    other = continuous_dynamics(load_robot("ur5").model)
    with pytest.raises(ValueError, match="f and F must take the same"):
        replace(ocp, f=other)
