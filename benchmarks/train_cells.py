"""The cells of `etmpc train`'s solve-penalty sweep: one model each, trained in a worker process.

`sweep_cells` turns the checked options into one JSON-like cell per solve penalty (everything a worker
needs: the environment id and its arguments, the algorithm, the counts, the seeds and the run folder,
`<out>/<algo>_p<penalty>`); `benchmarks.sweep.run_sweep` hands each to `train_cell`, which builds the
training environment's arguments (the disturbance, the NMPC's horizon and tightening, the hold options of
a recompute-or-hold id or the measurement price of a self-triggered one), trains the model through
`agents.learned.train` and returns its record (the model's path, the wall time per phase, the best
evaluation reward). `trained_agent_spec` is the agent spec that names the trained model afterwards.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from benchmarks.checks import parse_disturbance
from benchmarks.train_checks import is_self_triggered
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["sweep_cells", "train_cell", "trained_agent_spec"]


def sweep_cells(
    args: argparse.Namespace, robot_kwarg: str | None, penalties: list[float]
) -> list[dict[str, Any]]:
    """One cell per solve penalty, from the checked options (`robot_kwarg`: the environment's `robot=`)."""
    return [
        {
            "env": args.env,
            "robot": robot_kwarg,
            "algo": args.algo,
            "disturbance": args.disturbance,
            "solve_penalty": penalty,
            "horizon": args.horizon,
            "hold": args.hold,
            "dual_mode": args.dual_mode,
            "tightening": args.tightening,
            "measurement_penalty": args.measurement_penalty,
            "timesteps": args.timesteps,
            "n_envs": args.n_envs,
            "n_workers": args.n_workers,
            "seed": args.seed,
            "eval_seed": args.eval_seed,
            "eval_episodes": args.eval_episodes,
            "eval_envs": args.eval_envs,
            "eval_freq": args.eval_freq,
            "checkpoint_freq": args.checkpoint_freq,
            "normalize": not args.no_normalize,
            "ratios": not args.no_ratios,
            "steps": args.steps,
            "progress_bar": not args.no_progress_bar and len(penalties) == 1,
            "verbose": args.verbose,
            "run": str((args.out / f"{args.algo}_p{penalty:g}").resolve()),
            # only when asked: the cells of earlier sweeps keep their keys (and resume)
            **({"vec_env": args.vec_env} if getattr(args, "vec_env", "auto") != "auto" else {}),
        }
        for penalty in penalties
    ]


def trained_agent_spec(run: str | Path, options: str) -> str:
    """The agent spec that names a model `etmpc train` wrote: `learned:RUN@OPTIONS`, RUN its run folder.

    The one name of a trained model that `etmpc train` prints and `etmpc bench --agent` and `etmpc compare
    --agents` accept (the run folder's `best/` model, else its `final/` one).
    """
    return f"learned:{Path(run)}@{options}"


def train_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """Train one model of the sweep (in a worker process: its NMPCs are built there)."""
    from agents.learned import TrainConfig, TriggerFeatures, train

    name, bound = parse_disturbance(cell["disturbance"])
    tightening = {"tightening": cell["tightening"]} if cell.get("tightening") else {}
    env_kwargs = {
        "disturbance": name,
        "disturbance_bound": bound,
        "solve_penalty": cell["solve_penalty"],
        "mpc_settings": MPCSettings(horizon=cell["horizon"], **tightening),
    }
    self_triggered = is_self_triggered(cell["env"])
    if self_triggered:  # holds run open loop; the episode counts plant steps, not decisions
        env_kwargs["measurement_penalty"] = cell["measurement_penalty"]
        env_kwargs["episode_steps"] = cell["steps"]
    else:
        env_kwargs["hold"] = cell["hold"]
        env_kwargs["dual_mode"] = cell["dual_mode"]
    if cell.get("robot"):
        env_kwargs["robot"] = cell["robot"]
    config = TrainConfig(
        env_id=cell["env"],
        env_kwargs=env_kwargs,
        algo=cell["algo"],
        total_timesteps=cell["timesteps"],
        n_envs=cell["n_envs"],
        n_workers=cell.get("n_workers"),
        seed=cell["seed"],
        eval_seed=cell["eval_seed"],
        n_eval_episodes=cell["eval_episodes"],
        n_eval_envs=cell.get("eval_envs"),
        eval_freq=cell["eval_freq"],
        checkpoint_freq=cell["checkpoint_freq"],
        normalize=cell["normalize"],
        features=TriggerFeatures(ratios=cell["ratios"]),
        max_episode_steps=None if self_triggered else cell["steps"],
        progress_bar=cell["progress_bar"],
        verbose=cell["verbose"],
        vec_env=cell.get("vec_env", "auto"),
    )
    result = train(config, Path(cell["run"]))
    return {
        "solve_penalty": cell["solve_penalty"],
        "model": str(Path(result.model).resolve()),
        "train_wall_time_s": result.wall_time,
        "timesteps": result.timesteps,
        "best_eval_reward": result.best_mean_reward,
        # where the time went, one column per phase (train_setup_s, train_env_steps_s, ...)
        **{f"train_{phase}_s": seconds for phase, seconds in result.timing.as_dict().items()},
    }
