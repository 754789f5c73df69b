"""The triggering rules' bookkeeping between two solves, for the trigger environments.

`RuleMonitor` keeps what the rules (24a)/(24b) and (19) accumulate since the last solve (the sums of
`||x - x_g||^omega`, the previous left side of (24b), the integral `L_Q(t)`, the largest ratio of (19)) and
turns one step of the plant into the ratios the observation carries. The bounds it evaluates (`L_Zj e_j`,
the left side of the corrected (19)) come from the plan being followed (`PlanBounds`) or from the global
constants (`GlobalBounds`), both in `etmpc_gym.trigger.bounds`; the theory is in `docs/theory.md`.

The ratios are free of `sigma` (each agent applies its own): a rule holds iff its ratio is `<= sigma`.
`0/0` counts as 0. The arithmetic saturates, so that no overflow is raised and no `inf` or NaN reaches an
observation, whatever the state or the disturbance bound: `x/0`, a ratio beyond `RATIO_CAP` and an
undefined ratio (NaN: e.g. a constant that is not defined in this time model, or `inf/inf` far outside
the constraints) read `RATIO_CAP`, which violates the rule for every `sigma < 1` as `inf` would; a power
that overflows is `inf` before it is divided.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["RATIO_CAP", "RULE_INFO_KEYS", "RuleMonitor", "distance", "ratio"]

#: The largest ratio a rule reports (`x/0`, overflow and undefined ratios read it): far above any `sigma`,
#: and small enough that a network fed the raw observation stays finite (1e300 gave NaN logits in PPO's
#: first update). The paper's constants over X x U give larger finite ratios; they read it too.
RATIO_CAP = 1e12

#: The `info` keys of the rules' terms, in the order `RuleMonitor.info` lists them.
RULE_INFO_KEYS = (
    "L_Zj_e_j",
    "S_j_over_sigma",
    "rule_24b_lhs",
    "rule_24b_rhs_over_sigma",
    "rule_19_lhs",
    "rule_19_L_Q",
)
_NO_TERMS = (0.0,) * len(RULE_INFO_KEYS)


def distance(a: np.ndarray, b: np.ndarray) -> float:
    """`||a - b||` of two small vectors.

    `math.dist` on plain-Python lists costs about a quarter of `np.linalg.norm(a - b)` (or of
    `sqrt((a - b) @ (a - b))`) for a few joints, and it scales instead of squaring, so a huge finite
    state gives a finite distance rather than an overflow.
    """
    return math.dist(a.tolist(), b.tolist())


def ratio(numerator: float, denominator: float) -> float:
    """`numerator / denominator`, saturated at `+-RATIO_CAP`: `0/0 = 0`, `x/0 = +-RATIO_CAP`, NaN `RATIO_CAP`.

    A NaN (an undefined term, `inf/inf`) reads `RATIO_CAP`: a rule that cannot be evaluated is violated.
    """
    if denominator > 0:
        value = numerator / denominator
    elif numerator == 0:
        return 0.0
    else:
        value = math.copysign(math.inf, numerator)
    if -RATIO_CAP <= value <= RATIO_CAP:
        return value
    return -RATIO_CAP if value < 0 else RATIO_CAP  # NaN fails both comparisons: it reads RATIO_CAP


def _power(base: float, exponent: float) -> float:
    """`base ** exponent` for `base >= 0`, `inf` where it overflows (`**` on floats raises instead)."""
    try:
        return base**exponent
    except OverflowError:
        return math.inf


class RuleMonitor:
    """Evaluates (24a)/(24b) at the control steps and (19) at the plant's sub-steps, since the last solve.

    Args:
        constants: The NMPC's `Constants` (`omega`, `alpha_cost`, `lambda_min_Q`, and for the printed
            (19) `L_F`, `L_E`, `mu`, `gamma`).
        disturbance_bound: The disturbance bound the NMPC assumes (the printed (19)'s `gamma`).
        prediction_time: `T_p = N dt` (s).
        x_goal: The goal state (the rules measure states relative to it).
        dt: Control period (s).
        continuous: Whether (19) is monitored at the plant's sub-steps (`time_model="continuous"`) or
            sampled at the control steps.
    """

    def __init__(
        self,
        constants: Any,
        disturbance_bound: float,
        prediction_time: float,
        x_goal: np.ndarray,
        dt: float,
        continuous: bool,
    ) -> None:
        self.constants = constants
        self.disturbance_bound = float(disturbance_bound)
        self.prediction_time = float(prediction_time)
        self.x_goal = x_goal
        self.dt = float(dt)
        self.continuous = bool(continuous)
        # The printed (19)'s disturbance terms depend on the time left alone, which takes the same few
        # values (control steps or sub-steps after a solve) in every episode: computed once each.
        self._printed_terms: dict[float, tuple[float, float]] = {}
        self.bounds: Any = None
        self.restart(None)

    @property
    def x_goal(self) -> np.ndarray:
        """The state the rules measure against (the goal, or the reference's current point)."""
        return self._x_goal

    @x_goal.setter
    def x_goal(self, value: np.ndarray) -> None:
        self._x_goal = value
        self.goal_values = np.asarray(value, dtype=float).tolist()  # for `math.dist` at every step

    def restart(self, bounds: Any) -> None:
        """Forget what was accumulated (a solve, or the start of an episode); `bounds` of the new plan."""
        self.bounds = bounds
        # (19) sampled at the control instants: the bounds' own shortcut where they have one (`PlanBounds`,
        # `GlobalBounds`: `sampled_lhs(m, e)`, equal to `continuous_lhs(m dt, e, xhat)`).
        self._sampled_lhs = getattr(bounds, "sampled_lhs", None)
        self.ratio_a = self.ratio_b = self.ratio_19 = self.ratio_19_printed = 0.0
        self.terms = _NO_TERMS
        self._sum = self._first_term = self._lhs_prev = self._lq = self._t_since_solve = 0.0
        self._last_19 = (0.0, 0.0, 0.0)

    def clear(self) -> None:
        """The rules do not apply to this step (a local-control or fallback input): the ratios are 0."""
        self.ratio_a = self.ratio_b = 0.0
        self.terms = _NO_TERMS

    @property
    def info(self) -> dict[str, float]:
        """The rules' terms of the last step by name (`RULE_INFO_KEYS`; 0 where the rules do not apply)."""
        return dict(zip(RULE_INFO_KEYS, self.terms))

    def monitor_substeps(
        self, rk4: Any, u_plan: np.ndarray, xhat: np.ndarray, m: int, substates: np.ndarray
    ) -> None:
        """Evaluate (19) at every plant sub-step of the control step that applied plan input `m`.

        Args:
            rk4: The plant's nominal RK4 step `rk4(x, u, h)`, so that without disturbance `e(t)` is
                round-off (below 1e-12).
            u_plan: The plan's input of this step.
            xhat: The plan's nominal state at the start of this step.
            m: The plan index of this step's input.
            substates: The measured states at the end of each sub-step, `(substeps, nx)`.
        """
        h = self.dt / len(substates)
        start = m * self.dt
        for i, x in enumerate(substates.tolist()):
            xhat = rk4(xhat, u_plan, h)
            xhat_values = xhat.tolist()
            self._last_19 = self._rule_19(math.dist(x, xhat_values), xhat_values, start + (i + 1) * h)
            lhs, lq, printed = self._last_19
            self.ratio_19 = max(self.ratio_19, ratio(lhs, lq))
            self.ratio_19_printed = max(self.ratio_19_printed, ratio(printed, lq))

    def after_step(self, m: int, x: Sequence[float], xhat: Sequence[float], e: float) -> None:
        """Update the rules after the step that brought the plan's age to `m`.

        Args:
            m: The plan's age after this step (`j = m - 1` in the paper's notation).
            x: The measured state (plain-Python floats are the cheapest: `ndarray.tolist()`).
            xhat: The plan's nominal prediction of `x` (the same).
            e: The prediction error `||x - xhat||`.
        """
        c = self.constants
        term = _power(math.dist(x, self.goal_values), c.omega)
        first = m == 1
        if first:
            self._first_term = term
        self._sum += term
        lhs_a = self.bounds.tail_cost_change(m, e)
        sum_a = c.alpha_cost * self._sum
        # (24b) compares with the same expression one step earlier; it does not apply at j = 0.
        lhs_b = 0.0 if first else lhs_a - self._lhs_prev
        self._lhs_prev = lhs_a
        rhs_b = c.alpha_cost * self._first_term
        self.ratio_a = ratio(lhs_a, sum_a)
        self.ratio_b = 0.0 if first else ratio(lhs_b, rhs_b)
        if self.continuous:
            lhs_19, lq, _ = self._last_19
        else:  # (19) sampled at the control steps
            # the bounds' shortcut at a control instant where they have one (no exponential to grow)
            sampled = self._sampled_lhs
            lhs = None if sampled is None else sampled(m, e)
            lhs_19, lq, printed = self._rule_19(e, xhat, m * self.dt, lhs)
            self.ratio_19 = max(self.ratio_19, ratio(lhs_19, lq))
            self.ratio_19_printed = max(self.ratio_19_printed, ratio(printed, lq))
        self.terms = (lhs_a, sum_a, lhs_b, rhs_b, lhs_19, lq)

    def _rule_19(
        self, e: float, xhat: Sequence[float], elapsed: float, lhs: float | None = None
    ) -> tuple[float, float, float]:
        """Corrected and printed left sides of (19) and `L_Q(t)`, `elapsed` s after the solve.

        Args:
            e: The prediction error `||x(t) - xhat(t)||`.
            xhat: The nominal state `xhat(t)` (plain-Python floats).
            elapsed: Seconds since the solve.
            lhs: The corrected left side if the caller has it (`None`: `bounds.continuous_lhs`).
        """
        remaining = max(self.prediction_time - elapsed, 0.0)  # s = t_i + T_p - t
        if lhs is None:
            lhs = self.bounds.continuous_lhs(elapsed, e, xhat)
        # The printed (19) uses the NMPC's own constants; its terms in `remaining` alone are cached.
        slope, terms = self._printed_terms.get(remaining) or self._printed(remaining)
        printed = slope * e + terms
        # L_Q(t) = lambda_min(Q) * integral of ||xhat - x_g||^2, by the rectangle rule on the sub-steps.
        off_goal = math.dist(xhat, self.goal_values)
        self._lq += self.constants.lambda_min_Q * off_goal * off_goal * (elapsed - self._t_since_solve)
        self._t_since_solve = elapsed
        return float(lhs), self._lq, float(printed)

    def _printed(self, remaining: float) -> tuple[float, float]:
        """The printed (19)'s factor of `e` and its disturbance terms, `remaining` s before `t_i + T_p`."""
        c, gamma = self.constants, self.disturbance_bound
        terms = c.L_F * c.mu(remaining, gamma) + c.L_E * c.gamma(remaining, gamma)
        self._printed_terms[remaining] = (c.L_F * remaining + c.L_E, terms)
        return self._printed_terms[remaining]
