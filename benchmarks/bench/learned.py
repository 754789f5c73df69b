"""Learned triggers on the benchmark: one model per robot of a task set, trained on its reaching task.

`etmpc bench --learned ppo dqn` trains, for every algorithm and every robot of the task set, one model on
that robot's reaching task under the uniform disturbance (`OUT/models/ALGO/ROBOT`, a model set), and then
scores `learned:OUT/models/ALGO@feedback+dual` on every task like any other agent: the features read the
current goal from the observation, so one model acts on the fixed, reaching and tracking tasks of its
robot. A rerun reuses a model trained for the same task set (its hash), robot and training protocol (the
record `bench_training.json` in its run folder), so the command that regenerates the scoreboard resumes
where it stopped.

Training is seeded away from the benchmark's seeds (`TRAIN_SEED`, `EVAL_SEED`), so that no training or
model-selection episode is one of the scored ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.bench.tasks import BenchTask, TaskSet
from benchmarks.sweep import write_atomic

__all__ = [
    "EVAL_SEED",
    "HOLD_OPTIONS",
    "LEARNED_ALGOS",
    "TRAINING_RECORD",
    "TRAIN_SEED",
    "bench_models",
    "model_fingerprint",
    "train_config",
    "training_key",
    "training_task",
]

#: The algorithms `--learned` trains.
LEARNED_ALGOS = ("ppo", "a2c", "dqn")
#: The trigger environment the models are trained and scored on: feedback hold and dual mode, the hold
#: law with which the built-in triggers keep periodic quality most often.
HOLD_OPTIONS = "feedback+dual"
#: Seed of the training environments (`TRAIN_SEED + rank`) and of the held-out model selection, far from
#: the benchmark's seeds.
TRAIN_SEED = 1_000
EVAL_SEED = 20_000


def training_task(taskset: TaskSet, robot: str) -> BenchTask:
    """The task a robot's model is trained on: its reaching task under the uniform disturbance.

    Raises:
        ValueError: The set has no such task for `robot`.
    """
    name = f"{robot}/reach/uniform"
    task = next((t for t in taskset.tasks if t.name == name), None)
    if task is None:
        raise ValueError(f"{taskset.name} has no task {name!r} to train a learned trigger of {robot} on")
    return task


def train_config(
    taskset: TaskSet,
    robot: str,
    algo: str,
    timesteps: int,
    solve_penalty: float,
    n_envs: int = 2,
) -> Any:
    """The `agents.learned.TrainConfig` of `robot`'s model: its training task as the benchmark builds it."""
    from agents.learned import TrainConfig
    from agents.specs import parse_options

    task = training_task(taskset, robot)
    env_kwargs = {
        "disturbance": task.disturbance,
        "disturbance_bound": task.controller_bound,
        "disturbance_kwargs": dict(task.disturbance_options),
        "mpc_settings": taskset.settings(),
        "solve_penalty": float(solve_penalty),
        **dict(task.options),
        **parse_options(HOLD_OPTIONS),
    }
    return TrainConfig(
        env_id=task.env_id,
        env_kwargs=env_kwargs,
        algo=algo,
        total_timesteps=int(timesteps),
        n_envs=n_envs,
        seed=TRAIN_SEED,
        eval_seed=EVAL_SEED,
        max_episode_steps=taskset.steps,
        checkpoint_freq=0,
        tensorboard=False,
        # the model selection of the published models: their held-out episodes one after the other
        n_eval_envs=1,
    )


def _robots(taskset: TaskSet) -> list[str]:
    return list(dict.fromkeys(task.name.split("/")[0] for task in taskset.tasks))


#: The file in a model's run folder that records what it was trained for (`training_key`).
TRAINING_RECORD = "bench_training.json"


def training_key(taskset: TaskSet, robot: str, config: Any) -> dict[str, Any]:
    """What determines a benchmark model: the task set's hash, the robot and the training protocol.

    A model is reused when its record equals this; settings of the NMPC that the task set leaves out (how
    the OCP is solved, not its solution) do not force a retraining.
    """
    return json.loads(
        json.dumps(
            {
                "task_set": taskset.content_hash(),
                "robot": robot,
                "algo": config.algo,
                "timesteps": int(config.total_timesteps),
                "solve_penalty": float(config.env_kwargs["solve_penalty"]),
                "hold": HOLD_OPTIONS,
                "seeds": [int(config.seed), int(config.eval_seed)],
                "n_envs": int(config.n_envs),
                "features": dataclasses.asdict(config.features),
                "hyperparameters": config.hyperparameters(),
            },
            default=str,
        )
    )


def _trained(run: Path, key: dict[str, Any]) -> bool:
    """Whether `run` holds a finished model whose record is `key`."""
    record = run / TRAINING_RECORD
    if not (record.exists() and (run / "final" / "model.zip").exists()):
        return False
    return json.loads(record.read_text()) == key


def bench_models(
    taskset: TaskSet,
    out: Path,
    algos: Sequence[str],
    timesteps: int = 80_000,
    solve_penalty: float = 1e-3,
) -> list[str]:
    """Train (or reuse) a model per algorithm and robot; return the agent specs that score them.

    Args:
        taskset: The task set (its robots, reaching tasks, NMPC settings and episode length).
        out: The benchmark's output folder; the models go to `out/models/ALGO/ROBOT`.
        algos: Names of `LEARNED_ALGOS`.
        timesteps: Training steps per model.
        solve_penalty: The reward's price of a solve.

    Returns:
        `learned:out/models/ALGO@feedback+dual` per algorithm.

    Raises:
        ValueError: An unknown algorithm, or a task set without a reaching task for one of its robots.
    """
    from agents.learned import train

    unknown = [a for a in algos if a not in LEARNED_ALGOS]
    if unknown:
        raise ValueError(f"--learned {' '.join(unknown)}: the algorithms are {', '.join(LEARNED_ALGOS)}")
    robots = _robots(taskset)
    configs = {
        (algo, robot): train_config(taskset, robot, algo, timesteps, solve_penalty)
        for algo in algos
        for robot in robots
    }  # every task checked before the first model trains
    specs = []
    for algo in algos:
        for robot in robots:
            run = out / "models" / algo / robot
            config = configs[algo, robot]
            key = training_key(taskset, robot, config)
            if _trained(run, key):
                print(f"learned {algo} {robot}: reusing {run}", flush=True)
                continue
            print(f"learned {algo} {robot}: training {timesteps} steps on {config.env_id}", flush=True)
            start = time.perf_counter()
            train(config, run)
            write_atomic(run / TRAINING_RECORD, json.dumps(key, indent=1))
            print(f"learned {algo} {robot}: trained in {time.perf_counter() - start:.0f} s", flush=True)
        specs.append(f"learned:{out / 'models' / algo}@{HOLD_OPTIONS}")
    return specs


def model_fingerprint(path: str | Path) -> str:
    """sha256 (16 hex digits) of every model file under `path`, so that a retrained model is a new cell."""
    digest = hashlib.sha256()
    for file in sorted(Path(path).rglob("*")):
        if file.is_file() and file.suffix in (".zip", ".pkl", ".json"):
            digest.update(str(file.relative_to(path)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()[:16]
