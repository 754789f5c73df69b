"""Whether a goal switch keeps the feedback tube's guarantee: the new goal's terminal set, checked.

Under the feedback tube the nominal terminal set `Phi = {(x - x_g)' P (x - x_g) <= alpha}` of the design's
own goal lies in the tube's tightened region, `X_R` shrunk by `r_{N-1} sqrt((P_a^-1)_ii)` per coordinate,
with the terminal controller `h(x) = u_g + K (x - x_g)` inside `U_R` shrunk by the tube's input radius
(with a gravity-relative band, inside half the band about `u_g` first), and the room from `X_f = {V <=
alpha_v}` to the edge of `Phi` covers the disturbance (`design_feedback.terminal_gap`). `set_goal`
designs a new goal's ingredients in milliseconds (`goal_design.GoalTerminalDesign`) against the robot's
boxes with a scalar tightening, not against these sets, so `check_goal_terminal` checks them exactly at
the new goal (closed forms: the ellipsoid's extent along each coordinate and each input):

- `box_room`: the largest `alpha` the tightened region admits at this goal, over the ingredients' `alpha`
  (`>= 1`: `Phi` and `h(Phi)` inside);
- `terminal_bound`: `terminal_gap / (disturbance_gain rho^(N-1))`, the disturbance bound the terminal
  set's room covers (`>= gamma`: covered).

`covered` is both. `RobustNMPC.set_goal` shrinks a new goal's levels `alpha` and `alpha_v` by `box_room`
where it is below 1 (a sublevel set of `Phi` is invariant under `h` too: the decrease was checked on
shells inside it, and `alpha_v <= (1 - c) alpha` scales with it), which makes the box condition hold;
a goal that still fails (outside the tightened region, or too little room) is reported (a
`GuaranteeWarning` and `RobustNMPC.goal_covered`), and the OCP still solves there.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

__all__ = ["GoalCheck", "check_goal_terminal"]


@dataclasses.dataclass(frozen=True)
class GoalCheck:
    """The tube's terminal conditions at one goal (`check_goal_terminal`).

    Attributes:
        box_room: The tightened region's largest admissible level over `alpha` (`>= 1`: inside; 0 when
            the goal itself is not strictly inside the tightened region).
        terminal_bound: The disturbance bound the terminal set's room covers.
        gamma: The disturbance bound the NMPC assumes.
    """

    box_room: float
    terminal_bound: float
    gamma: float

    @property
    def covered(self) -> bool:
        """Whether both terminal conditions of the tube's guarantee hold at the goal."""
        return self.box_room >= 1.0 - 1e-9 and self.terminal_bound >= self.gamma

    def reason(self) -> str:
        """What fails, in words (empty when covered)."""
        parts = []
        if self.box_room < 1.0 - 1e-9:
            parts.append(
                "its terminal set leaves the tube's tightened region X_R x U_R"
                + (
                    f" (it fits at {self.box_room:.3g} of its level)"
                    if self.box_room > 0
                    else " (the goal does)"
                )
            )
        if self.terminal_bound < self.gamma:
            parts.append(
                f"its terminal set's room covers a disturbance of {self.terminal_bound:.3g}, below "
                f"{self.gamma:g}"
            )
        return "; ".join(parts)


def check_goal_terminal(
    terminal: Any,
    anc: Any,
    state_radius: np.ndarray,
    input_radius: np.ndarray,
    gamma: float,
    horizon: int,
    band: Any = None,
) -> GoalCheck:
    """Check a goal's terminal ingredients against the tube's sets (module docstring).

    Args:
        terminal: The goal's `TerminalIngredients` (`x_goal`, `u_goal`, `P`, `K`, `alpha`, `alpha_v`;
            with a band, `input_band.half_width`).
        anc: The tube's `AncillaryFeedback` (`x_lo/x_hi`, `u_lo/u_hi`, `P`, `rho`, `disturbance_gain`).
        state_radius: The tube's shrink of `X_R` at step `N - 1`, per state `(nx,)`.
        input_radius: The tube's shrink of `U_R` at step `N - 1`, per input `(nu,)`.
        gamma: The disturbance bound the NMPC assumes.
        horizon: `N`.
        band: The design's `InputBand` (default: the ingredients' own `input_band`, if any).
    """
    from etmpc_gym.mpc.design_feedback import terminal_gap

    x_g, u_g = np.asarray(terminal.x_goal, dtype=float), np.asarray(terminal.u_goal, dtype=float)
    x_lo, x_hi = anc.x_lo + state_radius, anc.x_hi - state_radius
    u_lo, u_hi = np.asarray(anc.u_lo, dtype=float), np.asarray(anc.u_hi, dtype=float)
    band = getattr(terminal, "input_band", None) if band is None else band
    if band is not None:  # the terminal controller keeps half the band about the goal's input
        half = np.asarray(band.half_width, dtype=float) / 2
        u_lo, u_hi = np.maximum(u_lo, u_g - half), np.minimum(u_hi, u_g + half)
    u_lo, u_hi = u_lo + input_radius, u_hi - input_radius  # as the design's terminal set is tightened
    room_x = np.minimum(x_hi - x_g, x_g - x_lo)
    room_u = np.minimum(u_hi - u_g, u_g - u_lo)
    if np.any(room_x <= 0) or np.any(room_u <= 0):
        box_room = 0.0
    else:
        P_inv = np.linalg.inv(terminal.P)
        spread_x = np.sqrt(np.diag(P_inv))
        K = np.asarray(terminal.K, dtype=float)
        spread_u = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", K, P_inv, K), 0.0))
        levels = [float(np.min((room_x / spread_x) ** 2))]
        if np.any(spread_u > 0):
            levels.append(float(np.min((room_u[spread_u > 0] / spread_u[spread_u > 0]) ** 2)))
        box_room = min(levels) / terminal.alpha if terminal.alpha > 0 else math.inf
    gap = terminal_gap(anc, terminal)
    bound = gap / (anc.disturbance_gain * anc.rho ** (horizon - 1))
    return GoalCheck(box_room=float(box_room), terminal_bound=float(bound), gamma=float(gamma))
