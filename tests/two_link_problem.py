"""The 2-link arm's OCP problem, its terminal ingredients and constants, shared by the mpc tests."""

from __future__ import annotations

from functools import cache

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.mpc.constants import Constants
from etmpc_gym.mpc.estimation import estimate_constants
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.mpc.terminal import continuous_terminal, discrete_terminal
from etmpc_gym.robots import load_robot

DT = 0.05
#: The mpc tests' horizon: short keeps them fast (the benchmarks use N = 20), and one value lets the
#: modules share the compiled solver.
N_TEST = 15


@cache
def problem():
    """`(robot, cost, f, F, ocp)` with `ocp` the `OCPProblem` at the robot's goal."""
    robot = load_robot("two_link")
    cost = QuadraticCost.for_robot(robot)
    f = continuous_dynamics(robot.model)
    F = rk4_step(f, DT)
    ocp = OCPProblem.for_robot(robot, cost, f, F, DT)
    return robot, cost, f, F, ocp


@cache
def setup():
    """`problem()` and its discrete and continuous terminal ingredients."""
    robot, cost, f, F, ocp = problem()
    td = discrete_terminal(ocp)
    tc = continuous_terminal(ocp)
    return robot, cost, f, F, ocp, td, tc


@cache
def constants(region: str = "box") -> Constants:
    """The constants over `region` (1000 samples)."""
    _, _, _, _, ocp, td, tc = setup()
    return estimate_constants(ocp, td, tc, region=region, samples=1000)
