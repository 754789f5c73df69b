from __future__ import annotations

import pytest

pytest.importorskip("stable_baselines3")

from agents.learned import ALGORITHMS, DEFAULT_ALGO_KWARGS, TrainConfig


def test_bad_settings_name_what_is_allowed() -> None:
    with pytest.raises(ValueError, match="algo"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="n_envs"):
        TrainConfig(n_envs=0)
    with pytest.raises(ValueError, match="vec_env"):
        TrainConfig(vec_env="threads")
    with pytest.raises(ValueError, match="solve_penalty"):
        TrainConfig(env_kwargs={"solve_penalty": -1.0})
    with pytest.raises(TypeError, match="TriggerFeatures"):
        TrainConfig(features={"floor": 1e-6})


def test_hyperparameters_override_the_defaults_key_by_key() -> None:
    config = TrainConfig(algo="dqn", algo_kwargs={"batch_size": 32})
    assert config.hyperparameters() == {**DEFAULT_ALGO_KWARGS["dqn"], "batch_size": 32}
    assert set(DEFAULT_ALGO_KWARGS) == set(ALGORITHMS)


def test_a_rollout_never_exceeds_the_training_budget() -> None:
    short = TrainConfig(algo="ppo", total_timesteps=256, n_envs=2).hyperparameters()
    assert short["n_steps"] * 2 == 256 and short["batch_size"] <= 256
    full = TrainConfig(algo="ppo", total_timesteps=100_000, n_envs=2).hyperparameters()
    assert full["n_steps"] == DEFAULT_ALGO_KWARGS["ppo"]["n_steps"]
    # what the user sets stays as set
    mine = TrainConfig(algo="ppo", total_timesteps=256, n_envs=2, algo_kwargs={"n_steps": 512})
    assert mine.hyperparameters()["n_steps"] == 512
