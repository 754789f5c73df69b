"""Learned triggers: train stable-baselines3 policies on the trigger environments, run them as agents.

`train(TrainConfig(...), out)` trains PPO, A2C or DQN on any trigger environment id (vectorised workers,
`TriggerFeatures` observations, `VecNormalize`, TensorBoard logs, a progress bar, periodic checkpoints
and the best model by evaluation on held-out seeds), and `LearnedTrigger(env, out)` loads the result as a
`TriggerAgent` beside the periodic, event-triggered and threshold agents.

- `agents.learned.features`: `TriggerFeatures`, the observation transform of training and inference, and
  its wrapper;
- `agents.learned.config`: the algorithms, `TrainConfig` and `TrainResult`;
- `agents.learned.training`: `train` and the (vectorised) training environments;
- `agents.learned.vec_env`: `WorkerVecEnv`, several environments per worker process (one forward pass
  of the policy for all of them; the first share optionally in the training process, and only the step
  infos' keys that are read sent back);
- `agents.learned.timing`: where a run's time goes (`TrainResult.timing`);
- `agents.learned.storage`: the files of a run (layout, metadata) and `resolve_model` / `load_metadata`;
- `agents.learned.agent`: `LearnedTrigger`.

This package imports stable-baselines3 and torch (the `rl` extra); `import agents` does not.
"""

from __future__ import annotations

from gymnasium.error import DependencyNotInstalled

try:
    import stable_baselines3  # noqa: F401
    import torch  # noqa: F401
except ImportError as _missing:  # as gymnasium does for its optional dependencies
    raise DependencyNotInstalled(
        f"learned triggers need the 'rl' extra (stable-baselines3 and torch), which is not installed "
        f"({_missing}): pip install -e '.[rl]'"
    ) from _missing

from agents.learned.agent import LearnedTrigger
from agents.learned.config import ALGORITHMS, DEFAULT_ALGO_KWARGS, TrainConfig, TrainResult
from agents.learned.features import TriggerFeatures, TriggerFeaturesWrapper
from agents.learned.storage import load_metadata, resolve_model
from agents.learned.training import make_env_factory, make_vec_env, train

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
