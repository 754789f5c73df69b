"""Train a stable-baselines3 policy on a trigger environment: `train(TrainConfig(...), out)`.

PPO, A2C or DQN on any trigger environment id: vectorised workers (`WorkerVecEnv`: each process steps a
share of the environments and builds their NMPCs from a picklable factory; the training process steps the
first share, and the workers send back only the infos' keys that the training reads), `TriggerFeatures`
observations, `VecNormalize`, TensorBoard logs, a progress bar, periodic checkpoints and the best model
by evaluation on held-out seeds (played in the background while the training goes on,
`agents.learned.evaluation`), saved as `agents.learned.storage` describes. `TrainResult.timing` says
where the time went (`agents.learned.timing`).
"""

from __future__ import annotations

import functools
import json
import math
import multiprocessing
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from agents.learned import worker
from agents.learned.callbacks import EpisodeStats, HeldOutEval, SaveBest
from agents.learned.config import ALGORITHMS, ON_POLICY, TrainConfig, TrainResult
from agents.learned.evaluation import BackgroundEval
from agents.learned.features import TriggerFeatures
from agents.learned.storage import METADATA, MODEL, model_metadata, save_model
from agents.learned.timing import PhaseTimer, StepTimer, TrainTiming
from agents.learned.torch_setup import batched_optimizer_steps, import_in_background, unchecked_distributions
from agents.learned.vec_env import WorkerVecEnv
from agents.learned.worker import build_env

__all__ = ["batched_optimizer_steps", "make_env_factory", "make_vec_env", "train"]


def make_env_factory(
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    features: TriggerFeatures | None = None,
    max_episode_steps: int | None = None,
    monitor: Callable[[gym.Env], gym.Env] | None = None,
) -> Callable[[], gym.Env]:
    """A picklable factory of one training environment (features over a monitor).

    The factory carries only the id and the arguments: each worker process builds (and compiles or loads
    from the cache) its own NMPC; no solver is ever pickled. With the default monitor it imports neither
    torch nor stable-baselines3 where it is unpickled (`agents.learned.worker`).

    Args:
        env_id: A registered trigger environment id, e.g. `"etmpc_gym/TwoLinkArmTrigger-v0"`.
        env_kwargs: Arguments of `gym.make` (disturbance, `mpc_settings`, `solve_penalty`, ...).
        features: The observation transform.
        max_episode_steps: Episode length (`None`: the registered 200 steps).
        monitor: The wrapper that adds the episode statistics to the infos (`None`: `EpisodeMonitor`, the
            statistics of SB3's `Monitor` without SB3; an evaluation environment takes SB3's `Monitor`,
            which SB3's `evaluate_policy` looks for).

    Returns:
        A callable without arguments that builds the environment.
    """
    return functools.partial(
        build_env, env_id, dict(env_kwargs or {}), features or TriggerFeatures(), max_episode_steps, monitor
    )


def make_vec_env(
    factory: Callable[[], gym.Env],
    n_envs: int,
    vec_env: str = "auto",
    n_workers: int | None = None,
    *,
    in_process: bool = False,
    info_keys: Collection[str] | None = None,
    first: gym.Env | None = None,
) -> VecEnv:
    """`n_envs` copies of `factory`.

    Args:
        factory: A picklable factory of one environment (`make_env_factory`).
        n_envs: Environments (>= 1).
        vec_env: `"auto"` (worker processes iff `n_envs > 1`), `"subproc"` or `"dummy"`.
        n_workers: Shares of a `WorkerVecEnv` stepped side by side (`None`: one per CPU, at most `n_envs`).
            In a daemonic process, which may not start processes, one share stepped in this process.
        in_process: A `WorkerVecEnv` steps its first share in this process (`WorkerVecEnv`).
        info_keys: The step infos' keys that a `WorkerVecEnv` forwards (`None`: all).
        first: An environment that `factory` built and nothing used yet: the first one, if this process
            steps it (one environment fewer to build), else closed.

    Returns:
        A `WorkerVecEnv` or a `DummyVecEnv`.
    """
    if vec_env not in ("auto", "subproc", "dummy"):
        raise ValueError(f"vec_env must be 'auto', 'subproc' or 'dummy', got {vec_env!r}")
    if multiprocessing.current_process().daemon:
        # A daemonic process (a cell of `benchmarks.sweep`, a `multiprocessing.Pool` worker) may not start
        # processes of its own: it steps every environment itself, which gives the same results.
        n_workers, in_process = 1, True
    workers = vec_env == "subproc" or (vec_env == "auto" and n_envs > 1)
    factories = [factory] * n_envs
    if first is not None and workers and not in_process:
        first.close()  # the first environment is a worker's, which builds its own
    elif first is not None:  # never pickled: the first environment is built in this process
        factories[0] = lambda: first
    if workers:
        # The workers unpickle the factory, which imports the worker module (etmpc_gym, not torch or SB3):
        # imported once by the forkserver, not by every worker.
        return WorkerVecEnv(
            factories, n_workers, preload=(worker.__name__,), in_process=in_process, info_keys=info_keys
        )
    return DummyVecEnv(factories)


