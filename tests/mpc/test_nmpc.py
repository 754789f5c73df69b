"""Tests for the facade `RobustNMPC` (`etmpc_gym.mpc.nmpc`): closed loops, predictions, settings."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from two_link_problem import N_TEST

import etmpc_gym  # noqa: F401
from etmpc_gym.dynamics import Plant
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.controller import NMPCController
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings


def test_nominal_closed_loop_reaches_the_goal() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    controller = NMPCController(env, horizon=N_TEST)
    obs, _ = env.reset(seed=0)
    for _ in range(env.spec.max_episode_steps):
        action, _ = controller.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        assert info["constraint_violation"] <= 1e-9  # the plan rides the velocity limit
        if terminated or truncated:
            break
    assert info["distance"] < 1e-3
    assert controller.failures == 0


def test_robust_closed_loop_never_leaves_X(two_link) -> None:
    probe = RobustNMPC(two_link, horizon=N_TEST, robust=False)
    bound = min(probe.robust_bound, 0.02)
    assert bound > 0
    for seed in range(3):
        env = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance="uniform", disturbance_bound=bound)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)  # the cap warning, if any, is tested elsewhere
            controller = NMPCController(env, horizon=N_TEST)
        obs, _ = env.reset(seed=seed)
        for _ in range(120):
            action, _ = controller.predict(obs)
            obs, _, terminated, truncated, info = env.step(action)
            assert info["constraint_violation"] <= 1e-9
            assert not terminated


def test_plan_predictions_are_the_plant_map(mpc, two_link) -> None:
    plan = mpc.solve(two_link.x_start, warm_start=False)
    assert plan.success, plan.status
    assert plan.u.shape == (N_TEST, 2) and plan.x.shape == (N_TEST + 1, 4)
    plant = Plant(two_link.model, 0.05)
    x = two_link.x_start
    for k in range(N_TEST):
        x = plant.nominal_step(x, plan.u[k])
        np.testing.assert_allclose(plan.x[k + 1], x, atol=1e-8)
    np.testing.assert_allclose(mpc.predict(two_link.x_start, plan.u), plan.x, atol=1e-10)
    assert math.isclose(mpc.objective(plan), plan.cost, rel_tol=1e-9)
    assert np.all(plan.u <= two_link.u_max + 1e-9) and np.all(plan.u >= two_link.u_min - 1e-9)
    assert plan.wall_time > 0 and plan.solver_time > 0 and plan.iterations >= 1


def test_controller_falls_back_on_failure() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    controller = NMPCController(env, horizon=N_TEST)
    obs, _ = env.reset(seed=0)
    good, _ = controller.predict(obs)
    plan = controller.last_plan
    action, _ = controller.predict(np.full(4, np.nan))
    np.testing.assert_array_equal(action, plan.u[1])
    assert controller.failures == 1
    assert good.shape == (2,)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"horizon": 0}, "horizon"),
        ({"dt": 0.0}, "dt must be"),
        ({"Q": -np.eye(4)}, "Q must be positive definite"),
        ({"R": [1.0, 0.0]}, "R must be positive definite"),
        ({"backend": "acados"}, "backend must be one of"),
        ({"qp_solver": "osqp"}, "qp_solver must be one of"),
        ({"terminal": "box"}, "terminal must be one of"),
        ({"disturbance_bound": -1.0}, "disturbance_bound"),
        ({"real_time_iteration": True, "backend": "ipopt"}, "real_time_iteration"),
        ({"safety_factor": 0.5}, "safety_factor"),
    ],
)
def test_bad_settings(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MPCSettings(**kwargs)


@pytest.mark.parametrize("settings", ["fast", 20, ["horizon", 10]])
def test_settings_that_are_not_mpc_settings_are_named(two_link, settings) -> None:
    # Not "replace() should be called on dataclass instances" from deep inside the constructor.
    message = r"mpc_settings=\) must be an MPCSettings or a mapping.*MPCSettings\(horizon=10\)"
    with pytest.raises(TypeError, match=message):
        RobustNMPC(two_link, settings)
    for env_id in ("etmpc_gym/TwoLinkArmTrigger-v0", "etmpc_gym/TwoLinkArmReachTrigger-v0"):
        with pytest.raises(TypeError, match=message):
            gym.make(env_id, mpc_settings=settings)


def test_a_mapping_of_fields_is_taken_as_settings_as_config_files_give_them() -> None:
    from etmpc_gym.mpc.settings import settings_or_default

    settings = settings_or_default({"horizon": 10, "feedback_input_fraction": [1.0, 0.3]})
    assert settings == MPCSettings(horizon=10, feedback_input_fraction=(1.0, 0.3))
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings={"horizon": 4, "compile": False})
    assert env.unwrapped.mpc.settings.horizon == 4
    with pytest.raises(TypeError, match=r"unknown NMPC settings \['horizn'\].*'horizon'"):
        settings_or_default({"horizn": 10})
    with pytest.raises(ValueError, match="horizon"):
        settings_or_default({"horizon": 0})


def test_weights_in_the_settings_must_be_the_environments(two_link) -> None:
    # The NMPC optimises the environment's stage cost (its reward): other weights in the settings were
    # silently replaced by the environment's.
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    heavy = MPCSettings(horizon=N_TEST, Q=np.diag([10.0, 10.0, 1.0, 1.0]))
    with pytest.raises(
        ValueError, match=r"settings' Q differs from the environment's.*gym\.make\(\.\.\., Q="
    ):
        RobustNMPC.for_env(env, heavy)
    with pytest.raises(ValueError, match="settings' R differs"):
        gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(R=np.eye(2)))
    weighted = gym.make("etmpc_gym/TwoLinkArm-v0", Q=np.diag([10.0, 10.0, 1.0, 1.0]))
    np.testing.assert_array_equal(RobustNMPC.for_env(weighted, heavy).cost.Q, heavy.Q)  # the same: fine
    assert RobustNMPC.for_env(env, heavy, Q=env.unwrapped.cost.Q).cost.Q[0, 0] == 1.0  # an override wins
