"""Small training settings and environments shared by the tests of `agents.learned`."""

from __future__ import annotations

import sys
import warnings

import gymnasium as gym
import numpy as np

import etmpc_gym  # noqa: F401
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


def make_env(**kwargs) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make("etmpc_gym/TwoLinkArmTrigger-v0", **{**ENV_KWARGS, **kwargs})


def make_config(algo: str, **kwargs):
    from agents.learned import TrainConfig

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


def actions(agent, observations: np.ndarray) -> np.ndarray:
    return np.array([int(agent.predict(o)[0]) for o in observations])


def observations(env: gym.Env, steps: int = 40) -> np.ndarray:
    obs, _ = env.reset(seed=3)
    rows = [obs]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, *_ = env.step(int(rng.integers(2)))
        rows.append(obs)
    return np.array(rows)


class ModulesProbe(gym.Wrapper):
    """Says which of torch and stable-baselines3 the process that steps it has imported."""

    @property
    def heavy_modules(self) -> list[str]:
        return sorted(name for name in ("stable_baselines3", "torch") if name in sys.modules)


def probed(factory) -> gym.Env:
    """`factory()` under a `ModulesProbe` (this module imports neither torch nor stable-baselines3)."""
    return ModulesProbe(factory())
