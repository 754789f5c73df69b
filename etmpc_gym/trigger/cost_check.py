"""The certified cost check of a hold: the candidate of the proofs, simulated, costed and judged.

`CandidateCheck` simulates the candidate from the measured state with the nominal model (the rest of the
plan under the hold law of `etmpc_gym.trigger.hold`, then the local controller `h` up to `N` steps) in one
compiled CasADi call and says whether it is feasible for the OCP (tightened state sets,
`V(x_N) <= alpha_v`) and what it costs, `Jbar`. Its inputs are the hold law's clipped into the OCP's own
input box of each stage (`RobustNMPC.input_bounds`: `U` with the Lipschitz tightening, `U_R` tightened by
the feedback's torque with the tube), so the candidate is an input sequence the OCP admits, and its
verdict is feasibility for that OCP: clipping into the larger `U` would accept a candidate the tube's OCP
does not (any admissible input sequence bounds the optimal cost, so the clipped law certifies as much as
the raw one would). This is the
certificate behind `EventTriggeredMPC(rule="cost")`. The verdict is an output of the compiled function
too, so that a check costs the call and a few numbers in and out; `CandidateInputs` lays out a plan's
references and gains once, for the checks from each of its indices (`candidate_references` is the same
layout for one index, the reference it is tested against). Those two are in
`etmpc_gym.trigger.candidate_inputs`, re-exported here.
"""

from __future__ import annotations

import math
import weakref

import casadi as ca
import numpy as np

from etmpc_gym.mpc.compiled import COMPILE_FLAGS, BufferedFunction, compiled_function
from etmpc_gym.trigger.candidate_inputs import CandidateInputs, candidate_references

__all__ = [
    "BOX_TOL",
    "TERMINAL_RTOL",
    "CandidateCheck",
    "CandidateInputs",
    "CandidateResult",
    "candidate_references",
]


class CandidateResult:
    """The candidate's nominal simulation.

    `states` is read from the check's output buffer when first asked for (into an array of its own), or
    copied out just before the check runs again: a caller that reads only `cost` and `feasible` costs no
    copy.

    Attributes:
        cost: `Jbar = sum_{i<N} L(xbar_i, ubar_i) + V(xbar_N)` (`inf` if that is not finite).
        feasible: Every `xbar_i` finite, in its tightened set (`i = 1..N`) and `V(xbar_N) <= alpha_v`.
        states: `xbar`, `(N + 1, nx)`.
    """

    __slots__ = ("__weakref__", "_cost", "_feasible", "_shared", "_states")

    def __init__(self, cost: float, feasible: bool, states: np.ndarray) -> None:
        self._cost, self._feasible, self._states = float(cost), bool(feasible), states
        self._shared = False  # True while `_states` is the check's buffer (`CandidateCheck.__call__`)

    @property
    def cost(self) -> float:
        """`Jbar`."""
        return self._cost

    @property
    def feasible(self) -> bool:
        """Whether the candidate is feasible for the OCP."""
        return self._feasible

    @property
    def states(self) -> np.ndarray:
        """`xbar`, `(N + 1, nx)`."""
        if self._shared:
            self._detach()
        return self._states

    def _detach(self) -> None:
        """Copy the states out of the check's buffer."""
        self._states, self._shared = self._states.copy(), False

    def __repr__(self) -> str:
        return f"CandidateResult(cost={self._cost!r}, feasible={self._feasible!r})"


#: Relative and absolute tolerances of the candidate's feasibility: the terminal level's
#: `V(x_N) <= alpha_v (1 + TERMINAL_RTOL)` and the state box's `lower - BOX_TOL <= x <= upper + BOX_TOL`.
TERMINAL_RTOL = 1e-9
BOX_TOL = 1e-9


