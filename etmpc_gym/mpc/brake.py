"""The input a trigger environment applies when it has neither a plan nor a usable local controller.

After a failed solve with nothing left of the previous plan, where the terminal controller `h(x)` would
saturate (far from the goal it asks for torques many times the limits, and clipped into `U` it can fling
the arm against its position limits), the environment brakes:

    u = clip(g(q) - rate M(q) v / dt, u_min, u_max),

gravity compensation plus a velocity damping written through the mass matrix, so that without
saturation and with the ZOH input of one control period `v` shrinks by about the factor `1 - rate` per
step, whatever the joint's inertia (a constant damping gain would overshoot on light joints and crawl on
heavy ones). At rest it holds the arm where it is. `rate = 0.5` by default: fast enough to stop within
a few steps, far from the `rate = 2` at which the sampled damping would oscillate. Gravity, `M(q)` come
from the robot's Pinocchio model (`pin.computeGeneralizedGravity`, `pin.crba`), a few microseconds.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from etmpc_gym.robots import Robot

__all__ = ["BrakeLaw"]


class BrakeLaw:
    """`u = clip(g(q) - rate M(q) v / dt)`: hold the arm where it is and stop it.

    Args:
        robot: The robot (its Pinocchio model and torque limits).
        dt: Control period (s): the input is held for that long.
        rate: Share of the velocity removed per control period, in `(0, 1]`.
    """

    def __init__(self, robot: Robot, dt: float, rate: float = 0.5) -> None:
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        if not (isinstance(rate, int | float) and 0 < rate <= 1):
            raise ValueError(f"rate must be in (0, 1], got {rate!r}")
        self.model = robot.model
        self.data = self.model.createData()
        self.nq = robot.nq
        self.gain = float(rate) / float(dt)
        self.u_min, self.u_max = robot.u_min, robot.u_max

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The braking input at the state `x = [q, v]` (non-finite states give the gravity-free 0)."""
        x = np.asarray(x, dtype=float)
        if not np.all(np.isfinite(x)):
            return np.clip(np.zeros_like(self.u_min), self.u_min, self.u_max)
        q, v = x[: self.nq], x[self.nq :]
        gravity = pin.computeGeneralizedGravity(self.model, self.data, q)
        mass = pin.crba(self.model, self.data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T  # crba fills the upper triangle
        return np.clip(gravity - self.gain * (mass @ v), self.u_min, self.u_max)
