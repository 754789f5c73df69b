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
from etmpc_gym.errors import ModelMismatchWarning
from etmpc_gym.trigger.env import RECOMPUTE

__all__ = ["LearnedTrigger"]


class LearnedTrigger(TriggerAgent):
    """A trained policy (saved by `train`) as a triggering agent.

    The raw observation goes through the model's own `TriggerFeatures` and normalisation statistics, then
    the policy; `predict` has the signature of the other agents (batches in one forward pass).

    Args:
        env: The trigger environment (or a wrapper of one).
        path: A run directory, a model directory, a model `.zip`, or a model set with one run per robot
            (the environment's robot's is taken; see `resolve_model`).
        device: Torch device.

    The features are the same on every task of a robot (the fixed goal, reaching, tracking: the goal is
    read from the observation where it carries one), so one model acts on all of them.

    Raises:
        ValueError: The model was trained on a robot of another state dimension, a model set has no
            model for this robot, or the saved files do not match each other.
    """

    def __init__(self, env: gym.Env, path: str | Path, device: str = "cpu") -> None:
        # On a self-triggered twin the observation is its trigger environment's; the actions are `k - 1`.
        super().__init__(getattr(env.unwrapped, "trigger", env))
        base = env.unwrapped
        robot = base.torque_env.robot.name
        model_path, meta_path, stats_path = resolve_model(path, robot)
        self.path = model_path
        self.metadata = json.loads(meta_path.read_text())
        if self.metadata["nx"] != base.nx:
            raise ValueError(
                f"the model {model_path} was trained on {self.metadata['env_id']} (robot "
                f"{self.metadata['robot']!r}, state dimension {self.metadata['nx']}); this environment "
                f"(robot {robot!r}) has state dimension {base.nx}: a trigger policy does not transfer "
                "between robots, train one for this robot"
            )
        if self.metadata["robot"] != robot:
            warnings.warn(
                f"the model {model_path} was trained on robot {self.metadata['robot']!r}, this environment "
                f"is {robot!r} (same state dimension)",
                ModelMismatchWarning,
                stacklevel=2,
            )
        self.features = TriggerFeatures(**self.metadata["features"])
        if self.features.ratios:  # with every ratio at 0 it would decide on features it never saw
            self._require_rules(f"the model {model_path}")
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
