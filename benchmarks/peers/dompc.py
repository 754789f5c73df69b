"""The do-mpc adapter of the solver-speed benchmark: the same problem and closed loop in do-mpc.

A discrete-time do-mpc model whose right-hand side is `mpc.F` (the same RK4 step), horizon 20, `t_step`
0.05, the NMPC's stage cost as `lterm` (do-mpc's `rterm` penalises input changes, so it stays zero), the
terminal cost `(x - x_g)' P (x - x_g)` as `mterm`, the same state and input bounds (not the terminal-set
constraint), do-mpc's defaults otherwise (IPOPT, output suppressed). It reports the wall time of
`make_step` and the solver's own time (the call of its CasADi `nlpsol` inside `make_step`, `TimedSolver`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from benchmarks.speed.loop import DT, HORIZON, closed_loop

__all__ = ["TimedSolver", "dompc_cell"]


def dompc_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """The same closed loop with a do-mpc controller on the same discrete dynamics and cost."""
    import casadi as ca
    import do_mpc

    from etmpc_gym.dynamics import Plant
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    robot = load_robot(spec["robot"])
    reference = RobustNMPC(robot, horizon=HORIZON, dt=DT, compile=False)  # F, Q, R, P and the goal
    cost = reference.cost
    start = time.perf_counter()
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x", shape=(robot.nx, 1))
    u = model.set_variable("_u", "u", shape=(robot.nu, 1))
    model.set_rhs("x", reference.F(x, u))
    model.setup()
    dx = x - ca.DM(cost.x_goal)
    du = u - ca.DM(cost.u_goal)
    controller = do_mpc.controller.MPC(model)
    controller.settings.n_horizon = HORIZON
    controller.settings.t_step = DT
    controller.settings.supress_ipopt_output()
    controller.set_objective(
        mterm=ca.bilin(ca.DM(reference.terminal.P), dx, dx),
        lterm=ca.bilin(ca.DM(cost.Q), dx, dx) + ca.bilin(ca.DM(cost.R), du, du),
    )
    controller.set_rterm(u=0.0)  # its default (no penalty on input changes), said explicitly
    controller.bounds["lower", "_x", "x"] = robot.x_min
    controller.bounds["upper", "_x", "x"] = robot.x_max
    controller.bounds["lower", "_u", "u"] = robot.u_min
    controller.bounds["upper", "_u", "u"] = robot.u_max
    controller.setup()
    timed = TimedSolver(controller.S)
    controller.S = timed
    controller.x0 = np.array(robot.x_start, dtype=float)
    controller.set_initial_guess()
    setup = time.perf_counter() - start

    def step(x_k: np.ndarray) -> tuple[np.ndarray, float, float, int, bool]:
        begin = time.perf_counter()
        u_k = controller.make_step(x_k.reshape(-1, 1))
        wall = time.perf_counter() - begin
        stats = controller.solver_stats
        return (
            np.asarray(u_k, dtype=float).ravel(),
            wall,
            timed.last,
            int(stats.get("iter_count", 0)),
            bool(stats.get("success", False)),
        )

    return {
        "version": do_mpc.__version__,
        "setup_time": setup,
        "loop": closed_loop(step, Plant(robot.model, DT), robot, cost, spec["steps"]),
    }


class TimedSolver:
    """Wraps do-mpc's CasADi solver `S` to time each call (its own time, as `Plan.solver_time`)."""

    def __init__(self, solver: Any) -> None:
        self.solver = solver
        self.last = float("nan")

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """Call the solver and keep its time in `last`."""
        start = time.perf_counter()
        out = self.solver(*args, **kwargs)
        self.last = time.perf_counter() - start
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.solver, name)
