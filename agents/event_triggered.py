"""Event-triggered NMPC: the paper's rules (24a)/(24b) and (19), and the certified cost check."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from agents.base import TriggerAgent

__all__ = ["RULES", "EventTriggeredMPC"]

#: `"discrete"` (24a)/(24b), `"continuous"` (19) corrected with Gronwall's bound, `"continuous_printed"`
#: (19) as printed (for the record), `"cost"` the certified cost check.
RULES = ("discrete", "continuous", "continuous_printed", "cost")


class EventTriggeredMPC(TriggerAgent):
    """Recompute when a triggering condition is violated (the theory is in `docs/theory.md`).

    - `rule="discrete"` (24a)/(24b): hold while `L_Zj e_j <= S_j` and
      `L_Zj e_j - S_j <= L_Z(j-1) e_(j-1) - S'_(j-1)`, with
      `S_j = sigma alpha sum_{i=0..j} ||x_{k+j-i}||^omega` and `S'_(j-1)` the sum over `i = 0..j-1`, as
      printed in the paper. With those sums the two sides of (24b) differ by `sigma alpha ||x_k||^omega`
      only (the first state after the solve); reading `S'_(j-1)` as "the same expression one step
      earlier" (`sum_{i=1..j} ||x_{k+j-i}||^omega`) would replace `x_k` by the newest state `x_{k+j}`.
      `L_Zj` comes from the environment's `rule_constants` (by default along the current plan). The
      environment provides both rules as the `sigma`-free ratios `ratio_24a` and `ratio_24b`; a rule holds
      iff its ratio is `<= sigma`.
    - `rule="continuous"`: (19) corrected with Gronwall's bound,
      `[L_F (exp(L_f s) - 1)/L_f + L_E exp(L_f s)] e(t) <= sigma L_Q(t)` (which holds right after a solve);
      `rule="continuous_printed"`: (19) as printed,
      `(L_F s + L_E) e(t) + L_F mu(s) + L_E gamma(s) <= sigma L_Q(t)` with the derived `mu`, `gamma`
      (which fails right after every solve under any disturbance). Both need `time_model="continuous"`;
      the environment evaluates them at every plant sub-step, and the solve happens at the first control
      step after a violation: *sampled-data* event triggering.
    - `rule="cost"`, the certified cost check: hold iff the candidate of the environment's hold law from
      the measured state (the rest of the plan, then the local controller `h`, simulated with the nominal
      model) is feasible for the OCP and `Jbar <= max(J* - sigma sum_{since the solve} L(x_i, u_i),
      level)`. With `level = 0` every hold keeps the paper's decrease `J <= J* - sigma sum L`, so (given
      a solver that returns no worse than the feasible candidate) the optimal cost decreases along the
      closed loop like a Lyapunov function; with `level > 0` the decrease is demanded only above the
      level: a hold that only the level permits has `Jbar <= level`, which puts the state within
      `sqrt(level / lambda_min(Q))` of the goal (practical stability to that ball). A check is one
      compiled nominal simulation of `N` steps, computed by the environment (`cost_check=True`) and
      reported in `info["check_time"]`.

    The plan is always recomputed when it runs out (`j = N`; forced by the environment, except inside the
    terminal region in dual mode).

    Args:
        env: The trigger environment.
        rule: One of `RULES`.
        sigma: The paper's `sigma`, `0 < sigma < 1`. For `rule="cost"` any `sigma > 0`: the nominal
            candidate has exactly `Jbar = J* - sum L`, so `sigma <= 1` holds wherever the disturbance
            did not undo a share `1 - sigma` of the decrease, and `sigma > 1` demands more decrease than
            the plan itself provides: far from the goal, where holding an open-loop plan through a
            disturbance is expensive, it solves, and near the goal `level` takes over.
        level: For `rule="cost"`: the cost level below which a feasible candidate is always held (>= 0).
    """

    def __init__(self, env: gym.Env, rule: str = "discrete", sigma: float = 0.5, level: float = 0.0) -> None:
        super().__init__(env)
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        top = math.inf if rule == "cost" else 1.0
        if not (isinstance(sigma, int | float) and math.isfinite(sigma) and 0 < sigma < top):
            allowed = "(0, inf)" if rule == "cost" else "(0, 1)"
            raise ValueError(f"sigma must be in {allowed} for rule={rule!r}, got {sigma!r}")
        if not (isinstance(level, int | float) and math.isfinite(level) and level >= 0):
            raise ValueError(f"level must be finite and >= 0, got {level!r}")
        if rule.startswith("continuous") and not self.continuous:
            raise ValueError(
                f"rule={rule!r} is the continuous-time condition (19): make the environment with "
                "time_model='continuous'"
            )
        if rule != "cost":  # with every ratio at 0 the rule would hold whatever happens
            self._require_rules(f"rule={rule!r}")
        if rule == "cost" and not env.unwrapped.cost_check:
            raise ValueError(
                "rule='cost' reads the candidate check: make the environment with cost_check=True"
            )
        self.rule = rule
        self.sigma = float(sigma)
        self.level = float(level)

    def decide(self, observation: np.ndarray) -> bool:
        """Recompute iff the rule is violated at this observation."""
        s = self.slices
        if self.rule == "discrete":
            return bool(observation[s["ratio_24a"]] > self.sigma or observation[s["ratio_24b"]] > self.sigma)
        if self.rule == "continuous":
            return bool(observation[s["ratio_19"]] > self.sigma)
        if self.rule == "continuous_printed":
            return bool(observation[s["ratio_19_printed"]] > self.sigma)
        if observation[s["candidate_feasible"]] < 0.5:
            return True
        decrease = observation[s["cost_plan"]] - self.sigma * observation[s["cost_since_solve"]]
        allowed = max(decrease, self.level)
        return bool(observation[s["cost_candidate"]] > allowed)

    def __repr__(self) -> str:
        extra = f", level={self.level:g}" if self.rule == "cost" else ""
        return f"EventTriggeredMPC(rule={self.rule!r}, sigma={self.sigma:g}{extra})"
