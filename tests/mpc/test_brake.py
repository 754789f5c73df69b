"""The brake the trigger environment applies without a plan outside the terminal region."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import etmpc_gym  # noqa: F401
from etmpc_gym.dynamics import Plant
from etmpc_gym.mpc.brake import BrakeLaw
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot

TWO_LINK = load_robot("two_link")
DT = 0.05


def _step(robot, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return Plant(robot.model, DT).nominal_step(x, u)


@pytest.mark.parametrize("name", ["two_link", "ur5"])
def test_at_rest_it_holds_the_arm_where_it_is(name: str) -> None:
    robot = load_robot(name)
    brake = BrakeLaw(robot, DT)
    q = 0.5 * (robot.q_min + robot.q_max) + 0.1
    x = np.concatenate([q, np.zeros(robot.nv)])
    x_next = _step(robot, x, brake(x))
    assert np.max(np.abs(x_next - x)) < 1e-6


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
    st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
)
def test_unsaturated_it_halves_the_speed_per_step(q_frac: list[float], v_frac: list[float]) -> None:
    robot = TWO_LINK
    q = 0.5 * (robot.q_min + robot.q_max) + 0.4 * np.array(q_frac) * (robot.q_max - robot.q_min) / 2
    v = 0.2 * np.array(v_frac) * robot.v_max
    x = np.concatenate([q, v])
    brake = BrakeLaw(robot, DT)
    u = brake(x)
    assert np.all(u >= robot.u_min) and np.all(u <= robot.u_max)
    if np.all(np.abs(u) < robot.u_max):  # the law as written, no saturation
        v_next = _step(robot, x, u)[robot.nq :]
        assert np.linalg.norm(v_next) <= 0.6 * np.linalg.norm(v) + 1e-3


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="dt"):
        BrakeLaw(TWO_LINK, 0.0)
    with pytest.raises(ValueError, match="rate"):
        BrakeLaw(TWO_LINK, DT, rate=1.5)


def test_a_non_finite_state_gets_a_finite_input() -> None:
    u = BrakeLaw(TWO_LINK, DT)(np.full(4, np.nan))
    assert np.all(np.isfinite(u))


def test_without_a_plan_outside_phi_the_trigger_env_brakes_instead_of_flinging() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(horizon=15)).unwrapped
    robot = env.torque_env.robot
    start = np.concatenate([0.5 * (robot.q_min + robot.q_max), 0.5 * robot.v_max])
    env.reset(seed=0, options={"state": start})
    real = env.mpc.solve
    env.mpc.solve = lambda x, **kw: real(np.full(robot.nx, np.nan))  # every solve fails
    speeds = []
    for _ in range(8):
        _, _, _, _, info = env.step(1)
        assert info["solve_failed"] and info["hold_source"] == "fallback"
        assert info["constraint_violation"] == 0.0
        speeds.append(np.linalg.norm(env._x[robot.nq :]))
    assert speeds[-1] < 0.1 * np.linalg.norm(start[robot.nq :])


def test_an_infeasible_ocp_recovers_with_the_relaxed_plan_and_then_solves() -> None:
    import warnings

    from etmpc_gym.errors import GuaranteeWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0",
            mpc_settings=MPCSettings(horizon=8),
            disturbance="uniform",
            disturbance_bound=0.01,
        ).unwrapped
    env.reset(seed=0)
    infos = [env.step(0)[4] for _ in range(20)]
    first = infos[0]
    assert first["solve_failed"] and first["recovered"] and first["hold_source"] == "recovery"
    # The recovery plan is not tightened: the disturbance may push the state out of X, by about its size
    assert max(i["constraint_violation"] for i in infos) < 0.01
    assert any(i["solved"] and not i["solve_failed"] for i in infos)  # the OCP becomes feasible
    # every failed step was either recovered or held what was left of the recovery plan
    assert all(i["hold_source"] != "fallback" for i in infos)
