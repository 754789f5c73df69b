"""Where `etmpc falsify`'s episodes start: the robot's start state, or a start inside the OCP's feasible set.

The robust NMPC's guarantee is for states of the OCP's feasible set (a first plan exists); an episode
that starts outside it is no counterexample, only a `start_failed`. On an arm whose start state is
outside (Panda with the feedback tube: the region's velocity box and the small terminal set leave no
first plan within `N` steps), a campaign from the robot's start cannot run, and one from the goal is
too easy. `--start feasible` starts the episodes at the point of the segment from the goal to the
robot's start that lies as far from the goal as the first solve still succeeds:

    x(t) = x_goal + t (x_start - x_goal),   t* = the largest t in [0, 1] found feasible by bisection,

with the NMPC's first solve of an episode (`mpc.reset()` then `mpc.solve(x)`) as the test, `t = 0` the
goal (which must be feasible) and `t = 1` the robot's start (tried first: where it is feasible, `t* = 1`).
The bisection is deterministic (the solver is), a few solves of the NMPC of the run's first cell. The
episodes then start at `x(t*)` plus the run's reset noise; noisy starts can still be infeasible, and are
counted as `start_failed`, never as violations.

- `START_KINDS`: the choices of `--start`.
- `bisect_feasible`: the bisection, for any feasibility test (no NMPC needed).
- `feasible_start`: the start of one robot and design (`{"kind", "state", "fraction", "distance"}`).
- `robot_start`: the same record for the robot's own start state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["BISECTION_STEPS", "START_KINDS", "bisect_feasible", "feasible_start", "robot_start"]

#: `--start`'s choices: the robot's start state (`robot`, the default), or the feasible point of the
#: segment from the goal to it (`feasible`).
START_KINDS = ("robot", "feasible")
#: Bisection steps of `feasible_start`: the fraction is found to `2**-BISECTION_STEPS` of the segment.
BISECTION_STEPS = 7


def bisect_feasible(
    feasible: Callable[[float], bool], *, steps: int = BISECTION_STEPS
) -> tuple[float, list[tuple[float, bool]]]:
    """The largest fraction `t` in `[0, 1]` with `feasible(t)`, by bisection from `feasible(0)`.

    `t = 1` is tried first (a feasible end is the answer), then `steps` halvings of `[lo, hi]` with
    `feasible(lo)` and not `feasible(hi)`. Where feasibility is not monotone along the segment, the
    result is a feasible fraction with an infeasible one within `2**-steps` above it.

    Args:
        feasible: The test of a fraction.
        steps: Halvings of the interval, `>= 0`.

    Returns:
        The fraction (always one found feasible) and every `(fraction, feasible)` tried, in order.

    Raises:
        ValueError: If `steps` is negative or `t = 0` is not feasible (no point is known to be).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
    tried: list[tuple[float, bool]] = []

    def test(t: float) -> bool:
        ok = bool(feasible(t))
        tried.append((t, ok))
        return ok

    if test(1.0):
        return 1.0, tried
    if not test(0.0):
        raise ValueError("the segment's start (fraction 0, the goal) is not feasible: no start can be found")
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = (lo + hi) / 2
        if test(mid):
            lo = mid
        else:
            hi = mid
    return lo, tried


def _record(kind: str, state: np.ndarray, goal: np.ndarray, fraction: float) -> dict[str, Any]:
    return {
        "kind": kind,
        "state": [float(v) for v in state],
        "fraction": float(fraction),
        "distance": float(np.linalg.norm(state - goal)),
    }


def robot_start(robot: str) -> dict[str, Any]:
    """The robot's own start state as a start record (`fraction` 1, `distance` from the goal)."""
    from etmpc_gym.robots import load_robot

    r = load_robot(robot)
    start, goal = np.asarray(r.x_start, dtype=float), np.asarray(r.x_goal, dtype=float)
    return _record("robot", start, goal, 1.0)


def feasible_start(cell: dict[str, Any], *, steps: int = BISECTION_STEPS) -> dict[str, Any]:
    """The feasible start of a falsify cell's robot and NMPC (module docstring).

    Args:
        cell: `robot`, `bound`, `horizon`, `tightening`, `input_fraction` and optionally `design_bound`
            (as in a cell of `benchmarks.falsify_cells.episodes`): they define the NMPC.
        steps: Bisection steps.

    Returns:
        `kind` (`"feasible"`), `state` (the start, a list), `fraction` (`t*`), `distance`
        (`||x(t*) - x_goal||`), `tried` (`[t, feasible]` of every solve) and `seconds`.

    Raises:
        ValueError: If even the goal has no feasible first plan.
    """
    from benchmarks.falsify_cells import _make_env

    began = time.perf_counter()
    # the NMPC depends on the robot, the bounds, the horizon and the tightening, not on the disturbance
    env = _make_env({"kind": "uniform", "steps": 1} | cell | {"reset_noise": 0.0}, {})
    try:
        mpc = env.unwrapped.mpc
        robot = env.unwrapped.torque_env.robot
        goal = np.asarray(mpc.problem.x_goal, dtype=float)
        start = np.asarray(robot.x_start, dtype=float)

        def feasible(t: float) -> bool:
            mpc.reset()  # as at an episode's start: the solver's own first guess
            return bool(mpc.solve(goal + t * (start - goal)).success)

        try:
            fraction, tried = bisect_feasible(feasible, steps=steps)
        except ValueError as error:
            raise ValueError(f"--start feasible on {cell['robot']}: {error}") from None
    finally:
        env.close()
    record = _record("feasible", goal + fraction * (start - goal), goal, fraction)
    record["tried"] = [[t, ok] for t, ok in tried]
    record["seconds"] = time.perf_counter() - began
    return record
