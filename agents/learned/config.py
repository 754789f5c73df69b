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
from agents.learned.timing import TrainTiming

__all__ = [
    "ALGORITHMS",
    "DEFAULT_ALGO_KWARGS",
    "DEFAULT_EVAL_ENVS",
    "DEFAULT_N_ENVS",
    "DEFAULT_ROLLOUT",
    "ON_POLICY",
    "TRAINING_INFO_KEYS",
    "TrainConfig",
    "TrainResult",
]

#: The algorithms `train` knows, by name.
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "a2c": A2C, "dqn": DQN}
#: On-policy algorithms also normalise the reward (an off-policy replay buffer would keep stale scales).
ON_POLICY = ("ppo", "a2c")
#: Training environments per algorithm when `TrainConfig.n_envs` is not given. PPO steps 8 per forward
#: pass of its policy (spread over the worker processes): the forward passes and the messages to the
#: workers, not the environments, dominated its training with one environment per worker. A2C and DQN
#: keep 2: their update schedules count vector steps, so more environments would change what they learn.
DEFAULT_N_ENVS: dict[str, int] = {"ppo": 8, "a2c": 2, "dqn": 2}
#: Evaluation environments when `TrainConfig.n_eval_envs` is not given (at most the episodes): the four
#: held-out episodes of an evaluation play side by side on the training's cores, one forward pass for all.
DEFAULT_EVAL_ENVS = 4
#: Environment steps per on-policy rollout, over all environments: `n_steps` is this over `n_envs` unless
#: `algo_kwargs` sets it, so that an update sees the same amount of experience whatever `n_envs` is.
DEFAULT_ROLLOUT: dict[str, int] = {"ppo": 1024, "a2c": 32}
#: The keys of the environments' step infos that `train` reads (`TrainConfig.info_keys`): SB3's episode
#: statistics (`Monitor`'s `episode`, `is_success` if an environment reports it) and the training's own
#: episode log (`n_solves`, `reward_cost`). The VecEnv's `terminal_observation` and `TimeLimit.truncated`
#: (the bootstrap of truncated episodes, `VecNormalize`) always come along.
TRAINING_INFO_KEYS = ("episode", "is_success", "n_solves", "reward_cost")
#: Defaults per algorithm (overridden key by key by `TrainConfig.algo_kwargs`; the on-policy `n_steps`
#: comes from `DEFAULT_ROLLOUT`).
DEFAULT_ALGO_KWARGS: dict[str, dict[str, Any]] = {
    "ppo": {"batch_size": 256, "n_epochs": 10, "gamma": 0.99, "learning_rate": 3e-4},
    "a2c": {"gamma": 0.99},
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
        n_envs: Training environments, stepped together for one forward pass of the policy (>= 1; more
            than one runs them in worker processes; `None`: `DEFAULT_N_ENVS[algo]`, resolved at
            construction). With the seed it determines the trained model.
        n_workers: Worker processes that step the environments, each a contiguous share of them (`None`:
            one per CPU, at most `n_envs`). It does not change the trained model: every environment keeps
            its rank and seed whichever worker steps it (unused with `vec_env="dummy"`). With
            `vec_env="native"` it is the number of native batches stepped side by side (`None`: one, in the
            training process; more: `agents.learned.native_shards.ShardedNativeVecEnv`, the first batch
            in the training process, each other in a worker process), and it does change the episodes.
        seed: Seed of the algorithm and of the training environments (`seed + rank` at their first reset).
        eval_seed: Seed of the evaluation environment, reset to it before every evaluation so that every
            evaluation plays the same held-out episodes (keep it away from `seed + rank`).
        n_eval_episodes: Episodes per evaluation (>= 1).
        n_eval_envs: Evaluation environments, playing the episodes side by side (>= 1, at most
            `n_eval_episodes`; more than one runs them in worker processes, as the training ones, while
            the training workers wait; `None`: `min(DEFAULT_EVAL_ENVS, n_eval_episodes)`, resolved at
            construction). With one, the episodes follow each other from one reset to `eval_seed`; with
            more, environment `i` starts from `eval_seed + i`: other held-out episodes, so possibly
            another best model (the training itself does not change).
        eval_freq: Evaluate every this many training steps (>= 1; 0 disables evaluation and `best/`).
        background_eval: Play the evaluations in a process of their own while the training goes on
            (`agents.learned.evaluation`), between rollouts, on a core that the training leaves idle;
            `False`: SB3's `EvalCallback`, the training waiting. The same evaluations, the same best
            model, and the training does not change; a daemonic process (which may not start processes)
            evaluates in the training process.
        checkpoint_freq: Save a checkpoint every this many training steps (0 disables them).
        normalize: Wrap the environments in `VecNormalize` (observations, and the reward for on-policy
            algorithms), saved next to the model.
        features: The observation transform.
        algo_kwargs: Overrides of `DEFAULT_ALGO_KWARGS[algo]` (e.g. `{"n_steps": 64}`, `policy_kwargs`).
        max_episode_steps: Episode length (`None`: the registered 200 steps).
        progress_bar: Show SB3's progress bar (needs `tqdm` and `rich`).
        tensorboard: Write TensorBoard logs under `tb/`.
        vec_env: `"auto"` (worker processes iff `n_envs > 1`), `"subproc"` (worker processes),
            `"dummy"` (all environments in the training process) or `"native"` (the id's native vector
            environment in the training process, `agents.learned.native_vec.NativeVecEnv`: the batch
            stepped as arrays; one generator for the batch, so not `"dummy"`'s trajectories for a seed;
            with `n_workers > 1` one batch per worker; the evaluation environments stay the usual ones).
        in_process: With worker processes, the training process steps the first share of the environments
            itself while the workers step theirs (one worker process fewer, one message per step fewer). It
            does not change the trained model.
        info_keys: The keys of the environments' step infos sent to the training process (`None`: all):
            by default those that SB3 and the training read (`TRAINING_INFO_KEYS`), since pickling the
            whole info of a trigger environment at every step costs more than a hold step. Fewer keys than
            these lose the episode statistics (and fail with `reward_cost` or `episode` missing); it does
            not change the trained model.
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
    n_envs: int | None = None
    n_workers: int | None = None
    seed: int = 0
    eval_seed: int = 10_000
    n_eval_episodes: int = 4
    n_eval_envs: int | None = None
    eval_freq: int = 10_000
    background_eval: bool = True
    checkpoint_freq: int = 50_000
    normalize: bool = True
    features: TriggerFeatures = field(default_factory=TriggerFeatures)
    algo_kwargs: Mapping[str, Any] = field(default_factory=dict)
    max_episode_steps: int | None = None
    progress_bar: bool = False
    tensorboard: bool = True
    vec_env: str = "auto"
    in_process: bool = True
    info_keys: tuple[str, ...] | None = TRAINING_INFO_KEYS
    device: str = "cpu"
    torch_threads: int | None = 1
    verbose: int = 0

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {self.algo!r}")
        if self.n_envs is None:  # frozen: the resolved default is set once, here
            object.__setattr__(self, "n_envs", DEFAULT_N_ENVS[self.algo])
        if self.n_eval_envs is None and isinstance(self.n_eval_episodes, int | np.integer):
            object.__setattr__(self, "n_eval_envs", max(1, min(DEFAULT_EVAL_ENVS, self.n_eval_episodes)))
        for name in ("total_timesteps", "n_envs", "n_eval_episodes", "n_eval_envs"):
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
        if self.n_workers is not None and not (
            isinstance(self.n_workers, int | np.integer) and 1 <= self.n_workers <= self.n_envs
        ):
            raise ValueError(
                f"n_workers must be None or an integer in [1, n_envs = {self.n_envs}], got {self.n_workers!r}"
            )
        if self.n_eval_envs > self.n_eval_episodes:
            raise ValueError(
                f"n_eval_envs must be at most n_eval_episodes = {self.n_eval_episodes}, "
                f"got {self.n_eval_envs!r}"
            )
        if self.vec_env not in ("auto", "subproc", "dummy", "native"):
            raise ValueError(f"vec_env must be 'auto', 'subproc', 'dummy' or 'native', got {self.vec_env!r}")
        if self.info_keys is not None:
            if not (
                isinstance(self.info_keys, tuple | list) and all(isinstance(k, str) for k in self.info_keys)
            ):
                raise ValueError(f"info_keys must be None or a tuple of strings, got {self.info_keys!r}")
            object.__setattr__(self, "info_keys", tuple(self.info_keys))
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

        An on-policy algorithm's default `n_steps` (per environment) is `DEFAULT_ROLLOUT[algo] // n_envs`.
        A rollout never exceeds the training budget: SB3 finishes a whole rollout before it checks
        `total_timesteps`, so a 256-step run with a 1024-step rollout would train 1024 steps. The default
        `n_steps` is capped at `total_timesteps / n_envs` (and PPO's `batch_size` at the rollout), unless
        `algo_kwargs` sets them.
        """
        kwargs = {**DEFAULT_ALGO_KWARGS[self.algo], **dict(self.algo_kwargs)}
        if self.algo in DEFAULT_ROLLOUT and "n_steps" not in dict(self.algo_kwargs):
            rollout = max(1, DEFAULT_ROLLOUT[self.algo] // self.n_envs)
            kwargs = {"n_steps": max(1, min(rollout, self.total_timesteps // self.n_envs)), **kwargs}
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
        timing: Where the time went (`TrainTiming`: setup, environment steps, policy, updates, evaluation).
    """

    out: Path
    best: Path | None
    final: Path
    wall_time: float
    timesteps: int
    best_mean_reward: float
    timing: TrainTiming | None = None

    @property
    def model(self) -> Path:
        """The directory `LearnedTrigger` should load: the best model if any, else the final one."""
        return self.best or self.final
