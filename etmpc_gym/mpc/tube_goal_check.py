"""Whether a goal switch keeps the feedback tube's guarantee: the new goal's terminal set, checked.

Under the feedback tube the nominal terminal set `Phi = {(x - x_g)' P (x - x_g) <= alpha}` of the design's
own goal lies in the tube's tightened region, `X_R` shrunk by `r_N sqrt((P_a^-1)_ii)` per coordinate,
with the terminal controller `h(x) = u_g + K (x - x_g)` inside `U_R` shrunk by the tube's input radius
(with a gravity-relative band, inside half the band about `u_g` first), and the room from `X_f = {V <=
alpha_v}` to the edge of `Phi` covers the disturbance (`design_feedback.terminal_gap`). `set_goal`
designs a new goal's ingredients in milliseconds (`goal_design.GoalTerminalDesign`) against the robot's
boxes with a scalar tightening, not against these sets, so `check_goal_terminal` checks them exactly at
the new goal, with the closed forms the design itself uses (`levels.linear_level` in the boxes of
`design_feedback.terminal_region`, `design_feedback.terminal_robust_bound`):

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
    problem: Any,
    anc: Any,
    band: np.ndarray | None,
    state_radius: np.ndarray,
    input_radius: np.ndarray,
    gamma: float,
    horizon: int,
) -> GoalCheck:
    """Check a goal's terminal ingredients against the tube's sets (module docstring).

    The box condition is the design's own: `levels.linear_level` in the boxes of
    `design_feedback.terminal_region` at this goal, shrunk by the tube's radii (`levels.tightened_boxes`),
    as `discrete_terminal` designs the terminal set at the design's goal.

    Args:
        terminal: The goal's `TerminalIngredients` (`x_goal`, `u_goal`, `P`, `K`, `alpha`, `alpha_v`).
        problem: The NMPC's OCP (its weights and boxes; its goal is replaced by the terminal's).
        anc: The tube's `AncillaryFeedback` (`X_R`, `U_R`, `P`, `rho`, `disturbance_gain`).
        band: The half widths of the design's gravity-relative input band, or `None`.
        state_radius: The tube's shrink of `X_R` at the terminal step, per state `(nx,)`.
        input_radius: The tube's shrink of `U_R` at the terminal step, per input `(nu,)`.
        gamma: The disturbance bound the NMPC assumes.
        horizon: `N`.
    """
    from etmpc_gym.mpc.design_feedback import terminal_region, terminal_robust_bound
    from etmpc_gym.mpc.levels import linear_level, tightened_boxes

    goal = (np.asarray(terminal.x_goal, dtype=float), np.asarray(terminal.u_goal, dtype=float))
    try:
        region = terminal_region(problem, anc, band, goal)
        boxes = tightened_boxes(region, state_radius, input_radius)
    except ValueError:  # the goal itself is not strictly inside the (tightened) region
        box_room = 0.0
    else:
        level = linear_level(boxes, np.asarray(terminal.P, dtype=float), np.asarray(terminal.K, dtype=float))
        box_room = level / terminal.alpha if terminal.alpha > 0 else math.inf
    bound = terminal_robust_bound(anc, terminal, horizon)
    return GoalCheck(box_room=float(box_room), terminal_bound=float(bound), gamma=float(gamma))
