"""Learned triggers: train stable-baselines3 policies on the trigger environments, run them as agents.

`train(TrainConfig(...), out)` trains PPO, A2C or DQN on any trigger environment id, the self-triggered
ones (`...SelfTrigger-v0`, whose `Discrete(K)` action is the hold length) included (vectorised workers,
`TriggerFeatures` observations, `VecNormalize`, TensorBoard logs, a progress bar, periodic checkpoints
and the best model by evaluation on held-out seeds), and `LearnedTrigger(env, out)` loads the result as a
`TriggerAgent` beside the periodic, event-triggered and threshold agents.

- `agents.learned.features`: `TriggerFeatures`, the observation transform of training and inference, and
  its wrapper;
- `agents.learned.config`: the algorithms, `TrainConfig` and `TrainResult`;
- `agents.learned.training`: `train` and the (vectorised) training environments;
- `agents.learned.callbacks`: the training's callbacks (the best model, held-out evaluations, episode
  statistics);
- `agents.learned.torch_setup`: the torch settings of a run (unchecked distributions, batched optimiser
  steps, an early import);
- `agents.learned.vec_env`: `WorkerVecEnv`, several environments per worker process (one forward pass
  of the policy for all of them; the first share optionally in the training process, and only the step
  infos' keys that are read sent back);
- `agents.learned.worker`: what a worker process runs (the environments' factory and monitor, the
  command loop), without torch or stable-baselines3;
- `agents.learned.evaluation`: `BackgroundEval`, the model selection played by a process of its own
  (`agents.learned.evaluator`) between rollouts, while the training goes on;
- `agents.learned.timing`: where a run's time goes (`TrainResult.timing`);
- `agents.learned.storage`: the files of a run (layout, metadata) and `resolve_model` / `load_metadata`;
- `agents.learned.agent`: `LearnedTrigger`.

This package needs stable-baselines3 and torch (the `rl` extra); importing it without them fails, naming
the extra. Its names load their modules (and so torch) on first access, so that a worker process, which
imports only `agents.learned.worker`, never imports torch; `import agents` does not either.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

from gymnasium.error import DependencyNotInstalled

#: The modules of the `rl` extra, checked (found, not imported) when this package is imported.
_RL_MODULES = ("stable_baselines3", "torch")


def _require_rl() -> None:
    """Raise `DependencyNotInstalled`, naming the extra, if a module of the `rl` extra is missing."""
    missing = [name for name in _RL_MODULES if importlib.util.find_spec(name) is None]
    if missing:  # as gymnasium does for its optional dependencies
        raise DependencyNotInstalled(
            f"learned triggers need the 'rl' extra (stable-baselines3 and torch), which is not installed "
            f"(No module named {', '.join(repr(name) for name in missing)}): pip install -e '.[rl]'"
        )


_require_rl()

#: The public names and the modules that define them, imported on first access (PEP 562).
_EXPORTS = {
    "ALGORITHMS": "config",
    "DEFAULT_ALGO_KWARGS": "config",
    "LearnedTrigger": "agent",
    "TrainConfig": "config",
    "TrainResult": "config",
    "TriggerFeatures": "features",
    "TriggerFeaturesWrapper": "features",
    "load_metadata": "storage",
    "make_env_factory": "training",
    "make_vec_env": "training",
    "resolve_model": "storage",
    "train": "training",
}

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

if TYPE_CHECKING:
    from agents.learned.agent import LearnedTrigger
    from agents.learned.config import ALGORITHMS, DEFAULT_ALGO_KWARGS, TrainConfig, TrainResult
    from agents.learned.features import TriggerFeatures, TriggerFeaturesWrapper
    from agents.learned.storage import load_metadata, resolve_model
    from agents.learned.training import make_env_factory, make_vec_env, train


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later accesses skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
