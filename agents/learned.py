"""Learned triggers: train stable-baselines3 policies on the trigger environments, run them as agents.

`train(TrainConfig(...), out)` trains PPO, A2C or DQN on any trigger environment id (vectorised workers,
`TriggerFeatures` observations, `VecNormalize`, TensorBoard logs, a progress bar, periodic checkpoints
and the best model by evaluation on held-out seeds), and `LearnedTrigger(env, out)` loads the result as a
`TriggerAgent` beside the periodic, event-triggered and threshold agents.

A run directory holds:

- `best/` and `final/`: `model.zip`, `vecnormalize.pkl` (when normalising) and `metadata.json` (the
  environment id and arguments, the robot, the raw and feature observation shapes, the feature settings,
  the algorithm and the solve penalty);
- `checkpoints/`: `model_<steps>_steps.zip` and `model_vecnormalize_<steps>_steps.pkl` (their metadata is
  the run's `metadata.json`);
- `tb/`: the TensorBoard logs (`rollout/ep_solves` and `rollout/ep_cost` per episode besides SB3's own);
- `eval/evaluations.npz`: the held-out evaluations.

This module imports stable-baselines3 and torch (the `rl` extra); `import agents` does not.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pickle
import re
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import DependencyNotInstalled

try:
    import torch
    from stable_baselines3 import A2C, DQN, PPO
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import (
        BaseCallback,
        CallbackList,
        CheckpointCallback,
        EvalCallback,
    )
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize
except ImportError as _missing:  # as gymnasium does for its optional dependencies
    raise DependencyNotInstalled(
        f"learned triggers need the 'rl' extra (stable-baselines3 and torch), which is not installed "
        f"({_missing}): pip install -e '.[rl]'"
    ) from _missing

from agents.base import TriggerAgent
from etmpc_gym.envs.trigger import RECOMPUTE, TriggerEnv
from etmpc_gym.errors import GuaranteeWarning, ModelMismatchWarning

__all__ = [
    "ALGORITHMS",
    "DEFAULT_ALGO_KWARGS",
    "LearnedTrigger",
    "TrainConfig",
    "TrainResult",
    "TriggerFeatures",
    "TriggerFeaturesWrapper",
    "load_metadata",
    "make_env_factory",
    "make_vec_env",
    "resolve_model",
    "train",
]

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
METADATA = "metadata.json"
MODEL = "model.zip"
VECNORMALIZE = "vecnormalize.pkl"
METADATA_FORMAT = 1


@dataclass(frozen=True)
class TriggerFeatures:
    """The observation transform for learning, used identically at training and by `LearnedTrigger`.

    The raw observation of a `TriggerEnv` mixes scales: states of order 1, prediction errors of 1e-4 to
    1e-2, and the rules' ratios up to 1e30 or `inf`. The features (`2 nx + 7`, float32), in order:

    - `x - x_goal` (nx);
    - `xhat - x` (nx), the prediction error vector;
    - `log10(e + floor)`, the log-scaled prediction error `e = ||x - xhat||`;
    - `plan_age` (`m / N`, in [0, 1]);
    - `distance` `||x - x_goal||` and `log10(distance + floor)`;
    - `slog(ratio_24a)`, `slog(ratio_24b)`, `slog(ratio_19)` with `slog(r) = sign(r) log10(1 + |r|)`
      clipped to `[-ratio_clip, ratio_clip]` (`inf` becomes `+-ratio_clip`, NaN becomes 0), or zeros when
      `ratios=False` (the features keep their size).

    Non-finite entries elsewhere become 0 (a diverged state ends the episode anyway).

    Attributes:
        floor: Added to `e` and the distance before the logarithm (> 0).
        ratio_clip: Clip of the log-scaled ratios (> 0; `log10(1e30) = 30`).
        ratios: Include the rules' ratios.
    """

    floor: float = 1e-6
    ratio_clip: float = 40.0
    ratios: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.floor, int | float) and math.isfinite(self.floor) and self.floor > 0):
            raise ValueError(f"floor must be finite and > 0, got {self.floor!r}")
        if not (
            isinstance(self.ratio_clip, int | float)
            and math.isfinite(self.ratio_clip)
            and self.ratio_clip > 0
        ):
            raise ValueError(f"ratio_clip must be finite and > 0, got {self.ratio_clip!r}")

    @staticmethod
    def size(nx: int) -> int:
        """Number of features for a state of dimension `nx`."""
        return 2 * nx + 7

    @staticmethod
    def names(nx: int) -> list[str]:
        """The features' names, in order."""
        return [
            *(f"x{i}-goal" for i in range(nx)),
            *(f"xhat{i}-x{i}" for i in range(nx)),
            "log10_e",
            "plan_age",
            "distance",
            "log10_distance",
            "slog_ratio_24a",
            "slog_ratio_24b",
            "slog_ratio_19",
        ]

    def transform(self, observation: np.ndarray, slices: Mapping[str, Any], x_goal: np.ndarray) -> np.ndarray:
        """Features of one raw observation `(obs_dim,)` or a batch `(n, obs_dim)`.

        Args:
            observation: Raw `TriggerEnv` observation(s).
            slices: The environment's `obs_slices`.
            x_goal: The goal state.

        Returns:
            The features, float32, `(..., 2 nx + 7)`.
        """
        obs = np.asarray(observation, dtype=np.float64)
        x = obs[..., slices["x"]]
        xhat = obs[..., slices["xhat"]]
        e = np.abs(obs[..., slices["e"]])
        distance = np.abs(obs[..., slices["distance"]])
        with np.errstate(invalid="ignore", over="ignore"):
            parts = [
                x - np.asarray(x_goal, dtype=np.float64),
                xhat - x,
                np.log10(e + self.floor)[..., None],
                obs[..., slices["plan_age"]][..., None],
                distance[..., None],
                np.log10(distance + self.floor)[..., None],
            ]
            ratios = np.stack([obs[..., slices[k]] for k in ("ratio_24a", "ratio_24b", "ratio_19")], -1)
            if self.ratios:
                scaled = np.sign(ratios) * np.log10(1.0 + np.abs(ratios))
                scaled = np.clip(np.nan_to_num(scaled, nan=0.0), -self.ratio_clip, self.ratio_clip)
            else:
                scaled = np.zeros_like(ratios)
            features = np.concatenate([*parts, scaled], axis=-1)
        return np.nan_to_num(features, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


class TriggerFeaturesWrapper(gym.ObservationWrapper):
    """Replace a trigger environment's raw observation by its `TriggerFeatures`.

    Args:
        env: A `TriggerEnv` or a wrapper of one.
        features: The transform.
    """

    def __init__(self, env: gym.Env, features: TriggerFeatures | None = None) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, TriggerEnv):
            raise TypeError(f"TriggerFeatures needs a trigger environment, got {type(base).__name__}")
        self.features = features or TriggerFeatures()
        self.slices = base.obs_slices
        self.x_goal = np.array(base.torque_env.cost.x_goal, dtype=float)
        n = TriggerFeatures.size(base.nx)
        self.observation_space = spaces.Box(-np.inf, np.inf, (n,), np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """The features of `observation`."""
        return self.features.transform(observation, self.slices, self.x_goal)


def _build_env(
    env_id: str, env_kwargs: dict[str, Any], features: TriggerFeatures, max_episode_steps: int | None
) -> gym.Env:
    import etmpc_gym  # noqa: F401  (registers the ids in a fresh worker process)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # robust bound and tightening cap warnings
        env = gym.make(env_id, max_episode_steps=max_episode_steps, **env_kwargs)
    return TriggerFeaturesWrapper(Monitor(env), features)


def make_env_factory(
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    features: TriggerFeatures | None = None,
    max_episode_steps: int | None = None,
) -> Callable[[], gym.Env]:
    """A picklable factory of one training environment (features over a `Monitor`).

    The factory carries only the id and the arguments: each worker process builds (and compiles or loads
    from the cache) its own NMPC; no solver is ever pickled.

    Args:
        env_id: A registered trigger environment id, e.g. `"etmpc_gym/TwoLinkArmTrigger-v0"`.
        env_kwargs: Arguments of `gym.make` (disturbance, `mpc_settings`, `solve_penalty`, ...).
        features: The observation transform.
        max_episode_steps: Episode length (`None`: the registered 200 steps).

    Returns:
        A callable without arguments that builds the environment.
    """
    return functools.partial(
        _build_env, env_id, dict(env_kwargs or {}), features or TriggerFeatures(), max_episode_steps
    )


def make_vec_env(factory: Callable[[], gym.Env], n_envs: int, vec_env: str = "auto") -> VecEnv:
    """`n_envs` copies of `factory`: `SubprocVecEnv` when `n_envs > 1` (or `vec_env="subproc"`)."""
    if vec_env not in ("auto", "subproc", "dummy"):
        raise ValueError(f"vec_env must be 'auto', 'subproc' or 'dummy', got {vec_env!r}")
    if vec_env == "subproc" or (vec_env == "auto" and n_envs > 1):
        return SubprocVecEnv([factory] * n_envs)
    return DummyVecEnv([factory] * n_envs)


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
        """The algorithm's keyword arguments: the defaults updated by `algo_kwargs`."""
        return {**DEFAULT_ALGO_KWARGS[self.algo], **dict(self.algo_kwargs)}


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


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            "type": type(value).__name__,
            **{k: _jsonable(v) for k, v in dataclasses.asdict(value).items()},
        }
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)


