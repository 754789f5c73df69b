"""The fit bound of a tube design: the largest disturbance whose limit tube fits the goal's margins.

The tube's radius for every horizon is `c_w / (1 - rho)` in the `P`-norm; it shrinks state coordinate `i`
by that times `state_spread_i` and the inputs by that times `input_spread`. The fit bound is the largest
disturbance for which every shrink stays within `max_tightening` of the goal's (or goal set's) margin to
`X_R` and `U_R` (and to the gravity-relative band, where the design has one). `etmpc_gym.mpc.tube` ranks
its designs by it.
"""

from __future__ import annotations

import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback
from etmpc_gym.mpc.tube_search import TubeRegionData

__all__ = ["data_fit", "design_margins", "fit_bound", "fit_terms", "input_band", "margin_fit", "margin_terms"]


def fit_bound(anc: AncillaryFeedback, x_goal: np.ndarray, u_goal: np.ndarray, max_tightening: float) -> float:
    """The largest disturbance whose limit tube keeps the goal within `max_tightening` of its margins.

    The margins are the goal's to `X_R` and to `U_R`; the tube's radius for every horizon is
    `c_w / (1 - rho)`, its shrink of coordinate `i` that times `state_spread_i` (inputs: `input_spread`).
    The bound is the smallest of `fit_terms`.
    """
    state_margin = np.minimum(x_goal - anc.x_lo, anc.x_hi - x_goal)
    return margin_fit(anc, state_margin, np.minimum(u_goal - anc.u_lo, anc.u_hi - u_goal), max_tightening)


def margin_fit(
    anc: AncillaryFeedback, state_margin: np.ndarray, input_margin: np.ndarray, max_tightening: float
) -> float:
    """`fit_bound` for given margins to `X_R` and `U_R` (`TubeRegionData.goal_margins`: a goal set's)."""
    state, inputs = margin_terms(anc, state_margin, input_margin, max_tightening)
    if np.any(state <= 0) or np.any(inputs <= 0):
        return 0.0
    return float(min(np.min(state), np.min(inputs)))


def fit_terms(
    anc: AncillaryFeedback, x_goal: np.ndarray, u_goal: np.ndarray, max_tightening: float
) -> tuple[np.ndarray, np.ndarray]:
    """The disturbance each state coordinate's and each joint's input margin alone admits (`fit_bound`).

    Returns:
        `(nx,)` and `(nu,)`: the margin's `max_tightening` share over the limit tube's shrink of the
        coordinate per unit disturbance (0 where the goal has no margin).
    """
    state_margin = np.minimum(x_goal - anc.x_lo, anc.x_hi - x_goal)
    input_margin = np.minimum(u_goal - anc.u_lo, anc.u_hi - u_goal)
    return margin_terms(anc, state_margin, input_margin, max_tightening)


def margin_terms(
    anc: AncillaryFeedback, state_margin: np.ndarray, input_margin: np.ndarray, max_tightening: float
) -> tuple[np.ndarray, np.ndarray]:
    """`fit_terms` for given margins to `X_R` and `U_R` (a goal set's: `TubeRegionData.goal_margins`)."""
    state_cap = max_tightening * state_margin
    input_cap = max_tightening * input_margin
    unit = anc.radius_limit(1.0)
    state = np.where(state_cap > 0, state_cap / (unit * anc.state_spread), 0.0)
    inputs = np.where(input_cap > 0, input_cap / np.maximum(unit * anc.input_spread, 1e-300), 0.0)
    return state, inputs


def data_fit(anc: AncillaryFeedback, data: TubeRegionData, max_tightening: float) -> float:
    """`fit_bound` at the margins of `data`'s goal (or goal set) to the design's regions."""
    return margin_fit(anc, *design_margins(anc, data), max_tightening)


def input_band(anc: AncillaryFeedback) -> np.ndarray | None:
    """The half widths `h` of the design's gravity-relative input band (`tube_band`), or `None`."""
    band = (anc.choice or {}).get("input_band")
    return None if band is None else np.asarray(band, dtype=float)


def design_margins(anc: AncillaryFeedback, data: TubeRegionData) -> tuple[np.ndarray, np.ndarray]:
    """The goal's margins to `X_R` and to the inputs' region: `U_R`, and with a band also `h`.

    The goal's input is its gravity torque, so its margin to the band `|v - g(q)| <= h` is `h`.
    """
    state, inputs = data.goal_margins(anc.x_lo, anc.x_hi, anc.u_lo, anc.u_hi)
    band = input_band(anc)
    return state, inputs if band is None else np.minimum(inputs, band)