class CandidateCheck:
    """Simulate the hold law's candidate with the nominal model and check it (one compiled call).

    The compiled function returns the states `X`, the cost `J` and the verdict `ok` (1 or 0): every state
    finite, `x_1 .. x_N` in their tightened boxes to `BOX_TOL`, and `V(x_N) <= alpha_v (1 +
    TERMINAL_RTOL)`, with `V(x_N)` the terminal cost term of `J` itself. Python only writes the inputs
    and reads two numbers. With a parametric NMPC the task (the cost's reference, `P`) and the terminal
    level are runtime inputs, read from the NMPC at every call.

    Two entry points: `__call__` takes the references in their natural shapes and returns a
    `CandidateResult`; `decide` takes them flat in the function's layout (`CandidateInputs.window`) and
    returns the two numbers the trigger environments observe.

    Args:
        mpc: The `RobustNMPC` whose OCP the candidate must be feasible for.
        compile: Compile the simulation to C (cached on disk) when a compiler is available.
    """

    def __init__(self, mpc, compile: bool = True) -> None:
        robot, s = mpc.robot, mpc.settings
        self.nx, self.nu, self.horizon = robot.nx, robot.nu, s.horizon
        self.mpc, self.parametric = mpc, bool(s.parametric)
        fun = _candidate_function(mpc)
        if compile:  # it runs at every step: compiled like the NMPC's linearisation (`linearisation_flags`)
            fun = compiled_function(fun, s.compiler_flags(), fallback_flags=COMPILE_FLAGS)
        self._fun = buffered = BufferedFunction(fun)
        # The buffers themselves, so that a call indexes no dictionary.
        inputs, outputs = buffered.inputs, buffered.outputs
        self._x0, self._U, self._X, self._K = inputs["x0"], inputs["U_ref"], inputs["X_ref"], inputs["K"]
        self._p, self._level = (inputs["p"], inputs["level"]) if self.parametric else (None, None)
        self._J, self._ok = outputs["J"], outputs["ok"]
        n, nu, nx = self.horizon, self.nu, self.nx
        # Shaped views of the flat (column-major) inputs: the row-major `(N, nu)`, `(N, nx)` references
        # and the gains `K_l'` `(N, nx, nu)`.
        self._U_rows, self._X_rows = self._U.reshape(n, nu), self._X.reshape(n, nx)
        self._K_rows = self._K.reshape(n, nx, nu)
        self._states = outputs["X"].reshape(n + 1, nx)
        self._trigger = buffered._trigger
        self._last: weakref.ref | None = None  # the last `CandidateResult` still reading `_states`

    def __call__(self, x: np.ndarray, U_ref: np.ndarray, X_ref: np.ndarray, K: np.ndarray) -> CandidateResult:
        """Check the candidate from `x` with references `U_ref` `(N, nu)`, `X_ref` `(N, nx)`, gains `K`.

        `K` has shape `(N, nu, nx)`.

        Raises:
            ValueError: If a reference or the gains do not have these shapes.
        """
        n, nu, nx = self.horizon, self.nu, self.nx
        U_ref, X_ref, K = np.asarray(U_ref), np.asarray(X_ref), np.asarray(K)
        if U_ref.shape != (n, nu) or X_ref.shape != (n, nx) or K.shape != (n, nu, nx):
            raise ValueError(
                f"U_ref must be ({n}, {nu}), X_ref ({n}, {nx}) and K ({n}, {nu}, {nx}), got "
                f"{U_ref.shape}, {X_ref.shape}, {K.shape}"
            )
        self._release()
        self._U_rows[...] = U_ref
        self._X_rows[...] = X_ref
        self._K_rows[...] = K.transpose(0, 2, 1)
        feasible, cost = self._run(x)
        result = CandidateResult(cost, feasible == 1.0, self._states)
        result._shared = True
        self._last = weakref.ref(result)
        return result

    def feasible_plan(
        self, x: np.ndarray, U_ref: np.ndarray, X_ref: np.ndarray, K: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The candidate from `x` as a plan of the OCP, if it is feasible without any clipping; else `None`.

        The candidate of `__call__` (same arguments), and besides its verdict its inputs
        `u_l = U_ref_l + K_l (xbar_l - X_ref_l)` before the clipping: every one must lie in the OCP's input
        box of its stage (`RobustNMPC.input_bounds`) to `BOX_TOL`. Then the clipping changed nothing
        beyond that tolerance, and the candidate is a point of the OCP itself: its states in the
        tightened boxes, its inputs in the tightened input boxes, its end in the terminal set.

        Returns:
            `(states (N + 1, nx), inputs (N, nu), cost)`: the states simulated under the inputs (clipped
            to within `BOX_TOL`, as simulated) and `Jbar`; `None` if the candidate is infeasible or an
            input lies outside its box.
        """
        result = self(x, U_ref, X_ref, K)
        if not result.feasible:
            return None
        states = result.states  # its own copy
        U_ref, X_ref, K = np.asarray(U_ref), np.asarray(X_ref), np.asarray(K)
        inputs = U_ref + np.einsum("lij,lj->li", K, states[:-1] - X_ref)
        lower, upper = self.mpc.input_bounds()
        if not (np.all(inputs >= lower - BOX_TOL) and np.all(inputs <= upper + BOX_TOL)):
            return None
        band = getattr(self.mpc.terminal, "input_band", None)  # the OCP's gravity-relative input rows
        if band is not None and not band.admits(states, inputs, BOX_TOL):
            return None
        return states, np.clip(inputs, lower, upper), result.cost

    def decide(
        self, x: np.ndarray, U_ref: np.ndarray, X_ref: np.ndarray, K: np.ndarray
    ) -> tuple[float, float]:
        """`(feasible, cost)` of the candidate from `x`, its inputs flat in the function's layout.

        `feasible` is 1.0 or 0.0 and `cost` is `inf` where it is not finite (the trigger environments'
        `candidate_feasible` and `cost_candidate`).

        Args:
            x: The state `(nx,)`.
            U_ref: `U_ref.ravel()` of the `(N, nu)` references (`N nu` values).
            X_ref: `X_ref.ravel()` of the `(N, nx)` references.
            K: `K.transpose(0, 2, 1).ravel()` of the `(N, nu, nx)` gains.
        """
        self._release()
        self._U[:] = U_ref
        self._X[:] = X_ref
        self._K[:] = K
        return self._run(x)

    def _run(self, x: np.ndarray) -> tuple[float, float]:
        """Write `x` (and the NMPC's task if parametric), call, read the verdict and the cost."""
        self._x0[:] = x
        if self.parametric:  # the task as the NMPC has it now: the cost's reference, P and the level
            mpc = self.mpc
            self._p[:] = mpc.parameter
            self._level[0] = mpc.terminal_level
        self._trigger()
        cost = float(self._J[0])
        return float(self._ok[0]), cost if math.isfinite(cost) else math.inf

    def _release(self) -> None:
        """Give the last result its own copy of the states, if it is alive and has not read them."""
        if self._last is not None:
            result = self._last()
            if result is not None and result._shared:
                result._detach()
            self._last = None


def _candidate_function(mpc) -> ca.Function:
    """The candidate's simulation, cost and feasibility verdict as one CasADi function.

    Inputs `x0`, `U_ref` `(nu, N)`, `X_ref` `(nx, N)`, `K` `(nu, N nx)` (the gains side by side) and, for
    a parametric NMPC, its runtime parameter `p` and the terminal level `level`; outputs `X` `(nx, N + 1)`,
    `J` and `ok`.
    """
    from etmpc_gym.mpc.symbolic import compact_rk4_step

    robot, cost, s = mpc.robot, mpc.cost, mpc.settings
    nx, nu, n = robot.nx, robot.nu, s.horizon
    step = compact_rk4_step(mpc.f, s.dt)
    x, u_ref, x_ref = ca.MX.sym("x", nx), ca.MX.sym("u_ref", nu), ca.MX.sym("x_ref", nx)
    K = ca.MX.sym("K", nu, nx)
    goal_x, goal_u = ca.MX.sym("goal_x", nx), ca.MX.sym("goal_u", nu)  # the cost's reference
    # `clipped_feedback` in CasADi, into the OCP's input box of the stage
    u_lo, u_hi = ca.MX.sym("u_lo", nu), ca.MX.sym("u_hi", nu)
    u = ca.fmin(ca.fmax(u_ref + ca.mtimes(K, x - x_ref), u_lo), u_hi)
    dx, du = x - goal_x, u - goal_u
    stage = ca.bilin(ca.DM(cost.Q), dx, dx) + ca.bilin(ca.DM(cost.R), du, du)
    one = ca.Function("candidate_step", [x, u_ref, x_ref, K, goal_x, goal_u, u_lo, u_hi], [step(x, u), stage])
    x0 = ca.MX.sym("x0", nx)
    U_ref, X_ref = ca.MX.sym("U_ref", nu, n), ca.MX.sym("X_ref", nx, n)
    K_all = ca.MX.sym("K_all", nu, nx * n)
    inputs, names = [x0, U_ref, X_ref, K_all], ["x0", "U_ref", "X_ref", "K"]
    if s.parametric:  # the NMPC's runtime parameter: the goal or the reference window, and P
        p, level = ca.MX.sym("p", (n + 1) * nx + n * nu + nx * nx), ca.MX.sym("level")
        goals_x = ca.reshape(p[: (n + 1) * nx], nx, n + 1)
        goals_u = ca.reshape(p[(n + 1) * nx : (n + 1) * nx + n * nu], nu, n)
        weight_n = ca.reshape(p[(n + 1) * nx + n * nu :], nx, nx)
        threshold = level * (1 + TERMINAL_RTOL)
        inputs, names = [*inputs, p, level], [*names, "p", "level"]
    else:
        goals_x = ca.repmat(ca.DM(cost.x_goal), 1, n + 1)
        goals_u = ca.repmat(ca.DM(cost.u_goal), 1, n)
        weight_n = ca.DM(mpc.terminal.P)
        threshold = ca.DM(mpc.terminal.alpha_v * (1 + TERMINAL_RTOL))  # inf without a level: no test
    states, total = [x0], 0
    u_lower, u_upper = mpc.input_bounds()
    for i in range(n):
        gains = K_all[:, i * nx : (i + 1) * nx]
        lo, hi = ca.DM(u_lower[i]), ca.DM(u_upper[i])
        x_next, stage_i = one(
            states[-1], U_ref[:, i], X_ref[:, i], gains, goals_x[:, i], goals_u[:, i], lo, hi
        )
        states.append(x_next)
        total += stage_i
    dx_n = states[-1] - goals_x[:, n]
    terminal_cost = ca.bilin(weight_n, dx_n, dx_n)
    total += terminal_cost
    X = ca.horzcat(*states)
    lower, upper = mpc.state_bounds()
    inner = X[:, 1:]
    # 0/1 comparisons, all false for NaN, and `|v| < inf` false for an infinite `v`: their minimum is the
    # verdict (`mmin` of the values themselves would skip a NaN; CasADi simplifies `v - v` to 0).
    checks = [
        ca.vec(ca.fabs(X) < ca.inf),
        ca.vec(inner >= ca.DM(lower[1:].T - BOX_TOL)),
        ca.vec(inner <= ca.DM(upper[1:].T + BOX_TOL)),
        terminal_cost <= threshold,
    ]
    ok = ca.mmin(ca.vertcat(*checks))
    return ca.Function("etmpc_candidate", inputs, [X, total, ok], names, ["X", "J", "ok"])
