"""Event-triggered NMPC with the paper's rules: discrete (24a)/(24b), continuous (19)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from agents.base import TriggerAgent

__all__ = ["RULES", "EventTriggeredMPC"]

RULES = ("discrete", "continuous")


class EventTriggeredMPC(TriggerAgent):
    """Recompute when the paper's triggering condition is violated.

    - `rule="discrete"` (24a)/(24b): hold while `L_Zj e_j <= S_j` and
      `L_Zj e_j - S_j <= L_Z(j-1) e_(j-1) - S'_(j-1)`, with
      `S_j = sigma alpha sum_{i=0..j} ||x_{k+j-i}||^omega` and `S'_(j-1)` the sum over `i = 0..j-1`, as
      printed in the paper. With those sums the two sides of (24b) differ by `sigma alpha ||x_k||^omega`
      only (the first state after the solve); reading `S'_(j-1)` as "the same expression one step
      earlier" (`sum_{i=1..j} ||x_{k+j-i}||^omega`) would replace `x_k` by the newest state `x_{k+j}`.
      The environment provides both rules as the `sigma`-free ratios `ratio_24a` and `ratio_24b`; a
      rule holds iff its ratio is `<= sigma`.
    - `rule="continuous"` (19): hold while `(L_F s + L_E) e(t) + L_F mu(s) + L_E gamma(s) <= sigma L_Q(t)`,
      with the derived forms of PAPER_NOTES. It needs `time_model="continuous"`; the environment evaluates
      it at every plant sub-step, and the solve happens at the first control step after a violation: this
      is *sampled-data* event triggering (the plan is applied in control periods, so an event between two
      control instants waits for the next one).

    The plan is always recomputed when it runs out (`j = N`; forced by the environment).

    Args:
        env: The trigger environment.
        rule: `"discrete"` or `"continuous"`.
        sigma: The paper's `sigma`, `0 < sigma < 1`.
    """

    def __init__(self, env: gym.Env, rule: str = "discrete", sigma: float = 0.5) -> None:
        super().__init__(env)
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        if not (isinstance(sigma, int | float) and math.isfinite(sigma) and 0 < sigma < 1):
            raise ValueError(f"sigma must be in (0, 1), got {sigma!r}")
        if rule == "continuous" and not self.continuous:
            raise ValueError(
                "rule='continuous' is the continuous-time condition (19): make the environment with "
                "time_model='continuous'"
            )
        self.rule = rule
        self.sigma = float(sigma)

    def decide(self, observation: np.ndarray) -> bool:
        """Recompute iff the rule is violated at this observation."""
        if self.rule == "discrete":
            return bool(
                observation[self.slices["ratio_24a"]] > self.sigma
                or observation[self.slices["ratio_24b"]] > self.sigma
            )
        return bool(observation[self.slices["ratio_19"]] > self.sigma)

    def __repr__(self) -> str:
        return f"EventTriggeredMPC(rule={self.rule!r}, sigma={self.sigma:g})"
