"""A failed solve at a self-triggered measurement: the old plan is held with its feedback on that measurement.

Between measurements the tube's feedback acts on the predicted state, where it is zero (open-loop holds).
When the solve at a measurement fails and nothing replaces the plan, the environment has just measured:
the next step holds the old plan with its feedback on the measured state, as the event-triggered
environment does. Held open loop instead, a large kick went uncorrected and the arm drifted out of reach of
every later solve (measured on the benchmark's impulse task: every solve failed from the fifth step on).
"""

from __future__ import annotations

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest

from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.trigger.self_env import SelfTriggerEnv


@pytest.fixture(scope="module")
def env() -> SelfTriggerEnv:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            "etmpc_gym/TwoLinkArmSelfTrigger-v0",
            mpc_settings={"tightening": "feedback"},
            disturbance="uniform",
            disturbance_bound=0.02,
            report_timing=False,
        ).unwrapped
    assert env.mpc.ancillary is not None
    return env


def _fail_next_solves(monkeypatch: pytest.MonkeyPatch, env: SelfTriggerEnv) -> None:
    """Every OCP solve fails (no plan, no warm start), the tube's rescue finds nothing."""
    mpc, real = env.mpc, env.mpc.solve

    def failing(x, *, shift=1, warm_start=True, relaxed=False):
        plan = real(x, shift=shift, warm_start=warm_start, relaxed=relaxed)
        if relaxed:
            return plan
        mpc.reset()
        return dataclasses.replace(plan, success=False, status="Maximum_Iterations_Exceeded")

    monkeypatch.setattr(mpc, "solve", failing)
    monkeypatch.setattr(env.trigger, "_rescue", lambda x: None)


def test_a_failed_measurement_holds_the_old_plan_with_feedback(env, monkeypatch) -> None:
    env.reset(seed=2)
    inner = env.trigger
    env.step(1)  # a hold of 2 steps open loop, then a measurement and a good solve
    assert env.decision_valid
    plan_u, xhat = inner.plan.u.copy(), inner.plan_prediction.copy()
    gains = env.mpc.ancillary_gains(xhat, plan_u)
    _fail_next_solves(monkeypatch, env)
    env.step(2)  # 3 steps open loop along the plan; the measurement's solve then fails
    assert not env.decision_valid and inner.plan_age == 3
    x_measured = inner.measured_state.copy()
    _, _, _, _, info = env.step(4)  # the failed decision holds the plan one step, then measures again
    assert info["solve_failed"] and info["forced"] == "solve_failed" and info["steps"] == 1
    robot = env.torque_env.robot
    expected = np.clip(plan_u[3] + gains[3] @ (x_measured - xhat[3]), robot.u_min, robot.u_max)
    np.testing.assert_allclose(info["inputs"][0], expected, rtol=0, atol=1e-9)
    assert not np.allclose(info["inputs"][0], plan_u[3], rtol=0, atol=1e-6)  # not the open-loop input
