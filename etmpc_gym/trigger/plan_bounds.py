"""The bounds along one plan (`PlanBounds`) and their computation in one compiled call (`PlanAnalyzer`).

The derivation (the costate of the tail cost, its Gauss-Newton curvature, the plan's Riccati gains, the
bounds under the feedback hold and the corrected (19)) is in `etmpc_gym.trigger.bounds`, beside the paper's
global constants (`GlobalBounds`) and the interface the rules use (`RuleBounds`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from etmpc_gym.mpc.compiled import COMPILE_FLAGS, BufferedFunction, compiled_function

__all__ = ["OUTPUTS", "SCALAR_JACOBIAN_MAX_NX", "PlanAnalyzer", "PlanBounds"]


@dataclass(frozen=True, eq=False)
class PlanBounds:
    """Bounds along one plan (see the module docstring); built by `PlanAnalyzer.analyse`.

    Attributes:
        sensitivity: `||lambda_m||`, `m = 0..N`: the gradient norm of the tail cost `J_m` at `xhat_m`.
        curvature: `||W_m||_F >= lambda_max(W_m)`, `m = 0..N`: the Gauss-Newton curvature of `J_m`.
        gains: Time-varying LQR gains `K_l` of the plan's linearisation, `(N, nu, nx)`.
        A_norm: `||dF/dx (xhat_l, u*_l)||_F`, `l = 0..N-1` (an upper bound of the spectral norm).
        grad_stage: `||grad L(xhat_l)|| = ||2 Q (xhat_l - x_g)||`, `l = 0..N` (the last entry is `V`'s).
        curvature_factor: The safety factor `kappa` on the second-order term.
        dt: Control period (s).
        feedback: Whether `sensitivity`, `curvature` and `A_norm` are those of the tail cost under the
            feedback hold (closed-loop Jacobians `A_l + B_l K_l`) rather than the open-loop plan.
        name: `"plan"`.
    """

    sensitivity: np.ndarray
    curvature: np.ndarray
    gains: np.ndarray
    A_norm: np.ndarray
    grad_stage: np.ndarray
    curvature_factor: float
    dt: float
    feedback: bool = False
    name: str = "plan"

    def __post_init__(self) -> None:
        # The rules read these at every step of a trigger environment: plain-Python floats, since indexing
        # a numpy array and converting the scalar costs more than the arithmetic.
        set_ = object.__setattr__
        set_(self, "_sensitivity", self.sensitivity.tolist())
        set_(self, "_half_kappa", 0.5 * self.curvature_factor)  # times `_curvature[m]`: no array product
        set_(self, "_curvature", self.curvature.tolist())
        set_(self, "_A_norm", self.A_norm.tolist())
        set_(self, "_grad_stage", self.grad_stage.tolist())
        set_(self, "_horizon", int(self.gains.shape[0]))

    @property
    def horizon(self) -> int:
        """`N`."""
        return self._horizon

    def L_Z(self, m: int, e: float = 0.0) -> float:
        """The plan's `L_Zj` at plan index `m` for an error `e`: `||lambda_m|| + kappa ||W_m|| e / 2`."""
        return self._sensitivity[m] + self._half_kappa * self._curvature[m] * e

    def tail_cost_change(self, m: int, e: float) -> float:
        """Upper bound on the change of `J_m` for an error `e` at plan index `m` (estimate, see module)."""
        return self.L_Z(m, e) * e

    def sampled_lhs(self, m: int, e: float) -> float:
        """`continuous_lhs(m dt, e, xhat)` at the control instant `m dt` (`1 <= m <= N`): `dt L_Z(m) e`."""
        return 0.0 if e <= 0 else self.dt * self.tail_cost_change(m, e)  # NaN stays NaN, as there

    def continuous_lhs(self, t: float, e: float, xhat: np.ndarray) -> float:
        """The corrected (19) with the plan's costate at the next control instant (see the module).

        `t` in `(l dt, (l + 1) dt]`: the error is grown to `(l + 1) dt` at the plan's local rate
        `log(max(||A_l||_F, 1)) / dt` (times `kappa`), the partial interval's stage cost enters with
        `||2 Q (xhat - x_g)||`, and the tail from `l + 1` with `dt L_Z(l + 1)`. At a control instant
        (`t = (l + 1) dt`, the discrete-time monitoring) nothing is left to grow: `dt L_Z(l + 1) e`.
        """
        if e <= 0:
            return 0.0
        n, dt = self._horizon, self.dt
        step = min(max(math.ceil(t / dt - 1e-9), 1), n)  # the next control instant l + 1
        remaining = max(step * dt - t, 0.0)
        if remaining == 0.0:
            return dt * self.tail_cost_change(step, e)
        rate = math.log(max(self._A_norm[step - 1], 1.0)) / dt
        grown = e * math.exp(self.curvature_factor * rate * remaining)
        partial = self._grad_stage[step - 1] * grown * remaining
        return partial + dt * self.tail_cost_change(step, grown)


class PlanAnalyzer:
    """Builds `PlanBounds` for the plans of one NMPC: one compiled CasADi call per plan.

    The function maps the Jacobian of the RK4 step over the plan (written as the NLP writes it, through the
    small Jacobian of `f`) and runs the adjoint, Gauss-Newton and Riccati passes on it; numpy only takes the
    results out of the buffers.

    Args:
        f: The continuous dynamics `f(x, u)` (CasADi).
        dt: Control period.
        horizon: `N`.
        Q: State weight.
        R: Input weight.
        P: Terminal weight.
        x_goal: Goal state.
        curvature_factor: `kappa` (>= 1).
        compile: Compile the function to C (cached on disk) when a compiler is available.
        u_goal: The input at the goal (the stage cost's `u` reference; default 0), which the bounds under
            the feedback hold need.
        parametric: Take the reference and the terminal weight as inputs of the compiled function instead
            of the constants `x_goal`, `u_goal`, `P` (the goal-conditioned tasks): `set_reference` moves
            them without a rebuild; until then they are the constants given here.
    """

    def __init__(
        self,
        f: ca.Function,
        dt: float,
        horizon: int,
        Q: np.ndarray,
        R: np.ndarray,
        P: np.ndarray,
        x_goal: np.ndarray,
        curvature_factor: float = 2.0,
        compile: bool = True,
        u_goal: np.ndarray | None = None,
        parametric: bool = False,
        flags: tuple[str, ...] = COMPILE_FLAGS,
    ) -> None:
        if not (math.isfinite(curvature_factor) and curvature_factor >= 1):
            raise ValueError(f"curvature_factor must be finite and >= 1, got {curvature_factor!r}")
        self.nx, self.nu = int(f.numel_in(0)), int(f.numel_in(1))
        self.horizon, self.dt = int(horizon), float(dt)
        self.curvature_factor = float(curvature_factor)
        self.Q = np.asarray(Q, dtype=float)
        self.x_goal = np.asarray(x_goal, dtype=float)
        u_goal = np.zeros(self.nu) if u_goal is None else np.asarray(u_goal, dtype=float)
        fun = _analysis_function(_step_jacobians(f, dt), self.horizon, Q, R, P, x_goal, u_goal, parametric)
        compiled = compiled_function(fun, flags, fallback_flags=COMPILE_FLAGS) if compile else fun
        self._fun = BufferedFunction(compiled)
        self.parametric = bool(parametric)
        if self.parametric:
            n = self.horizon
            self.set_reference(np.tile(self.x_goal, (n + 1, 1)), np.tile(u_goal, (n, 1)), np.asarray(P))

    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray, P: np.ndarray) -> None:
        """The reference `x_ref (N + 1, nx)`, `u_ref (N, nu)` and terminal weight `P` of the next plans.

        Raises:
            ValueError: If the analyzer was not built with `parametric=True`, or on a wrong shape.
        """
        if not self.parametric:
            raise ValueError("set_reference needs a PlanAnalyzer built with parametric=True")
        n, nx, nu = self.horizon, self.nx, self.nu
        x_ref, u_ref, P = (np.asarray(a, dtype=float) for a in (x_ref, u_ref, P))
        if x_ref.shape != (n + 1, nx) or u_ref.shape != (n, nu) or P.shape != (nx, nx):
            raise ValueError(
                f"x_ref, u_ref, P must be ({n + 1}, {nx}), ({n}, {nu}), ({nx}, {nx}); got "
                f"{x_ref.shape}, {u_ref.shape}, {P.shape}"
            )
        inputs = self._fun.inputs
        inputs["X_ref"][:] = x_ref.ravel()
        inputs["U_ref"][:] = u_ref.ravel()
        inputs["P"][:] = P.ravel(order="F")

    def analyse(self, x: np.ndarray, u: np.ndarray, feedback: bool = False) -> PlanBounds:
        """The bounds of the plan with predicted states `x` `(N + 1, nx)` and inputs `u` `(N, nu)`.

        Args:
            x: The plan's predicted states.
            u: The plan's inputs.
            feedback: Bound the tail cost under the feedback hold `u* + K (x - xhat)` (the closed-loop
                Jacobians `A_l + B_l K_l`) instead of under the open-loop plan.
        """
        # Column-major (nx, N + 1) and (nu, N) inputs are the row-major (N + 1, nx) and (N, nu) arrays.
        fun = self._fun
        fun.inputs["X"][:] = np.asarray(x, dtype=float).ravel()
        fun.inputs["U"][:] = np.asarray(u, dtype=float).ravel()
        fun()
        out = fun.outputs
        suffix = "_fb" if feedback else ""
        return PlanBounds(
            sensitivity=out["sensitivity" + suffix].copy(),
            curvature=out["curvature" + suffix].copy(),
            # Of a copy: a view of the buffer itself would change under the next plan's analysis.
            gains=out["K"].copy().reshape(self.horizon, self.nx, self.nu).transpose(0, 2, 1),
            A_norm=out["A_norm" + suffix].copy(),
            grad_stage=out["grad_stage"].copy(),
            curvature_factor=self.curvature_factor,
            dt=self.dt,
            feedback=bool(feedback),
        )


