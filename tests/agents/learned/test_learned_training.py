from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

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


def test_the_worker_split_does_not_change_the_model(ppo_run, tmp_path) -> None:
    from stable_baselines3 import PPO

    # the same two environments stepped by one worker process, with whole infos, instead of one in the
    # training process and one in a worker, sending only the keys that are read; the evaluation (two
    # episodes side by side) in the training process, the training waiting, instead of in the background:
    # it selects the same best model and never touches the training
    config = make_config(
        "ppo",
        n_envs=2,
        n_workers=1,
        in_process=False,
        info_keys=None,
        n_eval_envs=2,
        n_eval_episodes=2,
        background_eval=False,
    )
    one = train(config, tmp_path)
    for model in ("final", "best"):
        first = PPO.load(ppo_run.out / model / "model.zip").policy.state_dict()
        second = PPO.load(one.out / model / "model.zip").policy.state_dict()
        assert first.keys() == second.keys()
        for key in first:
            assert torch.equal(first[key], second[key]), (model, key)
    assert one.best_mean_reward == ppo_run.best_mean_reward
    metadata = [load_metadata(run.best) for run in (one, ppo_run)]
    for meta in metadata:
        meta.pop("wall_time_s")
    assert metadata[0] == metadata[1] and metadata[0]["best_mean_reward"] == one.best_mean_reward
    background = np.load(ppo_run.out / "eval" / "evaluations.npz")
    waited = np.load(one.out / "eval" / "evaluations.npz")
    assert background.files == waited.files
    for name in background.files:
        np.testing.assert_array_equal(background[name], waited[name])
    assert not (ppo_run.out / "eval" / "pending").exists()  # the candidates not selected are gone
    # the same statistics (the pickles differ in bytes: one run's spaces came through a pipe)
    stats = [pickle.loads((run.final / "vecnormalize.pkl").read_bytes()) for run in (one, ppo_run)]
    for name in ("obs_rms", "ret_rms"):
        left, right = (getattr(s, name) for s in stats)
        np.testing.assert_array_equal(left.mean, right.mean)
        np.testing.assert_array_equal(left.var, right.var)
        assert left.count == right.count
    assert stats[0].observation_space == stats[1].observation_space
    evaluations = np.load(one.out / "eval" / "evaluations.npz")
    assert evaluations["results"].shape == (2, 2) and one.best is not None  # at 128 and 256 steps


def test_the_episode_statistics_reach_the_log(ppo_run) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # the step infos that the workers send (TRAINING_INFO_KEYS) carry what SB3 and the training log
    (events,) = {path.parent for path in (ppo_run.out / "tb").rglob("events.out.tfevents.*")}
    log = EventAccumulator(str(events))
    log.Reload()
    for tag in ("rollout/ep_solves", "rollout/ep_cost", "rollout/ep_rew_mean", "rollout/ep_len_mean"):
        values = [event.value for event in log.Scalars(tag)]
        assert values and all(np.isfinite(values)), tag
    assert all(event.value >= 1 for event in log.Scalars("rollout/ep_solves"))  # the forced first solve
    assert all(event.value == 40 for event in log.Scalars("rollout/ep_len_mean"))


def test_the_timing_adds_up_to_the_time_in_learn(ppo_run) -> None:
    timing = ppo_run.timing
    phases = (timing.env_steps, timing.policy, timing.updates, timing.evaluation)
    assert timing.setup > 0 and all(p > 0 for p in phases)  # every phase ran (evaluation every 128 steps)
    assert sum(phases) == pytest.approx(timing.learn, rel=1e-6)
    assert timing.learn <= ppo_run.wall_time
    assert set(timing.as_dict()) == {"setup", "env_steps", "policy", "updates", "evaluation", "learn"}
    assert "env_steps" in timing.summary() and "%" in timing.summary()


def test_batched_optimizer_steps_give_the_same_model() -> None:
    from stable_baselines3 import A2C, PPO
    from stable_baselines3.common.env_util import make_vec_env as sb3_vec_env

    from agents.learned.training import batched_optimizer_steps

    for algo, kwargs in ((PPO, {"n_steps": 64, "batch_size": 32, "n_epochs": 3}), (A2C, {"n_steps": 8})):
        trained = []
        for batched in (False, True):
            env = sb3_vec_env("CartPole-v1", n_envs=2, seed=0)
            model = algo("MlpPolicy", env, seed=0, device="cpu", **kwargs)
            if batched:
                batched_optimizer_steps(model)
                assert all(group["foreach"] for group in model.policy.optimizer.param_groups)
            model.learn(256)
            trained.append(model.policy.state_dict())
        for key, value in trained[0].items():
            assert torch.equal(value, trained[1][key]), (algo.__name__, key)
    # a choice of the policy's optimizer_kwargs stays
    chosen = PPO("MlpPolicy", "CartPole-v1", policy_kwargs={"optimizer_kwargs": {"foreach": False}})
    batched_optimizer_steps(chosen)
    assert [group["foreach"] for group in chosen.policy.optimizer.param_groups] == [False]


def test_dqn_trains_end_to_end_and_calls_the_users_callbacks(tmp_path) -> None:
    from stable_baselines3.common.callbacks import BaseCallback

    class Count(BaseCallback):
        steps = 0

        def _on_step(self) -> bool:
            Count.steps += 1
            return True

    with pytest.raises(TypeError, match="BaseCallback"):
        train(make_config("dqn", normalize=False), tmp_path, callbacks=[print])
    run = train(make_config("dqn", normalize=False), tmp_path, callbacks=[Count()])
    assert Count.steps >= run.timesteps // make_config("dqn").n_envs
    assert run.timesteps >= 256 and run.best is not None
    assert not (run.final / "vecnormalize.pkl").exists()
    env = make_env()
    agent = LearnedTrigger(env, tmp_path)
    assert agent.metadata["algo"] == "dqn" and agent.normalizer is None
    obs = observations(env, 20)
    np.testing.assert_array_equal(actions(agent, obs), actions(LearnedTrigger(env, run.best), obs))


def _cartpole():
    import gymnasium as gym

    return gym.make("CartPole-v1", max_episode_steps=30)


def test_a_daemonic_process_steps_every_environment_itself(monkeypatch) -> None:
    """A sweep's cell is a daemonic process, which may not start any: no worker processes there."""
    import multiprocessing

    from agents.learned.training import make_vec_env

    monkeypatch.setattr(multiprocessing.current_process(), "daemon", True)
    venv = make_vec_env(_cartpole, 3, n_workers=2)
    try:
        assert venv.processes == [] and venv.in_process and venv.num_envs == 3
        venv.reset()
        _, rewards, _, _ = venv.step(np.zeros(3, dtype=int))
        assert rewards.shape == (3,)
    finally:
        venv.close()


def _unbuildable():
    raise RuntimeError("this evaluation environment cannot be built")


def test_a_failed_background_evaluator_is_an_error_not_a_wait(tmp_path) -> None:
    from agents.learned.evaluation import BackgroundEval

    evaluation = BackgroundEval(
        _unbuildable, 1, 1, 1, 0, tmp_path / "best", {}, tmp_path / "pending", normalize=False
    )
    try:
        assert not evaluation.gate.is_set()  # it waits for the end of a rollout
        evaluation._pending.append((1, tmp_path / "pending" / "1"))  # a result that never comes
        with pytest.raises(RuntimeError, match="evaluation process ended without an answer"):
            evaluation.on_training_end()  # opens the gate: the evaluator builds its environment, and fails
    finally:
        evaluation.close()
    assert not evaluation._process.is_alive() and not (tmp_path / "pending").exists()
