"""Tests for the robots' limits and their defaults (`etmpc_gym.robot_limits`)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from etmpc_gym.robots import load_robot


def test_missing_limits_get_documented_defaults() -> None:
    robot = load_robot("double_pendulum")
    np.testing.assert_allclose(robot.q_min, -math.pi)
    np.testing.assert_allclose(robot.q_max, math.pi)
    np.testing.assert_allclose(robot.v_max, 5.0)
    assert len(robot.defaulted_limits) == 6
    # Default effort: twice the largest gravity torque, so the arm can hold itself anywhere.
    data = robot.model.createData()
    for q in np.random.default_rng(1).uniform(-math.pi, math.pi, size=(200, 2)):
        tau = pin.computeGeneralizedGravity(robot.model, data, q)
        assert np.all(np.abs(tau) <= robot.tau_max / 2 + 1e-3)
    assert np.all(robot.tau_max >= 1.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, [1.0, 2.0, 3.0]])
def test_bad_effort_override(bad: object) -> None:
    with pytest.raises(ValueError, match="effort_limit"):
        load_robot("two_link", effort_limit=bad)
