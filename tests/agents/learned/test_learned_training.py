from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from learned_cases import actions, make_config, make_env, observations

from agents.learned import LearnedTrigger, load_metadata, resolve_model, train


def test_ppo_trains_end_to_end_and_reloads(ppo_run) -> None:
    assert ppo_run.timesteps >= 256
    for directory in (ppo_run.best, ppo_run.final):
        assert {"model.zip", "vecnormalize.pkl", "metadata.json"} <= {p.name for p in directory.iterdir()}
    assert list((ppo_run.out / "checkpoints").glob("model_*_steps.zip"))
    assert list((ppo_run.out / "tb").rglob("events.out.tfevents.*"))
    assert (ppo_run.out / "eval" / "evaluations.npz").exists()
    meta = load_metadata(ppo_run.out)
    assert meta["observation_shape"] == [20] and meta["feature_shape"] == [15]
    assert meta["env_id"] == "etmpc_gym/TwoLinkArmTrigger-v0" and meta["robot"] == "two_link"
    assert meta["solve_penalty"] == 0.001 and meta["algo"] == "ppo"

    env = make_env()
    obs = observations(env)
    first = LearnedTrigger(env, ppo_run.out)
    second = LearnedTrigger(env, ppo_run.best / "model.zip")
    expected = actions(first, obs)
    np.testing.assert_array_equal(expected, actions(second, obs))
    batch, _ = first.predict(obs, episode_start=np.ones(len(obs), bool))
    np.testing.assert_array_equal(batch, expected)
    assert batch.dtype == np.int64 and set(np.unique(batch)) <= {0, 1}
    checkpoint = next((ppo_run.out / "checkpoints").glob("model_*_steps.zip"))
    model, _, stats = resolve_model(checkpoint)
    assert stats is not None and stats.name.startswith("model_vecnormalize_")
    assert set(actions(LearnedTrigger(env, checkpoint), obs)) <= {0, 1}


def test_dqn_trains_end_to_end(tmp_path) -> None:
    run = train(make_config("dqn", normalize=False), tmp_path)
    assert run.timesteps >= 256 and run.best is not None
    assert not (run.final / "vecnormalize.pkl").exists()
    env = make_env()
    agent = LearnedTrigger(env, tmp_path)
    assert agent.metadata["algo"] == "dqn" and agent.normalizer is None
    obs = observations(env, 20)
    np.testing.assert_array_equal(actions(agent, obs), actions(LearnedTrigger(env, run.best), obs))
