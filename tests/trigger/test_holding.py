"""The hold law and the fallback without a plan (`etmpc_gym.trigger.hold.HoldPolicy`)."""

from __future__ import annotations

import numpy as np
import pytest

from etmpc_gym.mpc import MPCSettings, RobustNMPC
from etmpc_gym.robots import load_robot
from etmpc_gym.trigger.hold import HoldPolicy

ROBOT = load_robot("two_link")


@pytest.fixture(scope="module")
def mpc() -> RobustNMPC:
    return RobustNMPC(ROBOT, MPCSettings(horizon=15))


def test_a_bad_mode_is_refused(mpc) -> None:
    with pytest.raises(ValueError, match="hold must be one of"):
        HoldPolicy(mpc, ROBOT, 0.05, "closed")


def test_open_loop_holds_the_plan_and_feedback_corrects_the_deviation(mpc) -> None:
    x, xhat, u = ROBOT.x_goal + 0.01, ROBOT.x_goal, np.array([1.0, -1.0])
    gains = np.full((ROBOT.nu, ROBOT.nx), 2.0)
    u_open, source = HoldPolicy(mpc, ROBOT, 0.05, "open_loop").held(x, u, xhat, gains)
    assert source == "plan" and u_open is u
    u_fb, source = HoldPolicy(mpc, ROBOT, 0.05, "feedback").held(x, u, xhat, gains)
    assert source == "feedback"
    np.testing.assert_allclose(u_fb, u + gains @ (x - xhat))


def test_without_a_plan_h_near_the_goal_and_the_brake_far_from_it(mpc) -> None:
    policy = HoldPolicy(mpc, ROBOT, 0.05, "open_loop")
    near = ROBOT.x_goal + 1e-3
    np.testing.assert_array_equal(policy.without_plan(near, in_phi=True), mpc.local_control(near))
    far = ROBOT.x_start
    assert np.any(np.abs(mpc.terminal.h(far)) > ROBOT.tau_max)  # h would saturate here
    np.testing.assert_array_equal(policy.without_plan(far, in_phi=False), policy.brake(far))
