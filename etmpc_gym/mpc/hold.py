"""What a trigger environment applies when the agent holds, and the certified check of that choice.

A *hold* keeps using the last plan instead of solving again. Every hold law here is an affine feedback
around a reference, clipped into the input box `U`:

    u = clip(u_ref_l + K_l (x - x_ref_l), u_min, u_max),

- `"open_loop"` (the paper's (6)): `u_ref = u*`, `K = 0`: the stored plan, open loop;
- `"feedback"`: `u_ref = u*`, `x_ref = xhat` (the plan's nominal prediction), `K_l` the time-varying LQR
  gains of the plan's linearisation (`etmpc_gym.mpc.bounds`): an ancillary feedback that keeps the state
  near the plan. `xhat` and `e = ||x - xhat||` keep their meaning: the plan's nominal prediction and the
  deviation from it (which the feedback now shrinks instead of letting it grow open loop);
- the local controller `h(x) = K (x - x_g) + u_g` of the terminal ingredients (`u_ref = u_g`,
  `x_ref = x_g`), applied after the plan in the candidate of the proofs and, in *dual mode*, on every hold
  inside `Phi = {V <= alpha}`.

`clipped_feedback` is that law in numpy, the one place where an input is clipped into `U` (the trigger
environments' feedback hold, `RobustNMPC.local_control`); `CandidateCheck` writes the same law in CasADi.

`CandidateCheck` simulates the candidate of the proofs from the measured state with the nominal model (the
rest of the plan under the hold law, then `h` up to `N` steps) in one compiled CasADi call and says whether
it is feasible for the OCP (tightened state sets, `V(x_N) <= alpha_v`; inputs are in `U` by the clipping)
and what it costs, `Jbar`. This is the certificate behind `EventTriggeredMPC(rule="cost")`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.compiled import COMPILE_FLAGS, BufferedFunction, compiled_function

__all__ = [
    "HOLD_MODES",
    "CandidateCheck",
    "CandidateResult",
    "candidate_references",
    "clipped_feedback",
    "invariance_bound",
    "phi_invariance_bound",
]

#: Hold laws of the trigger environments.
HOLD_MODES = ("open_loop", "feedback")


def clipped_feedback(
    x: np.ndarray,
    x_ref: np.ndarray,
    u_ref: np.ndarray,
    K: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
) -> np.ndarray:
    """The hold law `clip(u_ref + K (x - x_ref), u_min, u_max)` for a state `(nx,)` or a batch `(n, nx)`.

    With `(x_ref, u_ref, K)` the terminal ingredients' `(x_g, u_g, K)` it is the local controller `h(x)`
    clipped into `U`; with a plan's `(xhat_l, u*_l, K_l)` the feedback hold.
    """
    dx = np.asarray(x, dtype=float) - x_ref
    # `np.minimum(np.maximum(...))` is `np.clip` (NaN included) without its per-call dispatch cost.
    return np.minimum(np.maximum(dx @ np.asarray(K).T + u_ref, u_min), u_max)


@dataclass(frozen=True)
class CandidateResult:
    """The candidate's nominal simulation.

    Attributes:
        cost: `Jbar = sum_{i<N} L(xbar_i, ubar_i) + V(xbar_N)`.
        feasible: Every `xbar_i` (`i = 1..N`) in its tightened set and `V(xbar_N) <= alpha_v`.
        states: `xbar`, `(N + 1, nx)`.
    """

    cost: float
    feasible: bool
    states: np.ndarray


class CandidateCheck:
    """Simulate the hold law's candidate with the nominal model and check it (one compiled call).

    Args:
        mpc: The `RobustNMPC` whose OCP the candidate must be feasible for.
        compile: Compile the simulation to C (cached on disk) when a compiler is available.
    """

    def __init__(self, mpc, compile: bool = True) -> None:
        from etmpc_gym.mpc.symbolic import compact_rk4_step

        robot, cost, s = mpc.robot, mpc.cost, mpc.settings
        nx, nu, n = robot.nx, robot.nu, s.horizon
        self.nx, self.nu, self.horizon = nx, nu, n
        self.mpc, self.parametric = mpc, bool(s.parametric)
        step = compact_rk4_step(mpc.f, s.dt)
        x, u_ref, x_ref = ca.MX.sym("x", nx), ca.MX.sym("u_ref", nu), ca.MX.sym("x_ref", nx)
        K = ca.MX.sym("K", nu, nx)
        goal_x, goal_u = ca.MX.sym("goal_x", nx), ca.MX.sym("goal_u", nu)  # the cost's reference
        # `clipped_feedback` in CasADi
        u = ca.fmin(ca.fmax(u_ref + ca.mtimes(K, x - x_ref), ca.DM(robot.u_min)), ca.DM(robot.u_max))
        dx, du = x - goal_x, u - goal_u
        stage = ca.bilin(ca.DM(cost.Q), dx, dx) + ca.bilin(ca.DM(cost.R), du, du)
        one = ca.Function("candidate_step", [x, u_ref, x_ref, K, goal_x, goal_u], [step(x, u), stage])
        x0 = ca.MX.sym("x0", nx)
        U_ref, X_ref = ca.MX.sym("U_ref", nu, n), ca.MX.sym("X_ref", nx, n)
        K_all = ca.MX.sym("K_all", nu, nx * n)
        if self.parametric:  # the NMPC's runtime parameter: the goal or the reference window, and P
            p = ca.MX.sym("p", (n + 1) * nx + n * nu + nx * nx)
            goals_x = ca.reshape(p[: (n + 1) * nx], nx, n + 1)
            goals_u = ca.reshape(p[(n + 1) * nx : (n + 1) * nx + n * nu], nu, n)
            weight_n = ca.reshape(p[(n + 1) * nx + n * nu :], nx, nx)
        else:
            goals_x = ca.repmat(ca.DM(cost.x_goal), 1, n + 1)
            goals_u = ca.repmat(ca.DM(cost.u_goal), 1, n)
            weight_n = ca.DM(mpc.terminal.P)
        states, total = [x0], 0
        for i in range(n):
            gains = K_all[:, i * nx : (i + 1) * nx]
            x_next, stage_i = one(states[-1], U_ref[:, i], X_ref[:, i], gains, goals_x[:, i], goals_u[:, i])
            states.append(x_next)
            total += stage_i
        dx_n = states[-1] - goals_x[:, n]
        total += ca.bilin(weight_n, dx_n, dx_n)
        inputs, names = [x0, U_ref, X_ref, K_all], ["x0", "U_ref", "X_ref", "K"]
        if self.parametric:
            inputs, names = [*inputs, p], [*names, "p"]
        fun = ca.Function("etmpc_candidate", inputs, [ca.horzcat(*states), total], names, ["X", "J"])
        if compile:  # it runs at every step: compiled like the NMPC's linearisation (`linearisation_flags`)
            fun = compiled_function(fun, s.compiler_flags(), fallback_flags=COMPILE_FLAGS)
        self._fun = BufferedFunction(fun)
        lower, upper = mpc.state_bounds()
        self._lower, self._upper = lower[1:], upper[1:]
        self._P, self._x_goal, self._alpha_v = mpc.terminal.P, cost.x_goal, mpc.terminal.alpha_v

    def __call__(self, x: np.ndarray, U_ref: np.ndarray, X_ref: np.ndarray, K: np.ndarray) -> CandidateResult:
        """Check the candidate from `x` with references `U_ref` `(N, nu)`, `X_ref` `(N, nx)`, gains `K`.

        `K` has shape `(N, nu, nx)`.
        """
        fun = self._fun
        if self.parametric:  # the task as the NMPC has it now: the cost's reference, P and the level
            fun.inputs["p"][:] = self.mpc.parameter
            P, x_goal, alpha_v = self.mpc.terminal.P, self.mpc.parameter_goal, self.mpc.terminal_level
        else:
            P, x_goal, alpha_v = self._P, self._x_goal, self._alpha_v
        fun.inputs["x0"][:] = x
        fun.inputs["U_ref"][:] = U_ref.ravel()
        fun.inputs["X_ref"][:] = X_ref.ravel()
        fun.inputs["K"][:] = np.ascontiguousarray(K.transpose(0, 2, 1)).ravel()
        fun()
        states = fun.outputs["X"].reshape(self.horizon + 1, self.nx).copy()
        cost = float(fun.outputs["J"][0])
        inner = states[1:]
        tol = 1e-9
        feasible = bool(
            np.all(np.isfinite(states))
            and np.all(inner >= self._lower - tol)
            and np.all(inner <= self._upper + tol)
        )
        if feasible and math.isfinite(alpha_v):  # no terminal constraint in the OCP: none here
            d = states[-1] - x_goal
            feasible = float(d @ P @ d) <= alpha_v * (1 + 1e-9)
        return CandidateResult(
            cost=cost if math.isfinite(cost) else math.inf, feasible=feasible, states=states
        )


def invariance_bound(P: np.ndarray, alpha: float, alpha_v: float, disturbed: np.ndarray) -> float:
    """The disturbance bound under which `Phi = {V <= alpha}` is robustly invariant under `h`.

    For `x` in `Phi`, `V(F(x, h(x))) <= alpha_v` (the terminal ingredients' property), and `sqrt(V)` is a
    norm (the `P`-norm of `x - x_g`), so `sqrt(V(F + E w)) <= sqrt(alpha_v) + ||E w||_P` with
    `||E w||_P <= sqrt(lambda_max(E' P E)) ||w||`. The next state stays in `Phi` whenever

        gamma_d <= (sqrt(alpha) - sqrt(alpha_v)) / sqrt(lambda_max(E' P E)),

    with `E` the columns of the state the disturbance acts on (`disturbed`, indices). This is never smaller
    than the Lipschitz bound `(alpha - alpha_v) / L_V`, `L_V = 2 sqrt(alpha lambda_max(P))`.

    Args:
        P: Terminal weight `(nx, nx)`.
        alpha: Level of `Phi`.
        alpha_v: Level of the terminal set (`V(F(x, h(x))) <= alpha_v` on `Phi`).
        disturbed: Indices of the state components the disturbance enters.

    Returns:
        The bound (>= 0).
    """
    idx = np.asarray(disturbed, dtype=int)
    block = np.asarray(P)[np.ix_(idx, idx)]
    scale = math.sqrt(float(np.linalg.eigvalsh(block).max()))
    return max(math.sqrt(alpha) - math.sqrt(alpha_v), 0.0) / scale


def phi_invariance_bound(mpc: Any, disturbance_target: str, continuous: bool) -> float:
    """`invariance_bound` of an NMPC's terminal region for a disturbance on `disturbance_target`.

    The disturbance enters the velocities (`"velocity"`) or the whole state (`"state"`, and always in
    continuous time, where `w(t)` moves the whole state over a period). In continuous time the bound is
    on `sup ||w(t)||`: the discrete bound divided by the state's largest move over one period per unit
    disturbance, `gamma(dt, 1)`.
    """
    terminal, nx, nv = mpc.terminal, mpc.robot.nx, mpc.robot.nv
    disturbed = np.arange(nx) if disturbance_target == "state" or continuous else np.arange(nv, nx)
    bound = invariance_bound(terminal.P, terminal.alpha, terminal.alpha_v, disturbed)
    if continuous:
        per_step = mpc.constants.gamma(mpc.settings.dt, 1.0)
        bound = bound / per_step if per_step > 0 else math.inf
    return float(bound)


def candidate_references(
    plan: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    m: int,
    u_goal: np.ndarray,
    x_goal: np.ndarray,
    terminal_gains: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The references and gains of the hold law's candidate from plan index `m` (`CandidateCheck` inputs).

    The rest of the plan under the hold law (`u*_l`, `xhat_l`, `K_l` for `l = m..N-1`), then the local
    controller (`u_g`, `x_g`, its `K`) up to `N` steps.

    Args:
        plan: The plan's inputs `(N, nu)`, nominal states `(N + 1, nx)` and hold gains `(N, nu, nx)`;
            `None` when the local controller acts throughout (no plan, or a dual-mode hold in `Phi`).
        m: The plan index the candidate starts from (ignored without a plan).
        u_goal: The goal's input `(nu,)`, or one per candidate step `(N, nu)` (a moving reference).
        x_goal: The goal state `(nx,)` (the current reference), or one per candidate step `(N, nx)`.
        terminal_gains: The local controller's gain repeated `N` times, `(N, nu, nx)`.

    Returns:
        `U_ref` `(N, nu)`, `X_ref` `(N, nx)`, `K` `(N, nu, nx)`.
    """
    n, nu, nx = terminal_gains.shape
    u_ref = np.array(np.broadcast_to(u_goal, (n, nu)))
    x_ref = np.array(np.broadcast_to(x_goal, (n, nx)))
    gains = np.array(terminal_gains)
    if plan is not None and m < n:
        u_plan, x_plan, plan_gains = plan
        u_ref[: n - m] = u_plan[m:]
        x_ref[: n - m] = x_plan[m:n]
        gains[: n - m] = plan_gains[m:]
    return u_ref, x_ref, gains