def _metadata(config: TrainConfig, base: TriggerEnv, feature_shape: tuple[int, ...]) -> dict[str, Any]:
    return {
        "format": METADATA_FORMAT,
        "algo": config.algo,
        "env_id": config.env_id,
        "env_kwargs": _jsonable(config.env_kwargs),
        "robot": base.torque_env.robot.name,
        "nx": int(base.nx),
        "horizon": int(base.horizon),
        "observation_shape": list(base.observation_space.shape),
        "feature_shape": list(feature_shape),
        "features": dataclasses.asdict(config.features),
        "normalize": bool(config.normalize),
        "solve_penalty": float(base.solve_penalty),
        "total_timesteps": int(config.total_timesteps),
        "n_envs": int(config.n_envs),
        "seed": int(config.seed),
        "hyperparameters": _jsonable(config.hyperparameters()),
    }


def _save(model: BaseAlgorithm, directory: Path, metadata: dict[str, Any]) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    model.save(directory / MODEL)
    normalizer = model.get_vec_normalize_env()
    if normalizer is not None:
        normalizer.save(str(directory / VECNORMALIZE))
    meta = {**metadata, "timesteps": int(model.num_timesteps)}
    (directory / METADATA).write_text(json.dumps(meta, indent=2))


class _SaveBest(BaseCallback):
    """Called by `EvalCallback` on a new best: save model, normalisation statistics and metadata."""

    def __init__(self, directory: Path, metadata: dict[str, Any]) -> None:
        super().__init__()
        self.directory = directory
        self.metadata = metadata

    def _on_step(self) -> bool:
        best = float(self.parent.best_mean_reward) if self.parent is not None else math.nan
        _save(self.model, self.directory, {**self.metadata, "best_mean_reward": best})
        return True


