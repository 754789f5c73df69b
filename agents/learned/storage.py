"""The files of a saved learned trigger: metadata, saving, and finding a model from a run, a folder or a zip.

A run directory holds:

- `best/` and `final/`: `model.zip`, `vecnormalize.pkl` (when normalising) and `metadata.json` (the
  environment id and arguments, the robot, the raw and feature observation shapes, the feature settings,
  the algorithm and the solve penalty);
- `checkpoints/`: `model_<steps>_steps.zip` and `model_vecnormalize_<steps>_steps.pkl` (their metadata is
  the run's `metadata.json`);
- `tb/`: the TensorBoard logs (`rollout/ep_solves` and `rollout/ep_cost` per episode besides SB3's own);
- `eval/evaluations.npz`: the held-out evaluations.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # only for the annotations: the training module imports this one
    from stable_baselines3.common.base_class import BaseAlgorithm

    from agents.learned.config import TrainConfig
    from etmpc_gym.trigger.env import TriggerEnv

__all__ = [
    "METADATA",
    "METADATA_FORMAT",
    "MODEL",
    "VECNORMALIZE",
    "load_metadata",
    "model_metadata",
    "resolve_model",
    "save_model",
]

METADATA = "metadata.json"
MODEL = "model.zip"
VECNORMALIZE = "vecnormalize.pkl"
METADATA_FORMAT = 1


def _jsonable(value: Any) -> Any:
    """`value` as JSON: dataclasses by type and fields, arrays as lists, anything else by its repr."""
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


def model_metadata(config: TrainConfig, base: TriggerEnv, feature_shape: tuple[int, ...]) -> dict[str, Any]:
    """The metadata of a run: what was trained, on which environment, with which observations."""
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


def save_model(model: BaseAlgorithm, directory: Path, metadata: dict[str, Any]) -> None:
    """Save `model`, its `VecNormalize` statistics (if any) and `metadata` (with its steps) in `directory`."""
    directory.mkdir(parents=True, exist_ok=True)
    model.save(directory / MODEL)
    normalizer = model.get_vec_normalize_env()
    if normalizer is not None:
        normalizer.save(str(directory / VECNORMALIZE))
    meta = {**metadata, "timesteps": int(model.num_timesteps)}
    (directory / METADATA).write_text(json.dumps(meta, indent=2))


_CHECKPOINT = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps$")


def _model_dir(path: Path) -> Path | None:
    """The directory of `path`'s model (itself, its `best/`, else its `final/`), or `None`."""
    return next((d for d in (path, path / "best", path / "final") if (d / MODEL).exists()), None)


def resolve_model(path: str | Path, robot: str | None = None) -> tuple[Path, Path, Path | None]:
    """Find the model, its metadata and its normalisation statistics from a run, model dir or zip.

    Args:
        path: A run directory (its `best/`, else its `final/`), a model directory (with `model.zip`),
            a model file (`.zip`; a checkpoint's metadata is that of its run), or a *model set*: a folder
            holding one run per robot, named by the robot (`PATH/two_link`, `PATH/ur5`).
        robot: The robot whose model to take from a model set (ignored for a single model).

    Returns:
        `(model.zip, metadata.json, vecnormalize.pkl or None)`.

    Raises:
        FileNotFoundError: No model or no metadata there.
        ValueError: A model set without a model for `robot` (the message lists the robots it has).
    """
    path = Path(path)
    members = []
    if path.is_dir() and _model_dir(path) is None:
        members = sorted(d.name for d in path.iterdir() if d.is_dir() and _model_dir(d) is not None)
    if members:
        if robot is None:
            raise ValueError(f"{path} is a model set (robots {', '.join(members)}): say which robot")
        if robot not in members:
            raise ValueError(
                f"the model set {path} has no model for robot {robot!r}; it has {', '.join(members)} "
                f"(a model set names its runs by robot; for one run name its folder, e.g. "
                f"{path / members[0]})"
            )
        path = path / robot
    path = Path(path)
    if path.is_dir():
        found = _model_dir(path)
        if found is None:
            raise FileNotFoundError(
                f"no {MODEL} in {path}, {path / 'best'} or {path / 'final'}, and no model set (one run "
                "per robot) either"
            )
        path = found / MODEL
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


def load_metadata(path: str | Path, robot: str | None = None) -> dict[str, Any]:
    """The metadata of a saved model (see `resolve_model` for `path` and `robot`)."""
    return json.loads(resolve_model(path, robot)[1].read_text())
