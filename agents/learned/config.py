"""What `train` is asked for and what it returns: the algorithms, `TrainConfig` and `TrainResult`."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm

from agents.learned.features import TriggerFeatures

__all__ = ["ALGORITHMS", "DEFAULT_ALGO_KWARGS", "ON_POLICY", "TrainConfig", "TrainResult"]

#: The algorithms `train` knows, by name.
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "a2c": A2C, "dqn": DQN}
#: On-policy algorithms also normalise the reward (an off-policy replay buffer would keep stale scales).
ON_POLICY = ("ppo", "a2c")
#: Defaults per algorithm (overridden key by key by `TrainConfig.algo_kwargs`).
DEFAULT_ALGO_KWARGS: dict[str, dict[str, Any]] = {
    "ppo": {"n_steps": 512, "batch_size": 256, "n_epochs": 10, "gamma": 0.99, "learning_rate": 3e-4},
    "a2c": {"n_steps": 16, "gamma": 0.99},
    "dqn": {
        "learning_rate": 1e-4,
        "buffer_size": 100_000,
        "learning_starts": 2_000,
        "batch_size": 64,
        "train_freq": 4,
        "target_update_interval": 1_000,
        "exploration_fraction": 0.3,
        "exploration_final_eps": 0.02,
        "gamma": 0.99,
    },
}


@dataclass(frozen=True)
class TrainConfig:
    """Settings of `train`.

    Attributes:
        env_id: A registered trigger environment id.
        env_kwargs: Arguments of `gym.make` for training and evaluation (e.g. `disturbance="uniform"`,
            `disturbance_bound=0.01`, `solve_penalty=0.003`, `mpc_settings=MPCSettings(...)`).
        algo: A key of `ALGORITHMS`.
        total_timesteps: Environment steps to train for (>= 1).
        n_envs: Parallel training environments (>= 1; more than one runs them in worker processes).
        seed: Seed of the algorithm and of the training environments (`seed + rank` at their first reset).
        eval_seed: Seed of the evaluation environment, reset to it before every evaluation so that every
            evaluation plays the same held-out episodes (keep it away from `seed + rank`).
        n_eval_episodes: Episodes per evaluation (>= 1).
        eval_freq: Evaluate every this many training steps (>= 1; 0 disables evaluation and `best/`).
        checkpoint_freq: Save a checkpoint every this many training steps (0 disables them).
        normalize: Wrap the environments in `VecNormalize` (observations, and the reward for on-policy
            algorithms), saved next to the model.
        features: The observation transform.
        algo_kwargs: Overrides of `DEFAULT_ALGO_KWARGS[algo]` (e.g. `{"n_steps": 64}`, `policy_kwargs`).
        max_episode_steps: Episode length (`None`: the registered 200 steps).
        progress_bar: Show SB3's progress bar (needs `tqdm` and `rich`).
        tensorboard: Write TensorBoard logs under `tb/`.
        vec_env: `"auto"` (subprocesses iff `n_envs > 1`), `"subproc"` or `"dummy"`.
        device: Torch device.
        torch_threads: Torch's intra-op threads in the training process (`None`: torch's default). One is
            fastest for these small networks, and avoids OpenMP threads spinning against the
            environment workers on a machine with few cores.
        verbose: SB3 verbosity.
    """

    env_id: str = "etmpc_gym/TwoLinkArmTrigger-v0"
    env_kwargs: Mapping[str, Any] = field(
        default_factory=lambda: {"disturbance": "uniform", "disturbance_bound": 0.01}
    )
    algo: str = "ppo"
    total_timesteps: int = 100_000
    n_envs: int = 2
    seed: int = 0
    eval_seed: int = 10_000
    n_eval_episodes: int = 4
    eval_freq: int = 10_000
    checkpoint_freq: int = 50_000
    normalize: bool = True
    features: TriggerFeatures = field(default_factory=TriggerFeatures)
    algo_kwargs: Mapping[str, Any] = field(default_factory=dict)
    max_episode_steps: int | None = None
    progress_bar: bool = False
    tensorboard: bool = True
    vec_env: str = "auto"
    device: str = "cpu"
    torch_threads: int | None = 1
    verbose: int = 0

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {self.algo!r}")
        for name in ("total_timesteps", "n_envs", "n_eval_episodes"):
            value = getattr(self, name)
            if not (isinstance(value, int | np.integer) and value >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("eval_freq", "checkpoint_freq", "seed", "eval_seed"):
            value = getattr(self, name)
            if not (isinstance(value, int | np.integer) and value >= 0):
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if self.max_episode_steps is not None and not (
            isinstance(self.max_episode_steps, int | np.integer) and self.max_episode_steps >= 1
        ):
            raise ValueError(
                f"max_episode_steps must be None or an integer >= 1, got {self.max_episode_steps!r}"
            )
        if self.vec_env not in ("auto", "subproc", "dummy"):
            raise ValueError(f"vec_env must be 'auto', 'subproc' or 'dummy', got {self.vec_env!r}")
        if self.torch_threads is not None and not (
            isinstance(self.torch_threads, int | np.integer) and self.torch_threads >= 1
        ):
            raise ValueError(f"torch_threads must be None or an integer >= 1, got {self.torch_threads!r}")
        if not isinstance(self.features, TriggerFeatures):
            raise TypeError(f"features must be a TriggerFeatures, got {type(self.features).__name__}")
        penalty = self.env_kwargs.get("solve_penalty", 0.0)
        if not (isinstance(penalty, int | float) and math.isfinite(penalty) and penalty >= 0):
            raise ValueError(f"env_kwargs['solve_penalty'] must be finite and >= 0, got {penalty!r}")

    def hyperparameters(self) -> dict[str, Any]:
        """The algorithm's keyword arguments: the defaults updated by `algo_kwargs`.

        An on-policy rollout (`n_steps` per environment) never exceeds the training budget: SB3 finishes
        a whole rollout before it checks `total_timesteps`, so a 256-step run with the default 512-step
        rollout would train 512 steps. The default `n_steps` is capped at `total_timesteps / n_envs`
        (and PPO's `batch_size` at the rollout), unless `algo_kwargs` sets them.
        """
        kwargs = {**DEFAULT_ALGO_KWARGS[self.algo], **dict(self.algo_kwargs)}
        if "n_steps" in kwargs and "n_steps" not in dict(self.algo_kwargs):
            kwargs["n_steps"] = max(1, min(kwargs["n_steps"], self.total_timesteps // self.n_envs))
            if "batch_size" in kwargs and "batch_size" not in dict(self.algo_kwargs):
                kwargs["batch_size"] = max(1, min(kwargs["batch_size"], kwargs["n_steps"] * self.n_envs))
        return kwargs


@dataclass(frozen=True)
class TrainResult:
    """What `train` produced.

    Attributes:
        out: The run directory.
        best: The best model's directory (`None` without evaluation).
        final: The final model's directory.
        wall_time: Seconds spent in `learn` (environments included).
        timesteps: Environment steps trained.
        best_mean_reward: Best mean evaluation reward (`-inf` without evaluation).
    """

    out: Path
    best: Path | None
    final: Path
    wall_time: float
    timesteps: int
    best_mean_reward: float

    @property
    def model(self) -> Path:
        """The directory `LearnedTrigger` should load: the best model if any, else the final one."""
        return self.best or self.final
