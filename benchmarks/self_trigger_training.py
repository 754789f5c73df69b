"""The learned self-triggers of the self-trigger benchmark: PPO trainings as cells of the sweep engine.

`learned_cells` gives one training cell per training seed (keyed by what it trains: scenario, algorithm,
steps, seed, penalty and run folder), `train_learned_cell` trains one into its run folder unless the
record there (`TRAINING_RECORD`) shows it was trained under the same cell, holding the folder (`LOCK`)
while it trains, and `train_learned` runs the cells through `benchmarks.sweep` and returns the models'
`learned:` specs. `benchmarks.self_trigger` re-exports these names.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from benchmarks.self_trigger_scenario import Scenario
from benchmarks.sweep import model_recorded

__all__ = [
    "LEARNED_PENALTY",
    "LOCK",
    "TRAINING_RECORD",
    "learned_cells",
    "train_learned",
    "train_learned_cell",
]

#: Learned self-triggers: `--train-ppo STEPS` trains one per `--train-seeds` through `agents.learned.train`.
LEARNED_PENALTY = 1e-4
#: The file in a learned self-trigger's run folder that records what it was trained for (its cell).
TRAINING_RECORD = "self_trigger_training.json"


def learned_cells(
    scenario: Scenario, timesteps: int, seeds: list[int], out: Path, penalty: float = LEARNED_PENALTY
) -> list[dict[str, Any]]:
    """The sweep's training cells: one PPO self-trigger per training seed, keyed by what it trains.

    Raises:
        ValueError: Non-positive steps, no seed or a negative one, or a bad penalty.
    """
    if not (isinstance(timesteps, int) and timesteps >= 1):
        raise ValueError(f"timesteps must be an integer >= 1, got {timesteps!r}")
    if not seeds or any(not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"seeds must be one or more integers >= 0, got {seeds!r}")
    if not (math.isfinite(penalty) and penalty >= 0):
        raise ValueError(f"penalty must be finite and >= 0, got {penalty!r}")
    return [
        {
            "scenario": scenario.key(),
            "algo": "ppo",
            "timesteps": int(timesteps),
            "seed": int(seed),
            "penalty": float(penalty),
            "run": str(Path(out) / f"ppo_{scenario.robot}_{scenario.task}_seed{seed}"),
        }
        for seed in dict.fromkeys(seeds)
    ]


def _learned_config(cell: dict[str, Any]) -> Any:
    from agents.learned import TrainConfig

    scenario = Scenario(**cell["scenario"])
    timesteps, penalty = cell["timesteps"], cell["penalty"]
    return TrainConfig(
        env_id=scenario.env_id(True),
        env_kwargs={
            **scenario.env_kwargs(),
            "episode_steps": scenario.steps,
            "solve_penalty": penalty,
            "measurement_penalty": penalty,
        },
        algo=cell["algo"],
        total_timesteps=timesteps,
        seed=cell["seed"],
        eval_freq=max(timesteps // 8, 1),
        n_envs=4,
        background_eval=False,  # the evaluation in this process: one core per training
        vec_env="dummy",
        checkpoint_freq=0,
        tensorboard=False,
    )


#: The file that marks a run folder as being trained (it holds the training process's id).
LOCK = ".training"


@contextlib.contextmanager
def _training_lock(run: Path) -> Iterator[None]:
    """Hold `run` while training into it, so that a second sweep on the same folder fails, not clobbers.

    Raises:
        ValueError: A live process holds the folder (a lock of a dead process is taken over).
    """
    run.mkdir(parents=True, exist_ok=True)
    lock = run / LOCK
    try:
        holder = int(lock.read_text())
    except (OSError, ValueError):
        holder = None
    if holder is not None and holder != os.getpid():
        try:
            os.kill(holder, 0)
        except ProcessLookupError:
            holder = None  # its trainer died: take the folder over
        except PermissionError:
            pass
        if holder is not None:
            raise ValueError(f"{run} is being trained by process {holder}: rerun when it has finished")
    lock.write_text(str(os.getpid()))
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def train_learned_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """A sweep cell: train one learned self-trigger into `cell["run"]`, unless it is trained already.

    Returns:
        `{"trained": bool, "seconds": wall time of the training, "model": the directory to load}`.
    """
    from agents.learned import train

    run = Path(cell["run"])
    start, trained = time.perf_counter(), False
    if not model_recorded(run, TRAINING_RECORD, cell):
        with _training_lock(run):
            train(_learned_config(cell), run)
            (run / TRAINING_RECORD).write_text(json.dumps(cell, indent=1))
        trained = True
    best = run / "best"
    model = best if (best / "model.zip").exists() else run / "final"
    return {"trained": trained, "seconds": time.perf_counter() - start, "model": str(model.resolve())}


def train_learned(
    scenario: Scenario,
    timesteps: int,
    seeds: list[int],
    out: Path,
    penalty: float = LEARNED_PENALTY,
    workers: int = 1,
    backend: str = "process",
) -> list[str]:
    """Train (or reuse) PPO self-triggers, one per seed, as cells of the sweep; their `learned:` specs.

    The cells run in `out` (`out/cells`, one process per training, `workers` at once); a rerun trains only
    the seeds whose model is missing or was trained under other settings (`TRAINING_RECORD`).

    Raises:
        ValueError: Bad arguments, or a training that failed (its error's last line).
    """
    from benchmarks.sweep import cell_key, run_trainings

    cells = learned_cells(scenario, timesteps, seeds, out, penalty)
    records, pending = run_trainings(
        cells,
        train_learned_cell,
        Path(out),
        lambda c: model_recorded(Path(c["run"]), TRAINING_RECORD, c),
        lambda c: f"seed {c['seed']}",
        backend=backend,
        workers=workers,
        description="training",
    )
    for record in records:
        result = record["result"]
        ran = cell_key(record["cell"]) in pending and result["trained"]
        verb = f"trained in {result['seconds']:.0f} s" if ran else "reused"
        print(f"learned PPO seed {record['cell']['seed']}: {verb} ({result['model']})", flush=True)
    return [f"learned:{record['result']['model']}" for record in records]