class _HeldOutEval(EvalCallback):
    """`EvalCallback` that reseeds the evaluation environment before every evaluation.

    Every evaluation then plays the same held-out episodes, so "best" compares models, not luck.
    """

    def __init__(self, *args: Any, eval_seed: int, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.eval_seed = eval_seed

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.seed(self.eval_seed)
        return super()._on_step()


class _EpisodeStats(BaseCallback):
    """Log solves and closed-loop cost per finished training episode (`rollout/ep_solves`, `ep_cost`)."""

    def _on_training_start(self) -> None:
        self._cost = np.zeros(self.training_env.num_envs)

    def _on_step(self) -> bool:
        for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"], strict=True)):
            self._cost[i] -= float(info.get("reward_cost", 0.0))
            if done:
                self.logger.record_mean("rollout/ep_solves", float(info.get("n_solves", math.nan)))
                self.logger.record_mean("rollout/ep_cost", float(self._cost[i]))
                self._cost[i] = 0.0
        return True


def train(config: TrainConfig, out: str | Path) -> TrainResult:
    """Train a trigger policy and save it (see the module docstring for the layout of `out`).

    Args:
        config: What to train, and how.
        out: The run directory (created; existing files are overwritten).

    Returns:
        Where the models are, and how long training took.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if config.torch_threads is not None:
        torch.set_num_threads(config.torch_threads)
    factory = make_env_factory(config.env_id, config.env_kwargs, config.features, config.max_episode_steps)
    probe = factory()
    metadata = _metadata(config, probe.unwrapped, probe.observation_space.shape)
    probe.close()
    (out / METADATA).write_text(json.dumps(metadata, indent=2))  # that of the checkpoints
    venv = make_vec_env(factory, config.n_envs, config.vec_env)
    eval_env: VecEnv | None = None
    try:
        venv.seed(config.seed)
        on_policy = config.algo in ON_POLICY
        if config.normalize:
            gamma = config.hyperparameters().get("gamma", 0.99)
            venv = VecNormalize(venv, norm_obs=True, norm_reward=on_policy, gamma=gamma)
        algo = ALGORITHMS[config.algo]
        model = algo(
            "MlpPolicy",
            venv,
            seed=config.seed,
            device=config.device,
            verbose=config.verbose,
            tensorboard_log=str(out / "tb") if config.tensorboard else None,
            **config.hyperparameters(),
        )
        callbacks: list[BaseCallback] = [_EpisodeStats()]
        best_dir = out / "best"
        if config.eval_freq > 0:
            eval_env = DummyVecEnv([factory])
            if config.normalize:
                eval_env = VecNormalize(eval_env, training=False, norm_obs=True, norm_reward=False)
            callbacks.append(
                _HeldOutEval(
                    eval_env,
                    eval_seed=config.eval_seed,
                    callback_on_new_best=_SaveBest(best_dir, metadata),
                    n_eval_episodes=config.n_eval_episodes,
                    eval_freq=max(config.eval_freq // config.n_envs, 1),
                    log_path=str(out / "eval"),
                    best_model_save_path=None,
                    deterministic=True,
                    verbose=config.verbose,
                )
            )
        if config.checkpoint_freq > 0:
            callbacks.append(
                CheckpointCallback(
                    save_freq=max(config.checkpoint_freq // config.n_envs, 1),
                    save_path=str(out / "checkpoints"),
                    name_prefix="model",
                    save_vecnormalize=config.normalize,
                )
            )
        start = time.perf_counter()
        model.learn(
            config.total_timesteps,
            callback=CallbackList(callbacks),
            progress_bar=config.progress_bar,
            tb_log_name=config.algo,
        )
        wall_time = time.perf_counter() - start
        final_dir = out / "final"
        _save(model, final_dir, {**metadata, "wall_time_s": wall_time})
        best_reward = -math.inf
        if config.eval_freq > 0 and (best_dir / METADATA).exists():
            best_reward = float(callbacks[1].best_mean_reward)
            meta = json.loads((best_dir / METADATA).read_text())
            meta["wall_time_s"] = wall_time
            (best_dir / METADATA).write_text(json.dumps(meta, indent=2))
        return TrainResult(
            out=out,
            best=best_dir if (best_dir / MODEL).exists() else None,
            final=final_dir,
            wall_time=wall_time,
            timesteps=int(model.num_timesteps),
            best_mean_reward=best_reward,
        )
    finally:
        venv.close()
        if eval_env is not None:
            eval_env.close()


_CHECKPOINT = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps$")


def resolve_model(path: str | Path) -> tuple[Path, Path, Path | None]:
    """Find the model, its metadata and its normalisation statistics from a run, model dir or zip.

    Args:
        path: A run directory (its `best/`, else its `final/`), a model directory (with `model.zip`),
            or a model file (`.zip`; a checkpoint's metadata is that of its run).

    Returns:
        `(model.zip, metadata.json, vecnormalize.pkl or None)`.

    Raises:
        FileNotFoundError: No model or no metadata there.
    """
    path = Path(path)
    if path.is_dir():
        for candidate in (path, path / "best", path / "final"):
            if (candidate / MODEL).exists():
                path = candidate / MODEL
                break
        else:
            raise FileNotFoundError(f"no {MODEL} in {path}, {path / 'best'} or {path / 'final'}")
    elif path.suffix != ".zip" and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    if not path.exists():
        raise FileNotFoundError(f"no model at {path}")
    metadata = next(
        (d / METADATA for d in (path.parent, path.parent.parent) if (d / METADATA).exists()), None
    )
    if metadata is None:
        raise FileNotFoundError(
            f"no {METADATA} next to {path} (or in its parent): not a model of agents.learned"
        )
    stats = path.parent / VECNORMALIZE
    match = _CHECKPOINT.match(path.stem)
    if match:
        stats = path.parent / f"{match['prefix']}_vecnormalize_{match['steps']}_steps.pkl"
    return path, metadata, (stats if stats.exists() else None)


def load_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata of a saved model (see `resolve_model` for `path`)."""
    return json.loads(resolve_model(path)[1].read_text())


class LearnedTrigger(TriggerAgent):
    """A trained policy (saved by `train`) as a triggering agent.

    The raw observation goes through the model's own `TriggerFeatures` and normalisation statistics, then
    the policy; `predict` has the signature of the other agents (batches in one forward pass).

    Args:
        env: The trigger environment (or a wrapper of one).
        path: A run directory, a model directory or a model `.zip` (see `resolve_model`).
        device: Torch device.

    Raises:
        ValueError: The environment's observation shape is not the one the model was trained on (another
            robot), or the saved files do not match each other.
    """

    def __init__(self, env: gym.Env, path: str | Path, device: str = "cpu") -> None:
        super().__init__(env)
        base = env.unwrapped
        model_path, meta_path, stats_path = resolve_model(path)
        self.path = model_path
        self.metadata = json.loads(meta_path.read_text())
        trained = tuple(self.metadata["observation_shape"])
        if trained != tuple(base.observation_space.shape):
            raise ValueError(
                f"the model {model_path} was trained on {self.metadata['env_id']} (robot "
                f"{self.metadata['robot']!r}, observation shape {trained}); this environment (robot "
                f"{base.torque_env.robot.name!r}) has observation shape "
                f"{tuple(base.observation_space.shape)}: "
                "a trigger policy does not transfer between observation layouts, train one for this robot"
            )
        if self.metadata["robot"] != base.torque_env.robot.name:
            warnings.warn(
                f"the model {model_path} was trained on robot {self.metadata['robot']!r}, this environment "
                f"is {base.torque_env.robot.name!r} (same observation shape)",
                ModelMismatchWarning,
                stacklevel=2,
            )
        self.features = TriggerFeatures(**self.metadata["features"])
        self.x_goal = np.array(base.torque_env.cost.x_goal, dtype=float)
        self.model = ALGORITHMS[self.metadata["algo"]].load(model_path, device=device)
        expected = (TriggerFeatures.size(base.nx),)
        if tuple(self.model.observation_space.shape) != expected:
            raise ValueError(
                f"the model {model_path} expects observations of shape {self.model.observation_space.shape}, "
                f"the features of this environment have shape {expected}"
            )
        self.normalizer: VecNormalize | None = None
        if self.metadata.get("normalize", False):
            if stats_path is None:
                raise ValueError(
                    f"the model {model_path} was trained with VecNormalize but its statistics are missing"
                )
            with open(stats_path, "rb") as handle:
                self.normalizer = pickle.load(handle)

    def _policy_input(self, observation: np.ndarray) -> np.ndarray:
        features = self.features.transform(observation, self.slices, self.x_goal)
        if self.normalizer is not None:
            features = self.normalizer.normalize_obs(features).astype(np.float32)
        return features

    def decide(self, observation: np.ndarray) -> bool:
        """Recompute iff the policy's (deterministic) action is 1."""
        return bool(self.decide_batch(np.asarray(observation, dtype=float)[None])[0] == RECOMPUTE)

    def decide_batch(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The policy's actions for a batch of observations, in one forward pass."""
        action, _ = self.model.predict(self._policy_input(observations), deterministic=deterministic)
        return np.asarray(action, dtype=np.int64).reshape(observations.shape[0])

    def __repr__(self) -> str:
        return (
            f"LearnedTrigger({self.metadata['algo']}, solve_penalty={self.metadata['solve_penalty']:g}, "
            f"path={str(self.path)!r})"
        )
