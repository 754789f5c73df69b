"""`NMPCController` after a failed solve: the shifted plan, `h(x)` only near the goal, else the brake."""

from __future__ import annotations

import dataclasses
import logging

import gymnasium as gym
import numpy as np
import pytest
from two_link_problem import N_TEST

import etmpc_gym  # noqa: F401
from etmpc_gym.mpc.brake import BrakeLaw
from etmpc_gym.mpc.controller import NMPCController
from etmpc_gym.mpc.nmpc import Plan
from etmpc_gym.mpc.settings import MPCSettings


def _fail_from_now_on(controller: NMPCController) -> None:
    """Make every further solve fail (the iterate of a failed solve must never be applied)."""
    solve = controller.mpc.solve

    def failing(x: np.ndarray, **kwargs) -> Plan:
        plan = solve(x, **kwargs)
        return dataclasses.replace(plan, u=np.full_like(plan.u, 1e6), success=False, status="forced")

    controller.mpc.solve = failing


@pytest.fixture(scope="module")
def env() -> gym.Env:
    return gym.make("etmpc_gym/TwoLinkArm-v0")


def test_failed_solves_use_the_shifted_plan_then_brake_far_from_the_goal(env, caplog) -> None:
    controller = NMPCController(env, horizon=N_TEST)
    obs, _ = env.reset(seed=0)
    controller.predict(obs)
    plan = controller.last_plan
    assert controller.last_fallback is None
    _fail_from_now_on(controller)
    robot = controller.mpc.robot
    x = obs
    with caplog.at_level(logging.WARNING, logger="etmpc_gym.mpc.controller"):
        for m in range(1, N_TEST):
            action, _ = controller.predict(x)
            np.testing.assert_array_equal(action, plan.u[m])  # no ancillary feedback in this mode
            assert controller.last_fallback == "plan"
            x = plan.x[m + 1]
    assert "forced" in caplog.text and "plan fallback" in caplog.text
    # The plan is used up, the start is far outside the terminal set: h(x) is not applied there.
    moving = np.r_[robot.x_start[: robot.nq], 0.8 * robot.x_max[robot.nq :]]
    assert not controller.mpc.terminal.contains(moving)
    action, _ = controller.predict(moving)
    assert controller.last_fallback == "brake"
    assert not np.allclose(action, controller.mpc.local_control(moving))
    assert np.all(action >= robot.u_min) and np.all(action <= robot.u_max)
    np.testing.assert_allclose(action, BrakeLaw(robot, controller.mpc.settings.dt)(moving))
    assert controller.failures == N_TEST
    assert controller.fallbacks == {"plan": N_TEST - 1, "terminal": 0, "brake": 1}
    controller.reset()
    assert controller.failures == 0 and controller.last_fallback is None


def test_brake_slows_the_arm_and_keeps_it_in_X(env) -> None:
    controller = NMPCController(env, horizon=N_TEST)
    robot = controller.mpc.robot
    x = np.r_[robot.x_start[: robot.nq], 0.8 * robot.x_max[robot.nq :]]
    speeds = [np.linalg.norm(x[robot.nq :])]
    for _ in range(40):
        x = np.asarray(controller.mpc.F(x, controller.brake(x))).ravel()
        speeds.append(np.linalg.norm(x[robot.nq :]))
        assert np.all(x >= robot.x_min) and np.all(x <= robot.x_max)
    assert speeds[-1] < 0.05 * speeds[0]


def test_terminal_controller_only_inside_the_terminal_set(env) -> None:
    controller = NMPCController(env, horizon=N_TEST)
    _fail_from_now_on(controller)  # no good plan at all
    near = controller.mpc.cost.x_goal + 1e-3
    assert controller.mpc.terminal.contains(near)
    action, _ = controller.predict(near)
    assert controller.last_fallback == "terminal"
    np.testing.assert_allclose(action, controller.mpc.local_control(near))


def test_feedback_tube_fallback_applies_the_ancillary_feedback() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance="uniform", disturbance_bound=0.005)
    # N = 20: the tube's design region is narrow, and at the tests' N = 15 the cold first solve runs out
    # of iterations (the premise here is a good first plan).
    settings = MPCSettings(tightening="feedback", feedback_input_fraction=(1.0, 0.5), horizon=20)
    controller = NMPCController(env, settings)
    obs, _ = env.reset(seed=0)
    controller.predict(obs)
    plan = controller.last_plan
    assert plan.success
    _fail_from_now_on(controller)
    x = plan.x[1] + np.array([0.0, 0.0, 0.004, -0.003])  # a disturbed measurement
    action, _ = controller.predict(x)
    K = controller.mpc.ancillary_gains(plan.x, plan.u)[1]
    robot = controller.mpc.robot
    np.testing.assert_allclose(action, np.clip(plan.u[1] + K @ (x - plan.x[1]), robot.u_min, robot.u_max))
    assert not np.allclose(action, plan.u[1])
    assert controller.last_fallback == "plan"


def test_non_finite_measurement_and_bad_brake_rate(env) -> None:
    controller = NMPCController(env, horizon=N_TEST)
    action, _ = controller.predict(np.full(4, np.nan))  # no plan yet, nothing measurable
    assert controller.last_fallback == "brake" and np.all(np.isfinite(action))
    with pytest.raises(ValueError, match="rate"):
        NMPCController(env, horizon=N_TEST, brake_rate=0.0)


def test_sb3_evaluate_policy_runs_the_controller() -> None:
    # evaluate_policy wraps the environment in a one-environment VecEnv: observations come as (1, nx).
    evaluation = pytest.importorskip("stable_baselines3.common.evaluation")
    short = gym.make("etmpc_gym/TwoLinkArm-v0", max_episode_steps=5)
    controller = NMPCController(short, horizon=N_TEST)
    mean, _ = evaluation.evaluate_policy(controller, short, n_eval_episodes=1, warn=False)
    obs, _ = short.reset(seed=0)
    controller.reset()
    single, _ = controller.predict(obs)
    controller.reset()
    batch, _ = controller.predict(obs[None])
    assert batch.shape == (1, 2) and np.isfinite(mean)
    np.testing.assert_array_equal(batch[0], single)
    with pytest.raises(ValueError, match="one environment"):
        controller.predict(np.stack([obs, obs]))  # one warm start and fallback plan: one environment
