"""How far an error can move the cost of a plan: the bounds behind the triggering rules.

Every Lipschitz step in the proofs of the paper compares two trajectories driven by the *same* planned
inputs: the nominal prediction `xhat` of the last plan, and the candidate that restarts the rest of that
plan from the measured state `x = xhat + delta`. What the rules need is therefore a bound on how much the
*tail cost* of the plan,

    J_m(x) = sum_{l=m}^{N-1} L(x_l, u*_l) + V(x_N),   x_m = x,  x_{l+1} = F(x_l, u*_l),

can change when its initial state moves by `e = ||delta||`. The paper bounds it with constants over all of
`X x U`: `L_Zj e` with `L_Zj = L_V L_fd^(N-m) + L_c (L_fd^(N-m) - 1)/(L_fd - 1)` (`m = j + 1`), which for a
manipulator is 1e26 too large (`L_fd` is set by the torque range, not by the plan). Two kinds of bounds are
provided, behind one interface (`RuleBounds`):

- `GlobalBounds` (rule constants `"box"` and `"terminal"`): the paper's constants, estimated over a region
  by `etmpc_gym.mpc.constants`.
- `PlanBounds` (rule constants `"plan"`; `etmpc_gym.trigger.plan_bounds`), computed at every solve from the
  new plan in one compiled CasADi call (`PlanAnalyzer`). The Jacobians `A_l = dF/dx (xhat_l, u*_l)` give
  the costate of the tail cost by the backward (adjoint) pass `lambda_N = grad V(xhat_N)`,
  `lambda_l = grad L(xhat_l) + A_l' lambda_{l+1}`:
  `lambda_m` is exactly the gradient of `J_m` at `xhat_m`, so `||lambda_m||` is the plan-local Lipschitz
  constant of the tail cost to first order, the tightest one the norm `e` allows. It replaces the whole
  product structure of `L_Zj`: to first order, `L_V L^(N-m)` and `L_c sum L^i` are the norms of the terms
  of `lambda_m` bounded one factor at a time. The second-order remainder is bounded with the Gauss-Newton
  curvature of the tail cost, `W_N = 2 P`, `W_l = 2 Q + A_l' W_{l+1} A_l` (the Hessian of `J_m` under the
  linearised dynamics), so that

      |J_m(xhat_m + delta) - J_m(xhat_m)| <= (||lambda_m|| + (kappa / 2) ||W_m|| e) e,  e = ||delta||.

  **What is estimated.** The first-order term is exact. The second-order term neglects the curvature of
  the dynamics (`sum_l lambda_{l+1}' d2F_l`, small where the costate is small, i.e. near the goal) and the
  change of the Hessian over the tube; `kappa` (the `curvature_factor`, default 2) is the safety factor
  that covers both. A certified bound would replace `kappa lambda_max(W_m)` by an upper bound of the
  Hessian of `J_m` over the ball of radius `e` around the plan, e.g. by interval arithmetic on the second
  derivatives of the RK4 map. The tests check the bound against the simulated cost change for random
  plans and errors.

The same pass gives the time-varying LQR gains of the plan's linearisation (Riccati with terminal weight
`P`), used by the feedback hold: `K_l = -(R + B_l' S_{l+1} B_l)^-1 B_l' S_{l+1} A_l`,
`S_l = Q + A_l' S_{l+1} (A_l + B_l K_l)`, `S_N = P`. Under the feedback hold the candidate from
`xhat_m + delta` applies `u*_l + K_l (x_l - xhat_l)`, so its tail cost changes, to first order, along the
closed-loop Jacobians `A_l + B_l K_l`: the same passes with `lambda_l = grad_x L + K_l' grad_u L +
(A_l + B_l K_l)' lambda_{l+1}` and `W_l = 2 (Q + K_l' R K_l) + (A_l + B_l K_l)' W_{l+1} (A_l + B_l K_l)`
give the bound the rules use with `hold="feedback"` (`analyse(..., feedback=True)`). It neglects the
clipping of the input into U (where the plan's input saturates, the feedback cannot act), which `kappa`
does not cover: with saturated plans it is an estimate, not a bound. Where the open-loop plan is unstable
(an arm held against gravity: UR5's open-loop curvature reaches 9e5), the closed-loop one is orders of
magnitude smaller.

Continuous time (rule (19)): the derivation is the paper's with Gronwall's inequality in place of (12).
Two nominal predictions under the same inputs that start `e` apart stay within `e exp(L_f tau)`, so

    J(t) - J*(t_i) <= [L_F (exp(L_f s) - 1) / L_f + L_E exp(L_f s)] e(t) - L_Q(t),   s = t_i + T_p - t,

and the corrected rule holds while `[L_F (exp(L_f s) - 1)/L_f + L_E exp(L_f s)] e(t) <= sigma L_Q(t)`: it
holds at `e = 0`, right after a solve (the printed (19) has the extra terms `L_F mu(s) + L_E gamma(s)`,
which come from adding the disturbance's growth to two *nominal* trajectories, and fail right after every
solve). With plan constants the bracket is the costate of the next control instant, scaled by `dt` (the
OCP's sum of stage costs is the continuous cost's rectangle rule, `int L dt ~ dt sum L`), with the error
grown to that instant at the plan's local rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

# The rules (etmpc_gym.trigger.env) import PlanAnalyzer from here.
from etmpc_gym.trigger.plan_bounds import PlanAnalyzer

__all__ = [
    "RULE_CONSTANTS",
    "GlobalBounds",
    "PlanAnalyzer",
    "RuleBounds",
]

#: Where the rules' constants come from: `"plan"` (along the current plan, recomputed at every solve),
#: `"box"` (over X x U), `"terminal"` (over the terminal region `Phi x h(Phi)`).
RULE_CONSTANTS = ("plan", "box", "terminal")


class RuleBounds(Protocol):
    """What the triggering rules ask: bounds on the change of the tail cost for an error `e`."""

    name: str

    def tail_cost_change(self, m: int, e: float) -> float:
        """Upper bound on `|J_m(xhat_m + delta) - J_m(xhat_m)|` for `||delta|| = e` (discrete rules)."""
        ...

    def continuous_lhs(self, t: float, e: float, xhat: np.ndarray) -> float:
        """Left side of the corrected (19) at `t` seconds after the solve, error `e`, prediction `xhat`."""
        ...

    # Optional: `sampled_lhs(m, e)`, equal to `continuous_lhs(m dt, e, xhat)` at the control instant `m dt`
    # without `xhat`; the rules use it for (19) sampled at the control steps when the bounds have it.


@dataclass(frozen=True, eq=False)
class GlobalBounds:
    """The paper's constants over a region: `L_Zj e` and the corrected (19) with global `L_f`, `L_F`, `L_E`.

    Attributes:
        constants: The estimated constants (`etmpc_gym.mpc.constants.Constants`).
        horizon: `N`.
        dt: Control period (s).
        name: `"box"` or `"terminal"`.
    """

    constants: object
    horizon: int
    dt: float
    name: str

    def __post_init__(self) -> None:
        c, n = self.constants, self.horizon
        # Plain-Python floats: the rules read them at every step.
        object.__setattr__(self, "_L_Z", [float(c.L_Z(j, n)) for j in range(n)])
        object.__setattr__(self, "_sampled_factors", {})  # `sampled_lhs`' factor of `e`, by `m`

    def L_Z(self, m: int) -> float:
        """`L_Zj` at plan index `m = j + 1` (`1 <= m <= N`)."""
        return self._L_Z[m - 1]

    def tail_cost_change(self, m: int, e: float) -> float:
        """`L_Zj e` with `j = m - 1`."""
        return self._L_Z[m - 1] * e

    def continuous_lhs(self, t: float, e: float, xhat: np.ndarray) -> float:
        """`[L_F (exp(L_f s) - 1)/L_f + L_E exp(L_f s)] e`, `s = T_p - t` (Gronwall; see the module)."""
        return self._factor(t) * e if e > 0 else 0.0

    def sampled_lhs(self, m: int, e: float) -> float:
        """`continuous_lhs(m dt, e, xhat)`: the corrected (19) at the control instant `m dt`, cached."""
        factor = self._sampled_factors.get(m)
        if factor is None:
            factor = self._sampled_factors[m] = self._factor(m * self.dt)
        return factor * e if e > 0 else 0.0

    def _factor(self, t: float) -> float:
        """The factor of `e` in `continuous_lhs` at `t` (inf where `exp(L_f s)` overflows)."""
        c = self.constants
        s = max(self.horizon * self.dt - t, 0.0)
        L_E = c.L_E if math.isfinite(c.L_E) else c.L_V
        try:
            growth = math.exp(c.L_f * s)
        except OverflowError:
            return math.inf
        return c.L_F * math.expm1(c.L_f * s) / c.L_f + L_E * growth
