"""Learned triggers on the benchmark: per algorithm, several training seeds of one model per robot.

`etmpc bench --learned ppo dqn` trains, for every algorithm, training seed (`--training-seeds`, default
`DEFAULT_TRAINING_SEEDS`) and robot of the task set, one model on that robot's reaching task under the
uniform disturbance (`OUT/models/ALGO/seedI/ROBOT`: per algorithm and training seed a model set), and then
scores each `learned:OUT/models/ALGO/seedI@feedback+dual` on every task like any other agent: the features
read the current goal from the observation, so one model acts on the fixed, reaching and tracking tasks of
its robot. The trainings are cells of the sweep engine (`train_cell`, run side by side with `--workers`);
a rerun reuses a model trained for the same training task, episode length, NMPC and protocol (the record
`bench_training.json` in its run folder), so the command that regenerates the scoreboard resumes where it
stopped. `benchmarks.bench.learned_scores` folds the training seeds into one board row per algorithm.

Training is seeded away from the benchmark's seeds (`training_seed`, `EVAL_SEED`), so that no training or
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
from benchmarks.sweep import cell_key, model_recorded, run_trainings, write_atomic

__all__ = [
    "DEFAULT_TRAINING_SEEDS",
    "EVAL_SEED",
    "HOLD_OPTIONS",
    "LEARNED_ALGOS",
    "TRAINING_RECORD",
    "TRAIN_SEED",
    "bench_models",
    "model_fingerprint",
    "model_set",
    "train_cell",
    "train_config",
    "training_cells",
    "training_key",
    "training_seed",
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
#: Training seeds per algorithm (`--training-seeds`): models whose spread the board reports.
DEFAULT_TRAINING_SEEDS = 5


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
    seed: int = TRAIN_SEED,
) -> Any:
    """The `agents.learned.TrainConfig` of `robot`'s model: its training task as the benchmark builds it.

    The environments are stepped in the training process and the model selection runs there too (one core
    per training: the sweep's `workers` say how many cores the trainings take); neither changes the model.
    """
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
        seed=int(seed),
        eval_seed=EVAL_SEED,
        max_episode_steps=taskset.steps,
        checkpoint_freq=0,
        tensorboard=False,
        vec_env="dummy",
        background_eval=False,
        # the model selection of the published models: their held-out episodes one after the other
        n_eval_envs=1,
    )


def _robots(taskset: TaskSet) -> list[str]:
    return list(dict.fromkeys(task.name.split("/")[0] for task in taskset.tasks))


#: The file in a model's run folder that records what it was trained for (`training_key`).
TRAINING_RECORD = "bench_training.json"


def training_key(taskset: TaskSet, robot: str, config: Any) -> dict[str, Any]:
    """What determines a benchmark model: its training task, episode length, NMPC and training protocol.

    A model is reused when its record equals this. The task set's name and hash are not part of it: a
    partial run (`--only two_link`) and the full set train their shared robots' models once. Settings of
    the NMPC that the task set leaves out (how the OCP is solved, not its solution) do not force a
    retraining.
    """
    return json.loads(
        json.dumps(
            {
                "task": training_task(taskset, robot).parameters(),
                "steps": int(taskset.steps),
                "mpc": dict(taskset.mpc),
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


def training_seed(index: int) -> int:
    """The seed of training seed number `index` (0, 1, ...): `TRAIN_SEED + 100 * index`.

    Each training uses `seed + rank` for its environments (`n_envs` of them), so 100 apart never overlap,
    and all stay far from the benchmark's seeds and from `EVAL_SEED`.
    """
    return TRAIN_SEED + 100 * int(index)


def model_set(out: Path, algo: str, index: int) -> Path:
    """The model set (one run per robot) of `algo`'s training seed number `index`: `out/models/ALGO/seedI`."""
    return Path(out) / "models" / algo / f"seed{index}"


def _taskset_of_training(cell: dict[str, Any]) -> TaskSet:
    """The one-task set of a training cell: the robot's training task, the set's length and NMPC fields."""
    return TaskSet(
        "training",
        (BenchTask.from_parameters(cell["task"]),),
        (),
        cell["steps"],
        tuple(sorted(cell["mpc"].items())),
    )


def training_cells(
    taskset: TaskSet,
    out: Path,
    algos: Sequence[str],
    timesteps: int = 80_000,
    solve_penalty: float = 1e-3,
    training_seeds: int = DEFAULT_TRAINING_SEEDS,
) -> list[dict[str, Any]]:
    """The sweep's training cells: one per (algorithm, training seed, robot), keyed by what they train.

    Raises:
        ValueError: An unknown algorithm, fewer than one training seed, or a task set without a reaching
            task for one of its robots.
    """
    unknown = [a for a in algos if a not in LEARNED_ALGOS]
    if unknown:
        raise ValueError(f"--learned {' '.join(unknown)}: the algorithms are {', '.join(LEARNED_ALGOS)}")
    if not (isinstance(training_seeds, int) and training_seeds >= 1):
        raise ValueError(f"training_seeds must be an integer >= 1, got {training_seeds!r}")
    cells = []
    for robot in _robots(taskset):  # every task checked before the first model trains
        task = training_task(taskset, robot)
        for algo in algos:
            for index in range(training_seeds):
                seed = training_seed(index)
                config = train_config(taskset, robot, algo, timesteps, solve_penalty, seed=seed)
                cells.append(
                    {
                        "training": training_key(taskset, robot, config),
                        "task": task.parameters(),
                        "steps": int(taskset.steps),
                        "mpc": dict(taskset.mpc),
                        "index": index,
                        "run": str(model_set(out, algo, index) / robot),
                    }
                )
    return cells


def train_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """A sweep cell that trains one model (or finds it trained) and records what it was trained for.

    Returns:
        `{"trained": bool, "seconds": training wall time, "fingerprint": model_fingerprint(run)}`.

    Raises:
        ValueError: The cell's record does not match the configuration rebuilt from it.
    """
    from agents.learned import train

    key = cell["training"]
    taskset = _taskset_of_training(cell)
    config = train_config(
        taskset, key["robot"], key["algo"], key["timesteps"], key["solve_penalty"], seed=key["seeds"][0]
    )
    if training_key(taskset, key["robot"], config) != key:
        raise ValueError("the training cell's record does not match the configuration it rebuilds")
    run = Path(cell["run"])
    trained, start = False, time.perf_counter()
    if not model_recorded(run, TRAINING_RECORD, key):
        train(config, run)
        write_atomic(run / TRAINING_RECORD, json.dumps(key, indent=1))
        trained = True
    return {"trained": trained, "seconds": time.perf_counter() - start, "fingerprint": model_fingerprint(run)}


def bench_models(
    taskset: TaskSet,
    out: Path,
    algos: Sequence[str],
    timesteps: int = 80_000,
    solve_penalty: float = 1e-3,
    training_seeds: int = DEFAULT_TRAINING_SEEDS,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, list[str]]:
    """Train (or reuse) a model per algorithm, training seed and robot; return the specs that score them.

    The trainings are cells of the sweep engine (`benchmarks.sweep`, in `out/models`): they run side by
    side (`workers`, one core each), and a rerun trains only the models that are missing or were trained
    under other settings (their `TRAINING_RECORD`).

    Args:
        taskset: The task set (its robots, reaching tasks, NMPC settings and episode length).
        out: The benchmark's output folder; the models go to `out/models/ALGO/seedI/ROBOT`.
        algos: Names of `LEARNED_ALGOS`.
        timesteps: Training steps per model.
        solve_penalty: The reward's price of a solve.
        training_seeds: Models per algorithm and robot (seeds `training_seed(0)`, `training_seed(1)`, ...).
        backend: The sweep's executor (`benchmarks.sweep.EXECUTORS`).
        workers: Trainings at once.
        address: Ray cluster address.

    Returns:
        Per algorithm, `learned:out/models/ALGO/seedI@feedback+dual` per training seed, in seed order.

    Raises:
        ValueError: An unknown algorithm, no training seed, a task set without a reaching task for one of
            its robots, or a training that failed (its error's last line).
    """
    cells = training_cells(taskset, out, algos, timesteps, solve_penalty, training_seeds)
    start = time.perf_counter()
    records, pending = run_trainings(
        cells,
        train_cell,
        Path(out) / "models",
        lambda c: model_recorded(Path(c["run"]), TRAINING_RECORD, c["training"]),
        lambda c: str(c["run"]),
        backend=backend,
        workers=workers,
        address=address,
        description="training",
    )
    trained = [r for r in records if cell_key(r["cell"]) in pending]
    seconds = sum(r["result"]["seconds"] for r in trained)
    print(
        f"learned: {len(records)} models ready ({len(trained)} trained in this run, {seconds:.0f} s of "
        f"training; {time.perf_counter() - start:.0f} s)",
        flush=True,
    )
    return {
        algo: [f"learned:{model_set(out, algo, index)}@{HOLD_OPTIONS}" for index in range(training_seeds)]
        for algo in algos
    }


def model_fingerprint(path: str | Path) -> str:
    """sha256 (16 hex digits) of every model file under `path`, so that a retrained model is a new cell."""
    digest = hashlib.sha256()
    for file in sorted(Path(path).rglob("*")):
        if file.is_file() and file.suffix in (".zip", ".pkl", ".json"):
            digest.update(str(file.relative_to(path)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()[:16]
