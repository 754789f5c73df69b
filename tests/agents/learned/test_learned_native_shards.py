"""`ShardedNativeVecEnv`: native batches in several processes, against one `NativeVecEnv` per share."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from learned_cases import ENV_KWARGS, make_config

from agents.learned.native_shards import ShardedNativeVecEnv
from agents.learned.native_vec import NativeVecEnv
from etmpc_gym.errors import GuaranteeWarning

ENV_ID = "etmpc_gym/TwoLinkArmTrigger-v0"
KWARGS = {**ENV_KWARGS, "compile": False}


def _rollout(venv, actions: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, list]:
    venv.seed(seed)
    observations, rewards, infos = [venv.reset()], [], []
    for action in actions:
        obs, reward, _, info = venv.step(action)
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
    venv.close()
    return np.array(observations), np.array(rewards), infos


def test_each_share_is_the_native_batch_of_its_seed() -> None:
    actions = np.array([[1, 0, 0], [0, 1, 1], [1, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 0]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        sharded = ShardedNativeVecEnv(ENV_ID, 3, 2, KWARGS, max_episode_steps=4)
        assert sharded.n_shards == 2 and [len(s) for s in sharded.shares] == [2, 1]
        assert sharded.get_attr("num_envs") == [2, 2, 1]  # each environment answers for its batch
        obs, rewards, infos = _rollout(sharded, actions, seed=5)
        first = _rollout(NativeVecEnv(ENV_ID, 2, KWARGS, max_episode_steps=4), actions[:, :2], seed=5)
        second = _rollout(NativeVecEnv(ENV_ID, 1, KWARGS, max_episode_steps=4), actions[:, 2:], seed=7)
    np.testing.assert_array_equal(obs[:, :2], first[0])
    np.testing.assert_array_equal(obs[:, 2:], second[0])  # seeded with seed + its first rank
    np.testing.assert_array_equal(rewards, np.concatenate([first[1], second[1]], axis=1))
    ended = infos[3]  # the 4-step limit: every episode ends at the fourth step, in every share
    assert all(info["TimeLimit.truncated"] and info["episode"]["l"] == 4 for info in ended)
    assert ended[2]["episode"]["r"] == second[2][3][0]["episode"]["r"]


def test_bad_shard_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="n_workers must be an integer in"):
        ShardedNativeVecEnv(ENV_ID, 2, 3, KWARGS)


def test_training_on_two_native_batches(tmp_path) -> None:
    from agents.learned import train

    config = make_config(
        "ppo", n_envs=4, n_workers=2, vec_env="native", eval_freq=0, checkpoint_freq=0, total_timesteps=256
    )
    result = train(config, tmp_path)
    assert result.final.exists() and result.timesteps >= 256


def test_a_dead_worker_is_named() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        venv = ShardedNativeVecEnv(ENV_ID, 2, 2, KWARGS, max_episode_steps=4)
    try:
        venv.reset()
        venv.processes[0].kill()
        venv.processes[0].join()
        with pytest.raises(RuntimeError, match=r"native batch 2 \(environments 1..1\) died"):
            venv.step(np.zeros(2, dtype=np.int64))
    finally:
        venv.close()
