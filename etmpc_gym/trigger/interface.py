"""What a trigger environment takes and gives: the action, the observation's layout, the step's `info`.

`TriggerEnv` (`etmpc_gym.trigger.env`, whose class docstring is the spec) decides and simulates; this
module holds the parts of its interface that do not depend on the plan being followed: the decoding of
the action (`0` hold, `1` recompute), the layout of the observation (`OBS_NAMES`, `observation_layout`)
and the keys a step adds to the torque environment's `info` (`STEP_INFO_KEYS`).

Everything here runs at every step, so the usual case is cheap: a Python or numpy integer action is
decoded without numpy's conversions, and the observation is built from plain-Python floats in one array
call (`observation`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from etmpc_gym.trigger.rules import RULE_INFO_KEYS

__all__ = [
    "HOLD",
    "OBS_NAMES",
    "RECOMPUTE",
    "STEP_INFO_KEYS",
    "decode_action",
    "observation",
    "observation_layout",
]

HOLD = 0
RECOMPUTE = 1

#: The observation's scalars after `x` and `xhat`, in order (`TriggerEnv.obs_slices` names them).
OBS_NAMES = (
    "e",
    "plan_age",
    "distance",
    "ratio_24a",
    "ratio_24b",
    "ratio_19",
    "ratio_19_printed",
    "in_terminal_set",
    "candidate_feasible",
    "cost_candidate",
    "cost_plan",
    "cost_since_solve",
)

#: The keys a step adds to the torque environment's `info`, in the order they are added.
STEP_INFO_KEYS = (
    "solved",
    "forced",
    "solve_failed",
    "recovered",
    "solve_fallback",
    "solve_time",
    "check_time",
    "solver_status",
    "n_solves",
    "plan_age",
    "max_hold",
    "prediction_error",
    "reward_cost",
    "reward_solve",
    "applied_input",
    "hold_source",
    "rule_constants",
    "hold_mode",
    "dual_mode_invariant",
    *RULE_INFO_KEYS,
)

_INTEGERS = (int, np.int64)  # a Python int, or what `Discrete(2).sample()` gives


def observation_layout(nx: int) -> tuple[spaces.Box, dict[str, Any]]:
    """The observation space of a robot with `nx` states and its names (`obs_slices`).

    Returns:
        `Box(-inf, inf, (2 nx + len(OBS_NAMES),))` and `{"x": slice, "xhat": slice, name: index, ...}`.
    """
    space = spaces.Box(-np.inf, np.inf, (2 * nx + len(OBS_NAMES),), np.float64)
    slices: dict[str, Any] = {"x": slice(0, nx), "xhat": slice(nx, 2 * nx)}
    slices.update({name: 2 * nx + i for i, name in enumerate(OBS_NAMES)})
    return space, slices


def observation(x: list[float], xhat: list[float], *scalars: float) -> np.ndarray:
    """The observation `[x, xhat, scalars]` (`scalars` in `OBS_NAMES` order) as a new float array.

    One call on plain-Python floats: cheaper than writing three slices of a buffer and copying it, and
    `fromiter` with the size known is cheaper than `np.array` of a list (measured).
    """
    return np.fromiter((*x, *xhat, *scalars), np.float64, len(x) + len(xhat) + len(scalars))


def decode_action(action: Any) -> bool:
    """Whether `action` asks for a solve: `True` for `1` (recompute), `False` for `0` (hold).

    Accepts a Python or numpy integer, bool or float equal to 0 or 1, also as a one-element array.

    Raises:
        ValueError: Anything else (another value, a string, `None`, several elements, NaN).
    """
    if type(action) in _INTEGERS and action in (HOLD, RECOMPUTE):  # the usual case, fast
        return bool(action == RECOMPUTE)
    value = np.asarray(action) if action is not None and not isinstance(action, str | bytes) else None
    if value is None or value.dtype.kind not in "biuf":
        raise ValueError(f"action must be 0 (hold) or 1 (recompute), got {action!r}")
    if value.size != 1 or not np.isfinite(value).all() or float(value.ravel()[0]) not in (0.0, 1.0):
        raise ValueError(f"action must be 0 (hold) or 1 (recompute), got {action!r}")
    return bool(value.ravel()[0] == RECOMPUTE)
