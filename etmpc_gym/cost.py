"""The quadratic stage cost shared by the environments (as reward) and the NMPC (as objective).

`L(x, u) = (x - x_g)' Q (x - x_g) + (u - u_g)' R (u - u_g)`, with `x_g` the goal state and `u_g` the torque
that holds the goal still (gravity compensation), so that `L(x_g, u_g) = 0` as the paper assumes of
`L(0, 0)`.

Default weights (`default_weights`): `Q = diag(1 per joint position, 0.1 per joint velocity)` and
`R = diag(0.1 / tau_max_i^2)`, i.e. a joint at full torque costs as much as 0.1 rad of error held for the
same time, whatever the robot's torque scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from etmpc_gym._validation import spd_matrix
from etmpc_gym.robots import Robot

__all__ = ["QuadraticCost", "default_weights"]

POSITION_WEIGHT = 1.0
VELOCITY_WEIGHT = 0.1
TORQUE_WEIGHT = 0.1


def default_weights(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Return the default `(Q, R)` for `robot` (see the module docstring)."""
    q = np.diag(np.concatenate([np.full(robot.nv, POSITION_WEIGHT), np.full(robot.nv, VELOCITY_WEIGHT)]))
    r = np.diag(TORQUE_WEIGHT / np.asarray(robot.tau_max) ** 2)
    return q, r


@dataclass(frozen=True, eq=False)
class QuadraticCost:
    """Quadratic stage cost on the error to the goal.

    Attributes:
        Q: State weight, symmetric positive definite `(nx, nx)`.
        R: Input weight, symmetric positive definite `(nu, nu)`.
        x_goal: Goal state `(nx,)`.
        u_goal: Input reference `(nu,)` (the goal's gravity torque).
    """

    Q: np.ndarray
    R: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray

    @classmethod
    def for_robot(
        cls, robot: Robot, Q: np.ndarray | list | None = None, R: np.ndarray | list | None = None
    ) -> QuadraticCost:
        """Cost for `robot`'s goal with the given or the default weights (validated).

        Raises:
            ValueError: If a weight has the wrong shape or is not symmetric positive definite.
        """
        q_default, r_default = default_weights(robot)
        return cls(
            Q=spd_matrix(q_default if Q is None else Q, "Q", robot.nx),
            R=spd_matrix(r_default if R is None else R, "R", robot.nu),
            x_goal=np.array(robot.x_goal, dtype=float),
            u_goal=robot.u_goal,
        )

    def __post_init__(self) -> None:
        # Diagonal weights (the default) take a shorter path on every step.
        diagonal = np.count_nonzero(self.Q - np.diag(np.diag(self.Q))) == 0
        diagonal &= np.count_nonzero(self.R - np.diag(np.diag(self.R))) == 0
        # The diagonals and the goal as plain-Python floats: cheaper than numpy calls on a few joints.
        lists = (
            np.diag(self.Q).tolist(),
            self.x_goal.tolist(),
            np.diag(self.R).tolist(),
            self.u_goal.tolist(),
        )
        object.__setattr__(self, "_diagonal", lists if diagonal else None)

    def terms(self, x: np.ndarray, u: np.ndarray) -> tuple[float, float]:
        """Return the state term and the input term of `L(x, u)`."""
        if self._diagonal is not None:
            q, x_goal, r, u_goal = self._diagonal
            return _weighted_square(q, x.tolist(), x_goal), _weighted_square(r, u.tolist(), u_goal)
        dx = x - self.x_goal
        du = u - self.u_goal
        return float(dx @ (self.Q @ dx)), float(du @ (self.R @ du))

    def __call__(self, x: np.ndarray, u: np.ndarray) -> float:
        """Evaluate `L(x, u)`."""
        state, control = self.terms(x, u)
        return state + control


def _weighted_square(weights: list[float], values: list[float], reference: list[float]) -> float:
    """`sum_i w_i (a_i - b_i)^2` on plain-Python floats, in a loop (cheaper than numpy or a generator)."""
    total = 0.0
    for w, a, b in zip(weights, values, reference):
        # d * d, not d ** 2: a float product overflows to inf, a power raises OverflowError.
        total += w * (a - b) * (a - b)
    return total