def _step_jacobians(f: ca.Function, dt: float) -> ca.Function:
    """`x, u -> (A, B)`, the Jacobians of the RK4 step of `f`.

    Scalar (SX) code of the whole step up to `SCALAR_JACOBIAN_MAX_NX` states; above, the NMPC's own stage
    linearisation (`transcription.stage_jacobian`: the Jacobian of `f` once, the RK4 chain rule as scalar
    code), whose generated code stays small on a 7-DoF arm.
    """
    from etmpc_gym.mpc.symbolic import compact_rk4_step
    from etmpc_gym.mpc.transcription import stage_jacobian

    nx, nu = f.numel_in(0), f.numel_in(1)
    x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    if nx <= SCALAR_JACOBIAN_MAX_NX:
        x_next = compact_rk4_step(f, dt)(x, u)
        jac = ca.Function("plan_jac", [x, u], [ca.jacobian(x_next, x), ca.jacobian(x_next, u)])
        return jac.expand()
    _, jac_xu = stage_jacobian(f, dt)(x, u)
    return ca.Function("plan_jac", [x, u], [jac_xu[:, :nx], jac_xu[:, nx:]])


def _analysis_function(
    step_jacobians: ca.Function,
    n: int,
    Q: np.ndarray,
    R: np.ndarray,
    P: np.ndarray,
    x_goal: np.ndarray,
    u_goal: np.ndarray,
    parametric: bool = False,
) -> ca.Function:
    """`(X (nx, N+1), U (nu, N))` -> the open-loop and feedback bounds, `||A_l||_F`, gains (see `OUTPUTS`).

    With `parametric`, three more inputs replace the constants: `X_ref (nx, N+1)`, `U_ref (nu, N)` (the
    stage cost's reference per stage) and `P (nx, nx)`.

    The Jacobians are `step_jacobians` (`_step_jacobians`) mapped over the plan; one step of the backward
    passes is a flat SX function (scalar code) called `N` times, so the generated code stays small on a
    7-DoF arm.
    """
    nx, nu = step_jacobians.numel_in(0), step_jacobians.numel_in(1)
    jac = step_jacobians.map(n, "serial")
    backward = _backward_step(nx, nu, Q, R, x_goal, u_goal, parametric)
    X, U = ca.MX.sym("X", nx, n + 1), ca.MX.sym("U", nu, n)
    A_all, B_all = jac(X[:, :n], U)
    if parametric:
        X_ref, U_ref = ca.MX.sym("X_ref", nx, n + 1), ca.MX.sym("U_ref", nu, n)
        P_in = ca.MX.sym("P", nx, nx)
        P_dm, goal = P_in, X_ref[:, n]
    else:
        P_dm, goal = ca.DM(P), ca.DM(x_goal)
    lam = lam_fb = 2 * ca.mtimes(P_dm, X[:, n] - goal)
    W = W_fb = 2 * P_dm
    S = P_dm
    terminal_curvature = ca.norm_fro(2 * P_dm) if parametric else ca.DM(float(np.linalg.norm(2 * P)))
    columns: dict[str, list] = {name: [] for name in OUTPUTS}
    for name, value in (
        ("sensitivity", ca.norm_2(lam)),
        ("curvature", terminal_curvature),
        ("grad_stage", ca.norm_2(lam)),
        ("sensitivity_fb", ca.norm_2(lam)),
        ("curvature_fb", terminal_curvature),
    ):
        columns[name].append(value)
    for i in range(n - 1, -1, -1):
        A = A_all[:, i * nx : (i + 1) * nx]
        B = B_all[:, i * nu : (i + 1) * nu]
        refs = (X_ref[:, i], U_ref[:, i]) if parametric else ()
        lam, W, S, K, lam_fb, W_fb, *norms = backward(X[:, i], U[:, i], A, B, lam, W, S, lam_fb, W_fb, *refs)
        columns["K"].append(K)
        for name, value in zip(OUTPUTS[:-1], norms, strict=True):  # the backward step's norms, in order
            columns[name].append(value)
    outputs = [ca.horzcat(*reversed(columns[name])) for name in OUTPUTS]
    if parametric:
        return ca.Function(
            "etmpc_plan_analysis_p",
            [X, U, X_ref, U_ref, P_in],
            outputs,
            ["X", "U", "X_ref", "U_ref", "P"],
            list(OUTPUTS),
        )
    return ca.Function("etmpc_plan_analysis", [X, U], outputs, ["X", "U"], list(OUTPUTS))


