from __future__ import annotations

import pytest

pytest.importorskip("stable_baselines3")

from agents.learned import ALGORITHMS, DEFAULT_ALGO_KWARGS, TrainConfig
from agents.learned.config import DEFAULT_N_ENVS, DEFAULT_ROLLOUT, TRAINING_INFO_KEYS


def test_bad_settings_name_what_is_allowed() -> None:
    with pytest.raises(ValueError, match="algo"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="n_envs"):
        TrainConfig(n_envs=0)
    with pytest.raises(ValueError, match=r"n_workers must be None or an integer in \[1, n_envs = 2\]"):
        TrainConfig(n_envs=2, n_workers=3)
    with pytest.raises(ValueError, match="n_workers"):
        TrainConfig(n_workers=0)
    with pytest.raises(ValueError, match="n_eval_envs must be at most n_eval_episodes = 4, got 5"):
        TrainConfig(n_eval_envs=5)
    with pytest.raises(ValueError, match="vec_env"):
        TrainConfig(vec_env="threads")
    with pytest.raises(ValueError, match="solve_penalty"):
        TrainConfig(env_kwargs={"solve_penalty": -1.0})
    with pytest.raises(TypeError, match="TriggerFeatures"):
        TrainConfig(features={"floor": 1e-6})
    with pytest.raises(ValueError, match="info_keys must be None or a tuple of strings, got 'episode'"):
        TrainConfig(info_keys="episode")


def test_the_workers_send_what_the_training_reads_by_default() -> None:
    config = TrainConfig()
    assert config.info_keys == TRAINING_INFO_KEYS and config.in_process is True
    assert {"episode", "n_solves", "reward_cost"} <= set(TRAINING_INFO_KEYS)
    assert TrainConfig(info_keys=["episode"]).info_keys == ("episode",)  # stored as a tuple
    assert TrainConfig(info_keys=None).info_keys is None


def test_hyperparameters_override_the_defaults_key_by_key() -> None:
    config = TrainConfig(algo="dqn", algo_kwargs={"batch_size": 32})
    assert config.hyperparameters() == {**DEFAULT_ALGO_KWARGS["dqn"], "batch_size": 32}
    assert set(DEFAULT_ALGO_KWARGS) == set(ALGORITHMS)


def test_a_rollout_never_exceeds_the_training_budget() -> None:
    short = TrainConfig(algo="ppo", total_timesteps=256, n_envs=2).hyperparameters()
    assert short["n_steps"] * 2 == 256 and short["batch_size"] <= 256
    full = TrainConfig(algo="ppo", total_timesteps=100_000, n_envs=2).hyperparameters()
    assert full["n_steps"] * 2 == DEFAULT_ROLLOUT["ppo"]
    # what the user sets stays as set
    mine = TrainConfig(algo="ppo", total_timesteps=256, n_envs=2, algo_kwargs={"n_steps": 512})
    assert mine.hyperparameters()["n_steps"] == 512


def test_the_number_of_environments_defaults_per_algorithm() -> None:
    assert TrainConfig().n_envs == DEFAULT_N_ENVS["ppo"] == 8
    assert TrainConfig(algo="dqn").n_envs == DEFAULT_N_ENVS["dqn"] == 2
    assert TrainConfig(algo="a2c", n_envs=4).n_envs == 4
    assert set(DEFAULT_N_ENVS) == set(ALGORITHMS)
    # the evaluation's episodes side by side, at most as many environments as episodes
    assert TrainConfig().n_eval_envs == 4 and TrainConfig(n_eval_episodes=2).n_eval_envs == 2
    assert TrainConfig(n_eval_envs=1).n_eval_envs == 1


def test_an_on_policy_update_sees_the_same_rollout_whatever_the_number_of_environments() -> None:
    for n_envs in (1, 2, 8):
        ppo = TrainConfig(algo="ppo", n_envs=n_envs, total_timesteps=80_000).hyperparameters()
        assert ppo["n_steps"] * n_envs == 1024 and ppo["batch_size"] == 256
    # the settings recorded with models trained on two environments before the rollout was a total
    assert TrainConfig(algo="ppo", n_envs=2).hyperparameters() == {
        "n_steps": 512,
        "batch_size": 256,
        "n_epochs": 10,
        "gamma": 0.99,
        "learning_rate": 3e-4,
    }
    assert TrainConfig(algo="a2c", n_envs=2).hyperparameters() == {"n_steps": 16, "gamma": 0.99}
    assert TrainConfig(algo="ppo", algo_kwargs={"n_steps": 64}).hyperparameters()["n_steps"] == 64
    assert "n_steps" not in TrainConfig(algo="dqn").hyperparameters()
