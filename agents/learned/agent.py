"""`LearnedTrigger`: a policy saved by `agents.learned.train`, loaded as a triggering agent."""

from __future__ import annotations

import json
import pickle
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecNormalize

from agents.base import TriggerAgent
from agents.learned.config import ALGORITHMS
from agents.learned.features import TriggerFeatures
from agents.learned.storage import resolve_model
from etmpc_gym.envs.trigger import RECOMPUTE
from etmpc_gym.errors import ModelMismatchWarning

__all__ = ["LearnedTrigger"]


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
