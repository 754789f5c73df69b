"""Self-triggering agents: at every solve of a `SelfTriggerEnv`, how many steps to hold (`k`, action `k - 1`).

- `SelfTriggeredMPC(env, rule="tube" | "cost", sigma, level)`: the largest certified hold
  (`etmpc_gym.trigger.self_certificate.HoldCertificate`); `rule="paper"`: the self-triggered reading of
  (24a)/(24b) on the prediction (`paper_rule_hold`).
  With `ball=B, spread=s` a hold may also last while its tube stays in a ball about the goal (and far
  from it, within a share `s` of the nominal distance beyond the ball).
- `FixedHoldMPC(env, k)`: the fixed schedule, measure and solve every `k` steps (`every:K`).

They read the current plan from the environment (the controller's side of the loop knows its plan): one
environment, not a vector of them. On a tracking task (`task="track"`) the certificates check the hold
against the terminal ingredients that move with the reference: make the reach twin with
`track_terminal="moving"` (under the default `"cost"` they refuse it). The theory is in
`docs/theory.md`, the usage in `docs/self_triggered.md`.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["SELF_RULES", "FixedHoldMPC", "SelfTriggerAgent", "SelfTriggeredMPC"]

#: The rules of `SelfTriggeredMPC`.
SELF_RULES = ("tube", "cost", "paper")


class SelfTriggerAgent:
    """Base of the agents of a `SelfTriggerEnv`: `predict` returns the action `k - 1` of `hold()`'s `k`.

    Args:
        env: The self-triggered environment (or a wrapper of one).
    """

    def __init__(self, env: gym.Env) -> None:
        from etmpc_gym.trigger.self_env import SelfTriggerEnv

        base = env.unwrapped
        if not isinstance(base, SelfTriggerEnv):
            raise TypeError(f"self-triggering agents run on a SelfTriggerEnv, got {type(base).__name__}")
        self.env = base
        self.max_hold = base.max_hold

    def reset(self) -> None:
        """Start an episode (nothing to forget)."""

    def hold(self) -> int:
        """The hold length `k` for the current decision."""
        raise NotImplementedError

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.int64, Any]:
        """The action `k - 1` for the environment's current decision (`observation` is that decision's)."""
        if np.ndim(observation) != 1:
            raise ValueError("self-triggering agents act on one environment's observation, not a batch")
        return np.int64(self.hold() - 1), state


class FixedHoldMPC(SelfTriggerAgent):
    """Measure and solve every `k` steps, holding the plan open loop in between (`every:K`).

    Args:
        env: The self-triggered environment.
        k: The hold length, `1 <= k <= K`.
    """

    def __init__(self, env: gym.Env, k: int = 1) -> None:
        super().__init__(env)
        if not (isinstance(k, int | np.integer) and not isinstance(k, bool) and 1 <= k <= self.max_hold):
            raise ValueError(f"k must be an integer in [1, K={self.max_hold}], got {k!r}")
        self.k = int(k)

    def hold(self) -> int:
        """`k`."""
        return self.k

    def __repr__(self) -> str:
        return f"FixedHoldMPC(k={self.k})"


class SelfTriggeredMPC(SelfTriggerAgent):
    """The largest hold its rule certifies at every solve.

    Args:
        env: The self-triggered environment (discrete time; the plan analysis on, the defaults).
        rule: One of `SELF_RULES`: `"tube"` and `"cost"` (`HoldCertificate`), `"paper"` ((24a)/(24b) on
            the prediction, `sigma` in (0, 1)).
        sigma: The decrease share (`"tube"`, `"cost"`: > 0) or the rules' `sigma` (`"paper"`).
        level: The cost level below which no decrease is demanded (`"tube"`, `"cost"`; >= 0).
        growth: The tube's growth (`"plan"` or `"global"`).
        tube_factor: The safety factor of the plan's tube (>= 1).
        candidate: The candidate after the hold (`"feedback"` or `"open_loop"`; `None`: `"feedback"`
            with `growth="plan"`, else `"open_loop"`).
        ball: `None`, or the ball about the goal (in one-step tube radii) the tube may stay in instead
            of the cost decreasing (`HoldCertificate`; `"tube"`, `"cost"`).
        spread: With a ball, the share of the nominal distance beyond it the tube may reach (>= 0).
    """

    def __init__(
        self,
        env: gym.Env,
        rule: str = "tube",
        sigma: float = 0.5,
        level: float = 0.0,
        growth: str = "plan",
        tube_factor: float = 1.5,
        candidate: str | None = None,
        ball: float | None = None,
        spread: float = 0.0,
    ) -> None:
        super().__init__(env)
        if candidate is None:
            candidate = "feedback" if growth == "plan" else "open_loop"
        from etmpc_gym.trigger.self_certificate import HoldCertificate, HoldTube

        if rule not in SELF_RULES:
            raise ValueError(f"rule must be one of {SELF_RULES}, got {rule!r}")
        if rule == "paper":
            if not (isinstance(sigma, int | float) and math.isfinite(sigma) and 0 < sigma < 1):
                raise ValueError(f"sigma must be in (0, 1) for rule='paper', got {sigma!r}")
            if self.env.plan_bounds is None and self.env.trigger.analyzer is None:
                raise ValueError(
                    "rule='paper' reads the plan's bounds: keep rule_constants='plan', observe_rules"
                )
            self.tube = HoldTube(self.env.mpc, self.env.torque_env.disturbance_bound, growth, tube_factor)
            self.certificate = None
        else:
            self.certificate = HoldCertificate(
                env, rule, sigma, level, growth, tube_factor, candidate, ball, spread
            )
            self.tube = self.certificate.tube
        self.rule, self.sigma, self.level = rule, float(sigma), float(level)

    def hold(self) -> int:
        """The certified `k` of the current plan."""
        if self.certificate is not None:
            return self.certificate.hold()
        from etmpc_gym.trigger.self_certificate import paper_rule_hold

        return paper_rule_hold(self.env, self.sigma, self.tube)

    def __repr__(self) -> str:
        return f"SelfTriggeredMPC(rule={self.rule!r}, sigma={self.sigma:g}, level={self.level:g})"