#: The largest state dimension whose RK4 step the analysis differentiates as one piece of scalar code.
#: Measured, N = 20, compiled at -O1: on the 2-link arm (nx = 4) the analysis then takes 0.25-0.31x the
#: time of CasADi's AD of the compact MX step (about 20 against 68 us) and compiles in under a second; on
#: UR5 (nx = 12) 0.46-0.59x, but that code takes about 45 s to compile, so larger arms use the NMPC's
#: stage linearisation instead.
SCALAR_JACOBIAN_MAX_NX = 8
#: Outputs of the analysis function: the open-loop costate and curvature norms (`m = 0..N`), the stage
#: gradient norms (`0..N`), `||A_l||_F` (`0..N-1`), the same under the feedback hold, and the gains.
OUTPUTS = (
    "sensitivity",
    "curvature",
    "grad_stage",
    "A_norm",
    "sensitivity_fb",
    "curvature_fb",
    "A_norm_fb",
    "K",
)


def _backward_step(
    nx: int,
    nu: int,
    Q: np.ndarray,
    R: np.ndarray,
    x_goal: np.ndarray,
    u_goal: np.ndarray,
    parametric: bool = False,
) -> ca.Function:
    """One step of the adjoint, Gauss-Newton and Riccati passes, open loop and under the plan's feedback.

    With `parametric`, the stage's references `x_ref`, `u_ref` are two more (last) inputs.
    """
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    A, B = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, nu)
    lam_next, W_next, S_next = ca.SX.sym("lam", nx), ca.SX.sym("W", nx, nx), ca.SX.sym("S", nx, nx)
    lam_fb_next, W_fb_next = ca.SX.sym("lam_fb", nx), ca.SX.sym("W_fb", nx, nx)
    refs = [ca.SX.sym("x_ref", nx), ca.SX.sym("u_ref", nu)] if parametric else []
    x_goal_s, u_goal_s = (refs[0], refs[1]) if parametric else (ca.DM(x_goal), ca.DM(u_goal))
    Q, R = ca.DM(Q), ca.DM(R)
    grad = 2 * ca.mtimes(Q, x - x_goal_s)
    lam = grad + ca.mtimes(A.T, lam_next)
    W = 2 * Q + ca.mtimes([A.T, W_next, A])
    SB = ca.mtimes(S_next, B)
    K = -ca.solve(R + ca.mtimes(B.T, SB), ca.mtimes(SB.T, A))
    A_cl = A + ca.mtimes(B, K)
    S = Q + ca.mtimes([A.T, S_next, A_cl])
    S = (S + S.T) / 2
    # Under the hold u = u* + K (x - xhat) the tail cost's gradient and Gauss-Newton curvature follow the
    # closed-loop Jacobian A + B K, and the stage cost's input term enters through K.
    grad_u = 2 * ca.mtimes(R, u - u_goal_s)
    lam_fb = grad + ca.mtimes(K.T, grad_u) + ca.mtimes(A_cl.T, lam_fb_next)
    W_fb = 2 * (Q + ca.mtimes([K.T, R, K])) + ca.mtimes([A_cl.T, W_fb_next, A_cl])
    return ca.Function(
        "plan_backward_step",
        [x, u, A, B, lam_next, W_next, S_next, lam_fb_next, W_fb_next, *refs],
        # ||W||_F >= lambda_max(W) for W >= 0; ||A||_F >= ||A||_2.
        [
            lam,
            W,
            S,
            K,
            lam_fb,
            W_fb,
            ca.norm_2(lam),
            ca.norm_fro(W),
            ca.norm_2(grad),
            ca.norm_fro(A),
            ca.norm_2(lam_fb),
            ca.norm_fro(W_fb),
            ca.norm_fro(A_cl),
        ],
    )
