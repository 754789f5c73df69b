"""The base of the triggering agents: SB3's `predict` over the trigger environments' observations."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from etmpc_gym.envs.trigger import RECOMPUTE, TriggerEnv

__all__ = ["TriggerAgent"]


class TriggerAgent:
    """A policy that answers "hold (0) or recompute (1)" from a `TriggerEnv` observation.

    Subclasses implement `decide(observation) -> bool` for one observation. `predict` follows
    stable-baselines3 (`predict(observation, state=None, episode_start=None, deterministic=True)
    -> (action, state)`), accepts one observation or a batch (vector environments), and calls `reset`
    where `episode_start` is set, so `stable_baselines3.common.evaluation.evaluate_policy` runs an agent
    like a trained model.

    Args:
        env: The trigger environment the agent runs on (or any wrapper of one): the agent reads the
            observation layout, the horizon and the constants from it.
    """

    def __init__(self, env: gym.Env) -> None:
        base = env.unwrapped
        if not isinstance(base, TriggerEnv):
            raise TypeError(f"agents run on trigger environments (TriggerEnv), got {type(base).__name__}")
        self.slices = base.obs_slices
        self.horizon = base.horizon
        self.constants = base.mpc.constants
        self.continuous = base.continuous

    def reset(self) -> None:
        """Start an episode (stateless agents have nothing to forget)."""

    def decide(self, observation: np.ndarray) -> bool:
        """Return `True` to recompute at this observation."""
        raise NotImplementedError

    def decide_batch(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions (0 or 1) for a batch `(n, obs_dim)`; by default `decide` row by row.

        Agents that evaluate a whole batch at once (a neural policy) override this instead of `predict`.
        """
        return np.array([RECOMPUTE if self.decide(row) else 0 for row in observations], dtype=np.int64)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Return the action(s) for one observation `(obs_dim,)` or a batch `(n, obs_dim)`."""
        obs = np.asarray(observation, dtype=float)
        if episode_start is not None and np.any(episode_start):
            self.reset()
        if obs.ndim == 1:
            return np.int64(self.decide_batch(obs[None], deterministic)[0]), state
        return self.decide_batch(obs, deterministic), state

    def plan_age_steps(self, observation: np.ndarray) -> int:
        """Steps since the last solve, `m`, from the observation."""
        return round(float(observation[self.slices["plan_age"]]) * self.horizon)
