"""The triggering rules of a batch's hold steps on arrays: `RuleMonitor.after_step`'s formulas.

`RuleArrays._rules` updates the rules (24a)/(24b) and the sampled (19) of the holding environments with
the plan's bounds, and `_ratio` is `etmpc_gym.trigger.rules.ratio` on arrays. `RuleArrays` is a base of
`etmpc_gym.vector.hold_arrays.HoldArrays`, whose arrays it reads and writes.
"""

from __future__ import annotations

import numpy as np

from etmpc_gym.trigger.rules import RATIO_CAP

__all__ = ["RuleArrays"]


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """`etmpc_gym.trigger.rules.ratio` on arrays: saturated at `+-RATIO_CAP`, `0/0 = 0`, NaN `RATIO_CAP`."""
    if (denominator > 0).all():  # the usual case: a plain quotient, saturated (NaN: an undefined term)
        with np.errstate(invalid="ignore", over="ignore"):
            value = numerator / denominator
        return np.clip(np.nan_to_num(value, copy=False, nan=RATIO_CAP), -RATIO_CAP, RATIO_CAP, out=value)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        positive = denominator > 0
        value = np.where(
            positive, numerator / np.where(positive, denominator, 1.0), np.copysign(np.inf, numerator)
        )
        value = np.where(~positive & (numerator == 0), 0.0, value)
        return np.where(np.isnan(value), RATIO_CAP, np.clip(value, -RATIO_CAP, RATIO_CAP))


class RuleArrays:
    """The rules' update of `HoldArrays` (a base class: the arrays are those `HoldArrays` sets up).

    It reads the rules' constants `omega`, `alpha_cost`, `dt` and writes the per-environment sums and
    ratios `sum`, `first_term`, `lhs_prev`, `lq`, `t_since`, `ratios` and `terms`.
    """

    def _rules(
        self,
        rows: np.ndarray,
        r: np.ndarray | slice,
        every: bool,
        m: np.ndarray,
        e: np.ndarray,
        distance: np.ndarray,
        plan: np.ndarray,
        ages: np.ndarray,
    ) -> np.ndarray:
        """`RuleMonitor.after_step` of the holding `rows` (`r`: them as an index): their new ratios."""
        # (24a)/(24b)
        term = np.power(distance, self.omega)
        first = m == 1
        any_first = first.any()
        if any_first:
            self.first_term[rows[first] if not every else first] = term[first]
        total = self.sum[r] + term
        self.sum[r] = total
        k = len(rows)
        terms = np.empty((k, 6))  # lhs_a, sum_a, lhs_b, rhs_b, lhs_19, lq
        lhs_a = terms[:, 0]
        np.multiply(plan[:, 0] + plan[:, 1] * e, e, out=lhs_a)
        np.multiply(self.alpha_cost, total, out=terms[:, 1])
        lhs_b = terms[:, 2]
        np.subtract(lhs_a, self.lhs_prev[r], out=lhs_b)
        self.lhs_prev[r] = lhs_a
        np.multiply(self.alpha_cost, self.first_term[r], out=terms[:, 3])
        # (19) sampled at the control steps, with the plan's shortcut
        lhs_19 = terms[:, 4]
        lhs_19[:] = np.where(e <= 0, 0.0, self.dt * lhs_a)
        elapsed = ages[:, 2]
        lq = terms[:, 5]
        np.add(self.lq[r], plan[:, 2] * (elapsed - self.t_since[r]), out=lq)
        self.lq[r], self.t_since[r] = lq, elapsed
        numerators = np.empty((k, 4))
        numerators[:, :3] = terms[:, (0, 2, 4)]
        np.add(ages[:, 0] * e, ages[:, 1], out=numerators[:, 3])  # the printed (19)
        denominators = terms[:, (1, 3, 5, 5)]
        ratios = _ratio(numerators, denominators)
        if any_first:  # (24b) does not apply at j = 0
            lhs_b[first] = 0.0
            ratios[first, 1] = 0.0
        old = self.ratios[r]
        np.maximum(old[:, 2:], ratios[:, 2:], out=ratios[:, 2:])
        self.ratios[r] = ratios
        self.terms[r] = terms
        return ratios
