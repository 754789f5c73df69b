"""`NativeVecEnv`: the native trigger vector environment behind SB3's `VecEnv`, and a training run on it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from learned_cases import ENV_KWARGS, make_config, make_env

from agents.learned.features import TriggerFeatures
from agents.learned.native_vec import NativeVecEnv
from etmpc_gym.errors import GuaranteeWarning

ENV_ID = "etmpc_gym/TwoLinkArmTrigger-v0"


@pytest.fixture
def venv():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = NativeVecEnv(ENV_ID, 3, {**ENV_KWARGS, "compile": False}, max_episode_steps=5, info_keys=None)
    yield env
    env.close()


def test_sb3_conventions(venv) -> None:
    from stable_baselines3.common.env_checker import check_env  # noqa: F401  (SB3 importable)

    venv.seed(4)
    obs = venv.reset()
    assert obs.shape == (3, TriggerFeatures.size(4)) and obs.dtype == np.float32
    assert obs in venv.observation_space or venv.observation_space.shape == obs.shape[1:]
    for step in range(5):
        obs, rewards, dones, infos = venv.step(np.array([1, 0, step % 2]))
        assert rewards.shape == (3,) and len(infos) == 3
    assert dones.all()  # the 5-step limit, all at once
    for info in infos:
        assert info["TimeLimit.truncated"] and info["episode"]["l"] == 5
        assert info["terminal_observation"].shape == obs.shape[1:]
        assert "n_solves" in info and "reward_cost" in info
    assert not np.allclose(infos[0]["terminal_observation"], obs[0])  # obs are the reset's
    assert venv.get_attr("num_envs") == [3, 3, 3] and venv.env_is_wrapped(object) == [False] * 3


def test_the_returns_are_the_episode_rewards(venv) -> None:
    venv.reset()
    total = np.zeros(3)
    for _ in range(5):
        _, rewards, _, infos = venv.step(np.zeros(3, dtype=np.int64))
        total += rewards
    for i, info in enumerate(infos):
        assert info["episode"]["r"] == pytest.approx(total[i], abs=1e-5)


def test_same_seed_same_run() -> None:
    runs = []
    for _ in range(2):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)
            env = NativeVecEnv(ENV_ID, 2, {**ENV_KWARGS, "compile": False}, max_episode_steps=4)
        env.seed(1)
        rows = [env.reset()]
        for _ in range(6):
            rows.append(env.step(np.array([0, 1]))[0])
        runs.append(np.array(rows))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_an_id_without_a_native_vector_env_is_refused() -> None:
    with pytest.raises(ValueError, match="vector_entry_point"):
        NativeVecEnv("etmpc_gym/TwoLinkArmReach-v0", 2)


def test_a_tiny_ppo_run_on_the_native_vector_env(tmp_path) -> None:
    from agents.learned import LearnedTrigger, train

    config = make_config(
        "ppo", n_envs=4, vec_env="native", eval_freq=0, checkpoint_freq=0, total_timesteps=256
    )
    result = train(config, tmp_path)
    assert result.final.exists() and result.best is None
    env = make_env()
    agent = LearnedTrigger(env, result.model)  # the model loads onto the single environment
    obs, _ = env.reset(seed=0)
    assert int(agent.predict(obs)[0]) in (0, 1)


def test_the_config_names_native() -> None:
    with pytest.raises(ValueError, match="native"):
        make_config("ppo", vec_env="threads")
