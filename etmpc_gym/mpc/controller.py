"""Periodic NMPC on the torque environments: solve at every step, apply the first input."""

from __future__ import annotations

from typing import Any

import numpy as np

from etmpc_gym.mpc.nmpc import Plan, RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["NMPCController"]


class NMPCController:
    """The reference periodic NMPC for `ManipulatorEnv`: one solve per control step.

    It has stable-baselines3's `predict` signature, so `evaluate_policy` and the benchmarks run it like
    any policy. When a solve fails it applies the next input of the last successful plan, and once that
    plan is used up the terminal controller `h(x)`; `last_plan` and `failures` tell what happened.

    Args:
        env: The torque environment (its robot, `dt`, time model and disturbance bound are read).
        settings: NMPC settings (the environment's `dt` and bound override theirs).
        **overrides: Fields of `MPCSettings`.
    """

    def __init__(self, env: Any, settings: MPCSettings | None = None, **overrides: Any) -> None:
        self.mpc = RobustNMPC.for_env(env, settings, **overrides)
        self.last_plan: Plan | None = None
        self.failures = 0
        self._fallback: Plan | None = None
        self._fallback_age = 0

    def reset(self) -> None:
        """Forget the warm start and the fallback plan (call at every episode start)."""
        self.mpc.reset()
        self.last_plan, self._fallback, self._fallback_age, self.failures = None, None, 0, 0

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Solve from `observation` and return the first planned torque (and `state` unchanged)."""
        if episode_start is not None and np.any(episode_start):
            self.reset()
        x = np.asarray(observation, dtype=float)
        plan = self.mpc.solve(x)
        self.last_plan = plan
        if plan.success:
            self._fallback, self._fallback_age = plan, 0
            return plan.u[0].copy(), state
        self.failures += 1
        self._fallback_age += 1
        if self._fallback is not None and self._fallback_age < self._fallback.horizon:
            return self._fallback.u[self._fallback_age].copy(), state
        return self.mpc.local_control(x), state