def train(config: TrainConfig, out: str | Path, callbacks: Sequence[BaseCallback] = ()) -> TrainResult:
    """Train a trigger policy and save it (see the module docstring for the layout of `out`).

    Args:
        config: What to train, and how.
        out: The run directory (created; existing files are overwritten).
        callbacks: Your own stable-baselines3 callbacks (e.g. a Weights & Biases or a custom logger),
            called after the built-in ones at every step of `model.learn`.

    Returns:
        Where the models are, how long training took and where the time went.
    """
    user_callbacks = list(callbacks)
    for callback in user_callbacks:  # before any environment is built: bad input fails fast
        if not isinstance(callback, BaseCallback):
            raise TypeError(
                f"callbacks must be stable-baselines3 BaseCallback instances, got {callback!r:.60}"
            )
    began = time.perf_counter()
    warm = import_in_background("torch._dynamo")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if config.torch_threads is not None:
        torch.set_num_threads(config.torch_threads)
    factory = make_env_factory(config.env_id, config.env_kwargs, config.features, config.max_episode_steps)
    # SB3's evaluation reads the episode rewards from its own `Monitor` (rounded), so the evaluation's
    # environments keep that one
    eval_factory = make_env_factory(
        config.env_id, config.env_kwargs, config.features, config.max_episode_steps, Monitor
    )
    probe = factory()  # then the first training environment, if this process steps it
    metadata = model_metadata(config, probe.unwrapped, probe.observation_space.shape)
    options = {"in_process": config.in_process, "info_keys": config.info_keys}
    (out / METADATA).write_text(json.dumps(metadata, indent=2))  # that of the checkpoints
    # The step timer sits under VecNormalize, in the evaluation environment too: SB3 syncs the
    # normalisation by walking both wrapper chains side by side.
    if config.vec_env == "native" and (config.n_workers or 1) > 1:  # one batch per process
        from agents.learned.native_shards import ShardedNativeVecEnv

        probe.close()
        training_env: VecEnv = ShardedNativeVecEnv(
            config.env_id,
            config.n_envs,
            config.n_workers,
            config.env_kwargs,
            config.features,
            config.max_episode_steps,
            info_keys=config.info_keys,
        )
    elif config.vec_env == "native":  # the batch stepped as arrays in this process
        from agents.learned.native_vec import NativeVecEnv

        probe.close()
        training_env = NativeVecEnv(
            config.env_id,
            config.n_envs,
            config.env_kwargs,
            config.features,
            config.max_episode_steps,
            info_keys=config.info_keys,
        )
    else:
        training_env = make_vec_env(
            factory, config.n_envs, config.vec_env, config.n_workers, **options, first=probe
        )
    steps = StepTimer(training_env)
    venv: VecEnv = steps
    eval_env: VecEnv | None = None
    background: BackgroundEval | None = None
    best_dir = out / "best"
    try:
        if config.eval_freq > 0 and config.background_eval and not multiprocessing.current_process().daemon:
            # started before the model, so that it imports and builds while the model is set up
            background = BackgroundEval(
                eval_factory,
                config.n_eval_envs,
                config.n_eval_episodes,
                eval_freq=max(config.eval_freq // config.n_envs, 1),
                eval_seed=config.eval_seed,
                best_dir=best_dir,
                metadata=metadata,
                pending_dir=out / "eval" / "pending",
                log_path=out / "eval" / "evaluations",
                normalize=config.normalize,
                torch_threads=config.torch_threads,
            )
        elif config.eval_freq > 0:  # before the model, so that its workers build while the model is set up
            # one evaluation environment stays in this process, as it always did
            eval_vec = "dummy" if config.n_eval_envs == 1 else config.vec_env
            eval_vec = "auto" if eval_vec == "native" else eval_vec  # evaluation: the usual environments
            eval_workers = None if config.n_workers is None else min(config.n_workers, config.n_eval_envs)
            eval_env = StepTimer(
                make_vec_env(eval_factory, config.n_eval_envs, eval_vec, eval_workers, **options)
            )
            if config.normalize:
                eval_env = VecNormalize(eval_env, training=False, norm_obs=True, norm_reward=False)
        venv.seed(config.seed)
        on_policy = config.algo in ON_POLICY
        if config.normalize:
            gamma = config.hyperparameters().get("gamma", 0.99)
            venv = VecNormalize(venv, norm_obs=True, norm_reward=on_policy, gamma=gamma)
        algo = ALGORITHMS[config.algo]
        warm.join()
        model = algo(
            "MlpPolicy",
            venv,
            seed=config.seed,
            device=config.device,
            verbose=config.verbose,
            tensorboard_log=str(out / "tb") if config.tensorboard else None,
            **config.hyperparameters(),
        )
        batched_optimizer_steps(model)
        phases = PhaseTimer()
        callbacks = [phases, EpisodeStats()]
        evaluation: HeldOutEval | BackgroundEval | None = background
        if background is not None:
            callbacks.append(background)
        elif eval_env is not None:
            evaluation = HeldOutEval(
                eval_env,
                eval_seed=config.eval_seed,
                callback_on_new_best=SaveBest(best_dir, metadata),
                n_eval_episodes=config.n_eval_episodes,
                eval_freq=max(config.eval_freq // config.n_envs, 1),
                log_path=str(out / "eval"),
                best_model_save_path=None,
                deterministic=True,
                verbose=config.verbose,
            )
            callbacks.append(evaluation)
        if config.checkpoint_freq > 0:
            callbacks.append(
                CheckpointCallback(
                    save_freq=max(config.checkpoint_freq // config.n_envs, 1),
                    save_path=str(out / "checkpoints"),
                    name_prefix="model",
                    save_vecnormalize=config.normalize,
                )
            )
        callbacks.extend(user_callbacks)
        start = time.perf_counter()
        with unchecked_distributions():
            model.learn(
                config.total_timesteps,
                callback=CallbackList(callbacks),
                progress_bar=config.progress_bar,
                tb_log_name=config.algo,
            )
        end = time.perf_counter()
        wall_time = end - start
        timing = _timing(began, end, steps, phases, evaluation)
        final_dir = out / "final"
        save_model(model, final_dir, {**metadata, "wall_time_s": wall_time})
        best_reward = -math.inf
        if evaluation is not None and (best_dir / METADATA).exists():
            best_reward = float(evaluation.best_mean_reward)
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
            timing=timing,
        )
    finally:
        venv.close()
        if eval_env is not None:
            eval_env.close()
        if background is not None:
            background.close()


def _timing(
    began: float,
    end: float,
    steps: StepTimer,
    phases: PhaseTimer,
    evaluation: HeldOutEval | BackgroundEval | None,
) -> TrainTiming:
    """The phases of a run that began at `began` and whose `learn` ended at `end` (`perf_counter`)."""
    evaluated = evaluation.seconds if evaluation is not None else 0.0
    # a background evaluation's last results are awaited after the rollouts, at the end of `learn`
    in_rollouts = evaluation.seconds_in_rollouts if evaluation is not None else 0.0
    return TrainTiming(
        setup=phases.training_start - began,
        env_steps=steps.seconds,
        policy=max(0.0, phases.rollouts - steps.seconds - in_rollouts),
        updates=max(0.0, end - phases.training_start - phases.rollouts - (evaluated - in_rollouts)),
        evaluation=evaluated,
        learn=end - phases.training_start,
    )
