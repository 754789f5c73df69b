"""The self-triggered environments: decisions at solves, open-loop holds, info, checkers, determinism."""

from __future__ import annotations

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.self_env import SelfTriggerEnv, decode_hold

SMALL = MPCSettings(horizon=5)
KWARGS = {"disturbance": "uniform", "disturbance_bound": 0.01, "mpc_settings": SMALL, "report_timing": False}


def make(env_id: str = "etmpc_gym/TwoLinkArmSelfTrigger-v0", **kwargs) -> SelfTriggerEnv:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make(env_id, **{**KWARGS, **kwargs}).unwrapped


@pytest.fixture(scope="module")
def env() -> SelfTriggerEnv:
    return make()


def test_registered_ids():
    ids = etmpc_gym.SELF_TRIGGER_ENV_IDS
    for name in ("TwoLinkArm", "UR5", "Panda", "Manipulator"):
        assert f"etmpc_gym/{name}SelfTrigger-v0" in ids
        assert f"etmpc_gym/{name}ReachSelfTrigger-v0" in ids


def test_action_space_and_bad_k(env):
    assert env.action_space == gym.spaces.Discrete(5)
    assert make(max_hold=3).action_space.n == 3
    for bad in (0, 6, 2.5, "2", True):
        with pytest.raises(ValueError, match="max_hold"):
            make(max_hold=bad)
    env.reset(seed=0)
    for bad in (-1, 5, 1.5, None, "1", np.array([1, 2])):
        with pytest.raises(ValueError, match=r"action must be an integer in 0\.\.4"):
            env.step(bad)
    assert decode_hold(np.int64(2), 5) == 3
    assert decode_hold(np.array([4]), 5) == 5


def test_refuses_measured_feedback():
    with pytest.raises(ValueError, match="hold='open_loop'"):
        make(hold="feedback")
    with pytest.raises(ValueError, match="dual_mode"):
        make(dual_mode=True)
    with pytest.raises(ValueError, match="measurement_penalty"):
        make(measurement_penalty=-1.0)


def test_hold_runs_the_plan_open_loop(env):
    obs, info = env.reset(seed=4)
    assert info["measurements"] == 1 and info["n_solves"] == 1
    plan_u = env.plan_inputs.copy()
    x0 = env.trigger._x.copy()
    obs, reward, terminated, truncated, info = env.step(3)  # k = 4
    assert info["k"] == 4 and info["steps"] == 4 and info["forced"] is None
    np.testing.assert_array_equal(info["inputs"], plan_u[:4])  # no measurement feedback
    assert info["states"].shape == (5, 4)
    np.testing.assert_array_equal(info["states"][0], x0)
    # the plant's own trajectory under those inputs and the recorded disturbances
    assert info["measurements"] == 2 and info["n_solves"] == 2 and info["solves"] == 1
    expected = info["reward_cost"] - env.solve_penalty - env.measurement_penalty
    assert reward == pytest.approx(expected)
    assert info["reward_cost"] == pytest.approx(-info["stage_costs"].sum() * env.torque_env.dt)
    assert info["violation_X"].shape == (4,) and info["max_violation_U"] == 0.0
    np.testing.assert_array_equal(obs[env.obs_slices["x"]], info["states"][-1])  # the decision's x


def test_feedback_tube_holds_the_plan():
    from benchmarks.robust_check import settings_for

    settings = dataclasses.replace(settings_for("two_link"), horizon=5)
    env = make(mpc_settings=settings, disturbance_bound=0.005)
    env.reset(seed=1)
    plan_u = env.plan_inputs.copy()
    _, _, _, _, info = env.step(2)
    np.testing.assert_allclose(info["inputs"], plan_u[:3], atol=0, rtol=0)


def test_episode_counts_plant_steps():
    env = make(episode_steps=7)
    env.reset(seed=0)
    total, truncated = 0, False
    while not truncated:
        _, _, _, truncated, info = env.step(2)
        total += info["steps"]
    assert total == 7 and 1 <= info["steps"] <= 3  # the last hold is cut at the episode end


def test_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(make())
    sb3_check_env(make())


def test_same_seed_same_trajectory():
    def run(env):
        obs, _ = env.reset(seed=23)
        rows, rng = [obs], np.random.default_rng(5)
        for _ in range(8):
            obs, reward, *_, info = env.step(int(rng.integers(5)))
            rows.append(np.concatenate([obs, info["states"].ravel(), [reward]]))
        return np.concatenate(rows)

    first = make()
    a, b = run(first), run(first)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, run(make()))


def test_reach_goal_switch_ends_the_hold():
    env = make("etmpc_gym/TwoLinkArmReachSelfTrigger-v0", goal_period=0.15)  # 3 steps
    env.reset(seed=2)
    _, _, _, _, info = env.step(4)
    assert info["steps"] == 3 and info["forced"] == "goal_switch"
    assert env.obs_slices["goal"].stop == env.observation_space.shape[0]


def test_reach_twin_passes_the_checkers():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    sb3_check_env(make("etmpc_gym/TwoLinkArmReachSelfTrigger-v0"))


def test_track_twin_passes_the_checkers_and_replays_with_either_terminal():
    from gymnasium.utils.env_checker import check_env

    # the default is the trigger environment's: the terminal cost only, no dual mode or cost check here
    plain = make("etmpc_gym/TwoLinkArmReachSelfTrigger-v0", task="track", episode_steps=20)
    assert plain.trigger.track_terminal == "cost"
    check_env(plain)
    env = make(
        "etmpc_gym/TwoLinkArmReachSelfTrigger-v0", task="track", track_terminal="moving", episode_steps=20
    )
    assert env.trigger.track_terminal == "moving"  # the certificates' terminal ingredients
    assert make("etmpc_gym/TwoLinkArmReachSelfTrigger-v0", task="reach").trigger.track_terminal is None
    with pytest.raises(ValueError, match="needs task='track'"):
        make("etmpc_gym/TwoLinkArmReachSelfTrigger-v0", task="reach", track_terminal="moving")
    check_env(env)

    def run():
        obs, _ = env.reset(seed=4)
        rows = [obs]
        for action in (2, 0, 4, 1):
            obs, reward, *_, info = env.step(action)
            rows.append(np.concatenate([obs, info["states"].ravel(), [reward]]))
            # tracking switches no goal: every hold runs its k steps
            assert info["forced"] is None
        return np.concatenate(rows)

    np.testing.assert_array_equal(run(), run())
