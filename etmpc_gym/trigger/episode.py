"""The episode of a trigger environment as a value (`EpisodeState`, `RuleState`) and a step's `StepDecision`.

A `TriggerEnv` (`etmpc_gym.trigger.env`) keeps, besides the NMPC and the other parts it builds once, the
state of its current episode: the measured state, the plan being followed and its nominal prediction, its
age, the hold gains and rule bounds of the plan, the prediction error, the cost-check bookkeeping and what
the triggering rules accumulated since the last solve. `TriggerEnv.export_episode()` returns it as an
`EpisodeState` and `TriggerEnv.load_episode(state)` puts one back, so that one set of built parts can serve
several episodes (a vectorised environment keeps one state per environment of its batch, or as arrays),
and a search can branch from a state and come back.

The snapshot shares its arrays with the environment (they are never written in place by the environment:
a step replaces them), so exporting costs no copy; treat them as read-only, or copy before writing.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from etmpc_gym.mpc.nmpc import Plan

__all__ = ["EpisodeState", "RuleState", "StepDecision", "export_rules", "load_rules", "printed_rule_terms"]


@dataclass(frozen=True)
class RuleState:
    """What a `RuleMonitor` (`etmpc_gym.trigger.rules`) accumulated since the last solve.

    Attributes:
        bounds: The bounds the rules evaluate (the plan's `PlanBounds`, the `GlobalBounds`, or `None`).
        goal: The state the rules measure against (`RuleMonitor.x_goal`).
        sum: `sum_i ||x_{k+j-i} - x_g||^omega` of (24a).
        first_term: `||x_k - x_g||^omega`, the right side of (24b) over `alpha`.
        lhs_prev: The previous step's left side of (24b).
        lq: `L_Q(t)`, the integral of (19)'s right side so far.
        t_since_solve: Seconds since the solve at which `lq` was last advanced.
        last_19: The corrected and printed left sides of (19) and `L_Q` at the last sub-step.
        ratios: `(ratio_24a, ratio_24b, ratio_19, ratio_19_printed)`.
        terms: The rules' `info` terms (`RULE_INFO_KEYS`' order).
    """

    bounds: Any
    goal: np.ndarray
    sum: float
    first_term: float
    lhs_prev: float
    lq: float
    t_since_solve: float
    last_19: tuple[float, float, float]
    ratios: tuple[float, float, float, float]
    terms: tuple[float, ...]


@dataclass(frozen=True)
class EpisodeState:
    """The episode of a `TriggerEnv` between two steps (see the module docstring).

    Attributes:
        x: The measured state `(nx,)`.
        plan: The plan being followed (`None`: none; the next step solves, unless dual mode's `h` acts).
        xhat: The plan's nominal prediction `(N + 1, nx)` from the state it was computed at.
        bounds: The rules' bounds of the plan (or the global ones).
        gains: The hold gains `K_m` of the plan `(N, nu, nx)` (zero for the open-loop hold).
        xhat_local: After a local-control hold, the one-step prediction `F(x_prev, h(x_prev))`, else `None`.
        age: `m`, the plan inputs applied since the solve.
        e: The prediction error `||x - xhat_m||`.
        in_phi: Whether `x` is in the terminal region `Phi`.
        cost_since_solve: `sum L(x_i, u_i)` of the inputs applied since the solve (the cost check's).
        reference_cost: The cost check's reference `J*`.
        check: The cost check's `(feasible, cost_candidate)` for the next decision.
        solve_next: Whether the next step solves whatever its action (after a failed solve).
        n_solves: Solves in this episode.
        rules: The rules' accumulation (`RuleState`).
    """

    x: np.ndarray
    plan: Plan | None
    xhat: np.ndarray
    bounds: Any
    gains: np.ndarray
    xhat_local: np.ndarray | None
    age: int
    e: float
    in_phi: bool
    cost_since_solve: float
    reference_cost: float
    check: tuple[float, float]
    solve_next: bool
    n_solves: int
    rules: RuleState

    def replace(self, **changes: Any) -> EpisodeState:
        """A copy with `changes` (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)


@dataclass
class StepDecision:
    """One step of a `TriggerEnv` in the making: what `begin_step`, `solve_now` and `choose_input` decided.

    Attributes:
        x: The measured state the step starts from.
        recompute: Whether the action asked for a solve.
        forced: Whether the step solves regardless of the action (`info["forced"]`).
        solved: Whether the step solves (`recompute or forced`).
        failed: Whether the OCP's solve failed.
        recovered: Whether the recovery problem was solved (and its plan adopted) instead.
        fallback: What replaced a failed solve's plan (`etmpc_gym.trigger.phases.SOLVE_FALLBACKS`).
        solve_time: Wall seconds of the step's solves.
        check_time: Wall seconds of the plan analysis and the cost check.
        status: The OCP solver's status (`"held"` without a solve).
        u: The input the step applies (after `choose_input`).
        source: Where it comes from (`info["hold_source"]`).
    """

    x: np.ndarray
    recompute: bool
    forced: bool
    solved: bool
    failed: bool = False
    recovered: bool = False
    fallback: str = "none"
    solve_time: float = 0.0
    check_time: float = 0.0
    status: str = "held"
    u: np.ndarray | None = None
    source: str = "plan"


def export_rules(monitor: Any) -> RuleState:
    """`monitor`'s (a `RuleMonitor`'s) accumulation since the last solve as a `RuleState`."""
    m = monitor
    return RuleState(
        bounds=m.bounds,
        goal=m.x_goal,
        sum=m._sum,
        first_term=m._first_term,
        lhs_prev=m._lhs_prev,
        lq=m._lq,
        t_since_solve=m._t_since_solve,
        last_19=m._last_19,
        ratios=(m.ratio_a, m.ratio_b, m.ratio_19, m.ratio_19_printed),
        terms=m.terms,
    )


def load_rules(monitor: Any, state: RuleState) -> None:
    """Put `state` into `monitor` (a `RuleMonitor`): it then goes on as the monitor `state` came from."""
    m = monitor
    if m.bounds is not state.bounds:
        m.restart(state.bounds)  # the bounds' sampled shortcut with them
    if m.x_goal is not state.goal:
        m.x_goal = state.goal
    m._sum, m._first_term, m._lhs_prev = state.sum, state.first_term, state.lhs_prev
    m._lq, m._t_since_solve, m._last_19 = state.lq, state.t_since_solve, state.last_19
    m.ratio_a, m.ratio_b, m.ratio_19, m.ratio_19_printed = state.ratios
    m.terms = state.terms


def printed_rule_terms(monitor: Any, elapsed: float) -> tuple[float, float]:
    """The printed (19)'s factor of `e` and its disturbance terms `elapsed` s after a solve (`RuleMonitor`'s).

    The printed (19) is `slope e + terms`; both depend on the time left `max(T_p - elapsed, 0)` alone, and
    the monitor caches them by it.
    """
    remaining = max(monitor.prediction_time - elapsed, 0.0)
    return monitor._printed_terms.get(remaining) or monitor._printed(remaining)
