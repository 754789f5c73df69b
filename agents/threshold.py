"""Simple triggers: a threshold on the prediction error, and a random sanity baseline."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from agents.base import TriggerAgent

__all__ = ["RandomTrigger", "ThresholdTrigger"]


class ThresholdTrigger(TriggerAgent):
    """Recompute when the prediction error `e = ||x - xhat||` exceeds `epsilon`.

    Args:
        env: The trigger environment.
        epsilon: The threshold (>= 0; 0 recomputes at any error).
    """

    def __init__(self, env: gym.Env, epsilon: float) -> None:
        super().__init__(env)
        if not (isinstance(epsilon, int | float) and math.isfinite(epsilon) and epsilon >= 0):
            raise ValueError(f"epsilon must be finite and >= 0, got {epsilon!r}")
        self.epsilon = float(epsilon)

    def decide(self, observation: np.ndarray) -> bool:
        """Recompute iff `e > epsilon`."""
        return bool(observation[self.slices["e"]] > self.epsilon)

    def __repr__(self) -> str:
        return f"ThresholdTrigger(epsilon={self.epsilon:g})"


class RandomTrigger(TriggerAgent):
    """Recompute with probability `p` at every step (a sanity baseline).

    Args:
        env: The trigger environment.
        p: Probability of a solve, in `[0, 1]`.
        seed: Seed of the agent's own generator, or a `numpy.random.Generator` to draw from (the agent's
            only source of randomness).
    """

    def __init__(self, env: gym.Env, p: float, seed: int | np.random.Generator | None = 0) -> None:
        super().__init__(env)
        if not (isinstance(p, int | float) and 0 <= p <= 1):
            raise ValueError(f"p must be in [0, 1], got {p!r}")
        self.p = float(p)
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Keep the generator running across episodes: a seed gives one stream over all of them."""

    def decide(self, observation: np.ndarray) -> bool:
        """Draw the decision."""
        return bool(self.rng.uniform() < self.p)

    def __repr__(self) -> str:
        return f"RandomTrigger(p={self.p:g})"
