"""Periodic NMPC: recompute every `period` steps."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from agents.base import TriggerAgent

__all__ = ["PeriodicMPC"]


class PeriodicMPC(TriggerAgent):
    """Standard NMPC (`period=1`: solve at every step), or every `period` steps, holding in between.

    Args:
        env: The trigger environment.
        period: Steps between solves, `1 <= period <= N` (the environment forces a solve at `N` anyway).
    """

    def __init__(self, env: gym.Env, period: int = 1) -> None:
        super().__init__(env)
        if not (isinstance(period, int | np.integer) and 1 <= period <= self.horizon):
            raise ValueError(f"period must be an integer in [1, N={self.horizon}], got {period!r}")
        self.period = int(period)

    def decide(self, observation: np.ndarray) -> bool:
        """Recompute once `period` inputs of the plan have been applied."""
        return self.plan_age_steps(observation) >= self.period

    def __repr__(self) -> str:
        return f"PeriodicMPC(period={self.period})"
