"""The optimal control problem the robust design works on, validated once: `OCPProblem`.

One frozen object carries what the terminal ingredients (`etmpc_gym.mpc.terminal`,
`etmpc_gym.mpc.goal_design`) and the constants (`etmpc_gym.mpc.constants`) are computed from: the
continuous dynamics `f`, the discrete prediction map `F`, the weights `Q`, `R`, the goal `(x_g, u_g)`, the
boxes `X`, `U` and the control period `dt`. Its checks run once, in `__post_init__`, and every message
names the field that failed; a variant (e.g. another input box) is `dataclasses.replace(problem, ...)`,
which checks again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym._validation import finite_vector, positive_seconds, spd_matrix

__all__ = ["OCPProblem"]


@dataclass(frozen=True, eq=False)
class OCPProblem:
    """Dynamics, weights, goal and boxes of the OCP (validated; the arrays are read-only copies).

    Attributes:
        f: Continuous dynamics, a `casadi.Function` `f(x, u) -> xdot`.
        F: Discrete prediction map, a `casadi.Function` `F(x, u) -> x_next` (e.g. `rk4_step(f, dt)`).
        Q: State weight `(nx, nx)` (or its diagonal), SPD.
        R: Input weight `(nu, nu)` (or its diagonal), SPD.
        x_goal: Goal state `(nx,)`, strictly inside `X`; `F(x_g, u_g) = x_g` is expected (not checked).
        u_goal: Goal input `(nu,)`, strictly inside `U`.
        x_min: Lower corner of the state box `X`.
        x_max: Upper corner of `X`.
        u_min: Lower corner of the input box `U`.
        u_max: Upper corner of `U`.
        dt: Control period in seconds (> 0): the step of `F`, and the closed-loop flow time of the
            continuous terminal set.
    """

    f: ca.Function
    F: ca.Function
    Q: np.ndarray
    R: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    dt: float

    def __post_init__(self) -> None:
        nx, nu = _dims(self.F, "F")
        if _dims(self.f, "f") != (nx, nu):
            raise ValueError(
                f"f and F must take the same (x, u) sizes, got f {self.f.size_in(0)}, {self.f.size_in(1)} "
                f"and F {self.F.size_in(0)}, {self.F.size_in(1)}"
            )
        values: dict[str, Any] = {
            "Q": spd_matrix(self.Q, "Q", nx),
            "R": spd_matrix(self.R, "R", nu),
            "x_goal": finite_vector(self.x_goal, nx, "x_goal"),
            "u_goal": finite_vector(self.u_goal, nu, "u_goal"),
            "x_min": finite_vector(self.x_min, nx, "x_min"),
            "x_max": finite_vector(self.x_max, nx, "x_max"),
            "u_min": finite_vector(self.u_min, nu, "u_min"),
            "u_max": finite_vector(self.u_max, nu, "u_max"),
        }
        for lower, upper in (("x_min", "x_max"), ("u_min", "u_max")):
            if np.any(values[lower] >= values[upper]):
                raise ValueError(f"the boxes need {lower} < {upper} componentwise")
        for goal, lower, upper in (("x_goal", "x_min", "x_max"), ("u_goal", "u_min", "u_max")):
            if not np.all((values[lower] < values[goal]) & (values[goal] < values[upper])):
                raise ValueError(
                    f"{goal} must lie strictly inside [{lower}, {upper}] = [{values[lower]}, "
                    f"{values[upper]}], got {values[goal]}"
                )
        for name, value in values.items():
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "dt", positive_seconds(self.dt, "dt"))

    @classmethod
    def for_robot(cls, robot: Any, cost: Any, f: ca.Function, F: ca.Function, dt: float) -> OCPProblem:
        """The OCP of `robot` under `cost` (a `QuadraticCost`): its weights and goal, the robot's boxes."""
        return cls(
            f,
            F,
            cost.Q,
            cost.R,
            cost.x_goal,
            cost.u_goal,
            robot.x_min,
            robot.x_max,
            robot.u_min,
            robot.u_max,
            dt,
        )

    @property
    def nx(self) -> int:
        """State dimension."""
        return int(self.x_goal.size)

    @property
    def nu(self) -> int:
        """Input dimension."""
        return int(self.u_goal.size)


def _dims(fun: Any, name: str) -> tuple[int, int]:
    """`(nx, nu)` of a CasADi function `(x, u) -> vector of the size of x`."""
    if not isinstance(fun, ca.Function) or fun.n_in() != 2 or fun.n_out() < 1:
        raise ValueError(f"{name} must be a casadi.Function (x, u) -> x_next/xdot, got {type(fun).__name__}")
    nx, nu = fun.numel_in(0), fun.numel_in(1)
    if fun.numel_out(0) != nx:
        raise ValueError(
            f"{name} must map (x, u) to a vector of the size of x ({nx}), not {fun.numel_out(0)}"
        )
    return nx, nu
