from __future__ import annotations

import json
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import etmpc_gym  # noqa: F401
from agents.learned import (
    LearnedTrigger,
    TrainConfig,
    TriggerFeatures,
    TriggerFeaturesWrapper,
    load_metadata,
    resolve_model,
    train,
)
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings

# The shortest horizon that is feasible from the start; under a disturbance above the (tiny) robust bound
# the tightened problem fails to solve at times (slow), so the tests use the nominal OCP as test_trigger does.
SMALL = MPCSettings(horizon=15, robust=False)
ENV_KWARGS = {
    "disturbance": "uniform",
    "disturbance_bound": 0.01,
    "mpc_settings": SMALL,
    "solve_penalty": 0.001,
}
TINY = {
    "ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 2},
    "dqn": {"learning_starts": 50, "buffer_size": 1_000, "train_freq": 4, "target_update_interval": 50},
}


def _env(**kwargs) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make("etmpc_gym/TwoLinkArmTrigger-v0", **{**ENV_KWARGS, **kwargs})


def _config(algo: str, **kwargs) -> TrainConfig:
    defaults = {
        "env_kwargs": ENV_KWARGS,
        "algo": algo,
        "total_timesteps": 256,
        "n_envs": 1,
        "eval_freq": 128,
        "n_eval_episodes": 1,
        "checkpoint_freq": 128,
        "max_episode_steps": 40,
        "algo_kwargs": TINY[algo],
        "tensorboard": False,
    }
    return TrainConfig(**{**defaults, **kwargs})


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    return train(_config("ppo", n_envs=2, tensorboard=True), tmp_path_factory.mktemp("ppo"))


def _actions(agent, observations: np.ndarray) -> np.ndarray:
    return np.array([int(agent.predict(o)[0]) for o in observations])


def _observations(env: gym.Env, steps: int = 40) -> np.ndarray:
    obs, _ = env.reset(seed=3)
    rows = [obs]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, *_ = env.step(int(rng.integers(2)))
        rows.append(obs)
    return np.array(rows)


def test_features_are_finite_and_scaled() -> None:
    env = _env()
    base = env.unwrapped
    obs = _observations(env)
    obs[5, base.obs_slices["ratio_24a"]] = np.inf
    obs[6, base.obs_slices["ratio_24b"]] = -np.inf
    obs[7, base.obs_slices["ratio_19"]] = np.nan
    features = TriggerFeatures()
    out = features.transform(obs, base.obs_slices, base.torque_env.cost.x_goal)
    assert out.shape == (len(obs), TriggerFeatures.size(base.nx)) == (len(obs), 15)
    assert out.dtype == np.float32 and np.isfinite(out).all()
    assert np.abs(out[:, -3:]).max() <= features.ratio_clip
    assert out[5, -3] == features.ratio_clip and out[6, -2] == -features.ratio_clip and out[7, -1] == 0
    single = features.transform(obs[4], base.obs_slices, base.torque_env.cost.x_goal)
    np.testing.assert_array_equal(single, out[4])
    assert len(TriggerFeatures.names(base.nx)) == out.shape[1]
    wrapped = TriggerFeaturesWrapper(_env())
    assert wrapped.observation_space.shape == (15,)
    assert wrapped.observation_space.contains(wrapped.reset(seed=0)[0])
    with pytest.raises(ValueError, match="ratio_clip"):
        TriggerFeatures(ratio_clip=0)
    with pytest.raises(ValueError, match="algo"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="n_envs"):
        TrainConfig(n_envs=0)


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

    env = _env()
    observations = _observations(env)
    first = LearnedTrigger(env, ppo_run.out)
    second = LearnedTrigger(env, ppo_run.best / "model.zip")
    actions = _actions(first, observations)
    np.testing.assert_array_equal(actions, _actions(second, observations))
    batch, _ = first.predict(observations, episode_start=np.ones(len(observations), bool))
    np.testing.assert_array_equal(batch, actions)
    assert batch.dtype == np.int64 and set(np.unique(batch)) <= {0, 1}
    checkpoint = next((ppo_run.out / "checkpoints").glob("model_*_steps.zip"))
    model, _, stats = resolve_model(checkpoint)
    assert stats is not None and stats.name.startswith("model_vecnormalize_")
    assert set(_actions(LearnedTrigger(env, checkpoint), observations)) <= {0, 1}


def test_dqn_trains_end_to_end(tmp_path) -> None:
    run = train(_config("dqn", normalize=False), tmp_path)
    assert run.timesteps >= 256 and run.best is not None
    assert not (run.final / "vecnormalize.pkl").exists()
    env = _env()
    agent = LearnedTrigger(env, tmp_path)
    assert agent.metadata["algo"] == "dqn" and agent.normalizer is None
    observations = _observations(env, 20)
    np.testing.assert_array_equal(
        _actions(agent, observations), _actions(LearnedTrigger(env, run.best), observations)
    )


def test_refuses_another_robot(ppo_run) -> None:
    settings = MPCSettings(horizon=4, constants_samples=200, compile=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        z1 = gym.make("etmpc_gym/ManipulatorTrigger-v0", robot="z1", mpc_settings=settings)
    with pytest.raises(ValueError, match=r"observation shape \(20,\).*'z1'.*\(36,\)"):
        LearnedTrigger(z1, ppo_run.out)


def test_missing_files_are_clear(ppo_run, tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no model.zip"):
        LearnedTrigger(_env(), tmp_path)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "model.zip").write_bytes((ppo_run.best / "model.zip").read_bytes())
    (broken / "metadata.json").write_text((ppo_run.best / "metadata.json").read_text())
    with pytest.raises(ValueError, match="statistics are missing"):
        LearnedTrigger(_env(), broken)
    meta = json.loads((broken / "metadata.json").read_text())
    assert meta["normalize"] is True


def test_runs_inside_the_comparison(ppo_run, tmp_path) -> None:
    from benchmarks.compare import main

    spec = f"learned:{ppo_run.out}"
    out = main(["--agents", "periodic:1", spec, "--quick", "--horizon", "15", "--out", str(tmp_path)])
    learned = next(r for r in out["rows"] if r["agent"] == spec)
    assert learned["steps"] == 60 and 1 <= learned["solves"] <= 60
    assert (tmp_path / "pareto.png").stat().st_size > 0
    out = main(
        [
            "--agents",
            "periodic:1",
            "--learned",
            str(ppo_run.out),
            "--quick",
            "--horizon",
            "15",
            "--out",
            str(tmp_path),
        ]
    )
    assert {r["agent"] for r in out["rows"]} == {"periodic:1", spec}


def test_import_agents_does_not_import_torch() -> None:
    code = (
        "import sys, agents; assert 'torch' not in sys.modules; "
        "agents.LearnedTrigger; assert 'torch' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
