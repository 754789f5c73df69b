"""The 2-link arm's OCP problem, shared by the terminal, constants and level-set tests."""

from __future__ import annotations

from functools import cache

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.robots import load_robot

DT = 0.05


@cache
def problem():
    """`(robot, cost, f, F, ocp)` with `ocp` the `OCPProblem` at the robot's goal."""
    robot = load_robot("two_link")
    cost = QuadraticCost.for_robot(robot)
    f = continuous_dynamics(robot.model)
    F = rk4_step(f, DT)
    ocp = OCPProblem(
        f, F, cost.Q, cost.R, cost.x_goal, cost.u_goal, robot.x_min, robot.x_max, robot.u_min, robot.u_max, DT
    )
    return robot, cost, f, F, ocp
