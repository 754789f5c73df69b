"""The OCP written as an NLP: multiple shooting over the horizon, its bounds and its Gauss-Newton Hessian.

`transcribe` turns the problem (`etmpc_gym.mpc.problem.OCPProblem`) and its robust design (the terminal
weight and level, the tightened boxes) into the NLP the solvers of `etmpc_gym.mpc.solver` take:

    min  sum_{k<N} (x_k - x_ref(k))' Q (x_k - x_ref(k)) + (u_k - u_ref(k))' R (u_k - u_ref(k))
         + (x_N - x_ref(N))' P (x_N - x_ref(N))
    s.t. x_{k+1} - F(x_k, u_k) = 0,   V(x_N) <= alpha_v (terminal="set"),   lbx <= w <= ubx,

and, when the feedback tube's design keeps the plan's inputs in a gravity-relative band (its terminal
ingredients carry an `etmpc_gym.mpc.tube_band.InputBand`), `|u_k - g(q_k)| <= h - s r_k` for `k < N`: rows
of `g` between the gaps and the terminal level. The variables are interleaved, `w = x_0, u_0, x_1, ...,
x_N`, and `x_0` is fixed by its bounds at every solve. `F` is one RK4 step
(`etmpc_gym.mpc.symbolic.compact_rk4_step`) mapped `N` times. The reference is the goal (constants of
the NLP), or with `MPCSettings(parametric=True)` the runtime parameter `p = [x_ref(0..N), u_ref(0..N-1),
vec(P)]` (`task_parameter`).

The linearisation of the NLP (`Transcription.linearisation`: `f`, `grad f`, `g`, `jac g` at a point, the
`nlp_jac_fg` of sqpmethod and the first half of a real-time iteration) comes, with the default
`MPCSettings(linearisation="stage")`, from the Jacobian of one stage (`stage_jacobian`) mapped over the
horizon and placed into the gap rows; with `"nlp"` from CasADi's AD of the whole constraint vector.

`gauss_newton_hessian` is the constant Hessian of the quadratic cost (sqpmethod's `hess_lag`),
`qp_options` the options of its QP solver (the stage structure for hpipm), `rollout_function` the compiled
nominal rollout of a plan.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.symbolic import compact_rk4_step, rk4_step

__all__ = [
    "Transcription",
    "gauss_newton_hessian",
    "qp_options",
    "rollout_function",
    "stage_jacobian",
    "task_parameter",
    "transcribe",
]


@dataclass(frozen=True, eq=False)
class Transcription:
    """The NLP of the OCP and the layout of its variables.

    Attributes:
        nlp: The `nlpsol` problem: `x` (`w`), `f`, `g` and, when parametric, `p`.
        objective: `J(w, p)`, the cost of a point (`p` empty unless parametric).
        x_index: Indices of `x_0..x_N` in `w`, `(N + 1, nx)`.
        u_index: Indices of `u_0..u_{N-1}` in `w`, `(N, nu)`.
        n_w: Number of variables.
        n_g: Number of constraints (the gaps, then the terminal level when `terminal="set"`).
        bounds: `lbx`, `ubx`, `lbg`, `ubg` (and `p` when parametric), written into the solvers at every
            solve; the entries are updated in place by a goal or reference change.
        linearisation: `(w, p) -> f, grad_f_x, g, jac_g_x`, sqpmethod's `nlp_jac_fg`, assembled from the
            stage Jacobians (`MPCSettings.linearisation == "stage"`); `None` with `"nlp"` or the
            `"ipopt"` backend, where the solvers take CasADi's AD of `g`.
    """

    nlp: dict[str, Any]
    objective: ca.Function
    x_index: np.ndarray
    u_index: np.ndarray
    n_w: int
    n_g: int
    bounds: dict[str, np.ndarray]
    linearisation: ca.Function | None = None


def task_parameter(x_ref: np.ndarray, u_ref: np.ndarray, P: np.ndarray) -> np.ndarray:
    """`p = [x_ref(0..N), u_ref(0..N-1), vec(P)]` (column-major, as the NLP reshapes it)."""
    return np.concatenate([np.ravel(x_ref), np.ravel(u_ref), np.ravel(P, order="F")])


def transcribe(
    problem: OCPProblem,
    settings: MPCSettings,
    terminal: Any,
    state_radii: np.ndarray,
    input_radii: np.ndarray,
    u_lower: np.ndarray,
    u_upper: np.ndarray,
) -> Transcription:
    """The multiple-shooting NLP of the OCP (module docstring).

    Args:
        problem: The OCP (its continuous dynamics `f`, weights, goal and state box).
        settings: The settings (`horizon`, `dt`, `terminal`, `parametric`).
        terminal: Terminal ingredients: the weight `P` and the level `alpha_v` of the terminal set (and,
            as `etmpc_gym.mpc.tube_band.BandedTerminal`, the input band the plan's inputs are kept in).
        state_radii: Per-coordinate shrink of `X` for every `x_j`, `(N + 1, nx)`.
        input_radii: Per-joint shrink of the input box for every `u_j`, `(N + 1, nu)`.
        u_lower: Lower corner of the input box before its tightening.
        u_upper: Its upper corner.
    """
    s = settings
    nx, nu, n = problem.nx, problem.nu, s.horizon
    stride = nx + nu
    n_w = n * stride + nx
    w = ca.MX.sym("w", n_w)
    stages = ca.reshape(w[: n * stride], stride, n)
    xs, us, x_n = stages[:nx, :], stages[nx:, :], w[n * stride :]
    # One RK4 step written once and mapped over the horizon, on a dynamics function whose
    # derivatives come from its own (small) Jacobian: compact generated code, fast to compile.
    step = compact_rk4_step(problem.f, s.dt)
    gaps = ca.horzcat(xs[:, 1:], x_n) - step.map(n, "serial")(xs, us)
    if s.parametric:
        # p = [x_ref(0..N), u_ref(0..N-1), vec(P)]: the task is a runtime input of the compiled NLP.
        p = ca.MX.sym("p", (n + 1) * nx + n * nu + nx * nx)
        x_ref = ca.reshape(p[: (n + 1) * nx], nx, n + 1)
        u_ref = ca.reshape(p[(n + 1) * nx : (n + 1) * nx + n * nu], nu, n)
        weight_n = ca.reshape(p[(n + 1) * nx + n * nu :], nx, nx)
        dx, du, dx_n = xs - x_ref[:, :n], us - u_ref, x_n - x_ref[:, n]
    else:
        p = ca.MX.sym("p", 0)
        dx = xs - ca.repmat(ca.DM(problem.x_goal), 1, n)
        du = us - ca.repmat(ca.DM(problem.u_goal), 1, n)
        dx_n = x_n - ca.DM(problem.x_goal)
        weight_n = ca.DM(terminal.P)
    objective = ca.sum2(ca.sum1(dx * ca.mtimes(ca.DM(problem.Q), dx)))
    objective += ca.sum2(ca.sum1(du * ca.mtimes(ca.DM(problem.R), du)))
    terminal_value = ca.bilin(weight_n, dx_n, dx_n)
    if s.terminal != "none":
        objective += terminal_value
    constraints = [ca.vec(gaps)]
    band = getattr(terminal, "input_band", None)
    if band is not None:
        if s.qp_solver == "hpipm" and s.backend == "sqp":
            raise ValueError(
                "the feedback tube's input band needs qp_solver='qrqp' (hpipm takes no input band rows)"
            )
        nq = band.gravity.numel_in(0)
        # u_k - g(q_k), stage by stage (column k of the (nu, N) matrix is stage k).
        band_rows = ca.vec(us - band.gravity.map(n, "serial")(xs[:nq, :]))
        constraints.append(band_rows)
    if s.terminal == "set":
        constraints.append(terminal_value)
    g = ca.vertcat(*constraints)
    nlp = {"x": w, "f": objective, "g": g}
    if s.parametric:
        nlp["p"] = p

    # Layout of w: stage k holds x_k then u_k; x_N last. x_0 is fixed by its bounds at every solve
    # (not by an equality constraint), which keeps the QP in the plain OCP shape.
    x_index = np.array([np.arange(nx) + k * stride for k in range(n + 1)])
    u_index = np.array([np.arange(nu) + nx + k * stride for k in range(n)])
    n_g = int(g.numel())
    lbw, ubw = np.full(n_w, -np.inf), np.full(n_w, np.inf)
    for j in range(1, n + 1):
        lbw[x_index[j]] = problem.x_min + state_radii[j]
        ubw[x_index[j]] = problem.x_max - state_radii[j]
    for k in range(n):
        lbw[u_index[k]] = u_lower + input_radii[k]
        ubw[u_index[k]] = u_upper - input_radii[k]
    lbg, ubg = np.zeros(n_g), np.zeros(n_g)
    if band is not None:
        lower, upper = band.bounds(n)
        rows = slice(n * nx, n * nx + n * nu)
        lbg[rows], ubg[rows] = lower.ravel(), upper.ravel()
    if s.terminal == "set":
        lbg[-1], ubg[-1] = -np.inf, terminal.alpha_v
    bounds = {"lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": ubg}
    if s.parametric:  # the runtime parameter is written into the solvers with the bounds
        bounds["p"] = task_parameter(
            np.tile(problem.x_goal, (n + 1, 1)), np.tile(problem.u_goal, (n, 1)), terminal.P
        )
    cost = ca.Function("J", [w, p], [objective])
    linearisation = None
    if s.linearisation == "stage" and s.backend == "sqp":  # ipopt differentiates the NLP itself
        gap_jac, gap_values = _gap_jacobian(stage_jacobian(problem.f, s.dt), xs, us, x_n, n_w)
        values, jac_rows = [ca.vec(gap_values)], [gap_jac]
        if band is not None:
            values.append(band_rows)
            jac_rows.append(ca.jacobian(band_rows, w))
        if s.terminal == "set":
            values.append(terminal_value)
            jac_rows.append(ca.jacobian(terminal_value, w))
        linearisation = ca.Function(
            # its own library, beside the NLP solver's `nmpc_*` (and the C symbol of the compiled one)
            "ocp_linearisation_p" if s.parametric else "ocp_linearisation",
            [w, p],
            [objective, ca.gradient(objective, w), ca.vertcat(*values), ca.vertcat(*jac_rows)],
            ["x", "p"],
            ["f", "grad_f_x", "g", "jac_g_x"],
        )
    return Transcription(nlp, cost, x_index, u_index, n_w, n_g, bounds, linearisation)


def stage_jacobian(f: ca.Function, dt: float) -> ca.Function:
    """`x, u -> F(x, u), [dF/dx, dF/du]`: the RK4 step of `compact_rk4_step(f, dt)` and its Jacobian.

    Written as four calls of one SX function `z = (x, u) -> f(z), df/dz` and one SX function of the RK4
    chain rule `dk_i/dz = df/dz(z_i) (dz_i/dz)` on their results, so that the generated code holds the
    Jacobian of `f` once and the chain rule as straight-line code with the structural zeros and ones of
    `dz_i/dz` folded. CasADi's AD of the MX step (`"nlp"`) instead pushes one seed direction per
    variable through the step's matrix products, each a generic sparse product at run time. On UR5
    (`N = 20`, all compiled at `-O1`) a linearisation takes about 0.65 ms this way against 1.3-1.8 ms
    (same values); `_dynamics_jacobian` and `MPCSettings.linearisation_flags` bring it to about 0.35 ms.
    """
    nx, nu = f.numel_in(0), f.numel_in(1)
    f_jac = _dynamics_jacobian(f)
    # The chain rule of the four stages: z_1 = (x, u), z_i = (x + c_i h k_{i-1}, u).
    x, ks = ca.SX.sym("x", nx), [ca.SX.sym(f"k{i}", nx) for i in range(1, 5)]
    jacs = [ca.SX.sym(f"j{i}", f_jac.sparsity_out(1)) for i in range(1, 5)]
    eye = ca.SX(ca.DM.eye(nx + nu))
    dx_dz, du_dz = eye[:nx, :], eye[nx:, :]
    sens = [jacs[0]]
    for jac, c in zip(jacs[1:], (dt / 2, dt / 2, dt), strict=True):
        sens.append(ca.mtimes(jac, ca.vertcat(dx_dz + c * sens[-1], du_dz)))
    x_next = x + dt / 6 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
    jac_next = dx_dz + dt / 6 * (sens[0] + 2 * sens[1] + 2 * sens[2] + sens[3])
    chain = ca.Function("nmpc_rk4_chain", [x, *ks, *jacs], [x_next, jac_next])
    x_mx, u_mx = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    k1, j1 = f_jac(ca.vertcat(x_mx, u_mx))
    k2, j2 = f_jac(ca.vertcat(x_mx + dt / 2 * k1, u_mx))
    k3, j3 = f_jac(ca.vertcat(x_mx + dt / 2 * k2, u_mx))
    k4, j4 = f_jac(ca.vertcat(x_mx + dt * k3, u_mx))
    x_next_mx, jac_mx = chain(x_mx, k1, k2, k3, k4, j1, j2, j3, j4)
    return ca.Function("nmpc_stage_jac", [x_mx, u_mx], [x_next_mx, jac_mx], ["x", "u"], ["x_next", "jac_xu"])


def _dynamics_jacobian(f: ca.Function) -> ca.Function:
    """`z = (x, u) -> f(z), df/dz` as one SX function: forward mode, common subexpressions merged.

    CasADi's heuristic picks reverse mode here (`nx` outputs, `nx + nu` inputs); forcing forward mode
    (`ad_weight = 0`) and eliminating common subexpressions (`cse`) gives about 30 % fewer operations,
    and a linearisation 25-30 % faster with a smaller library that compiles faster in less memory, on
    UR5 and Panda (the Jacobians agree to round-off).
    """
    nx, nu = f.numel_in(0), f.numel_in(1)
    z = ca.SX.sym("z", nx + nu)
    forward = ca.Function("f_z", [z], [f(z[:nx], z[nx:])], {"ad_weight": 0, "ad_weight_sp": 0})
    xdot = forward(z)
    jac = forward.jacobian()(z, xdot)
    return ca.Function("nmpc_f_jac", [z], [xdot, jac], ["z"], ["xdot", "jac"], {"cse": True})


def _gap_jacobian(stage: ca.Function, xs: ca.MX, us: ca.MX, x_n: ca.MX, n_w: int) -> tuple[ca.MX, ca.MX]:
    """The gaps' Jacobian `d(x_{k+1} - F(x_k, u_k))/dw` from `stage` mapped over the horizon, and the gaps.

    Row block `k` holds `-[dF/dx dF/du]` on the columns of `(x_k, u_k)` and `+I` on those of `x_{k+1}`,
    with the sparsity CasADi's AD of the gaps gives (the QP solvers are built on it).
    """
    nx, n = xs.size1(), xs.size2()
    stride = nx + us.size1()
    x_next, jacs = stage.map(n, "serial")(xs, us)
    rows = []
    for k in range(n):
        blocks = [ca.MX(nx, k * stride), -jacs[:, k * stride : (k + 1) * stride], ca.MX.eye(nx)]
        if n_w > (k + 1) * stride + nx:
            blocks.append(ca.MX(nx, n_w - (k + 1) * stride - nx))
        rows.append(ca.horzcat(*blocks))
    return ca.vertcat(*rows), ca.horzcat(xs[:, 1:], x_n) - x_next


def gauss_newton_hessian(
    nlp: dict[str, Any], problem: OCPProblem, settings: MPCSettings, P: np.ndarray
) -> ca.Function:
    """Constant Hessian of the quadratic objective, as sqpmethod's `hess_lag` (full, symmetric).

    The terminal block is `2 P` (`P` the terminal weight; read from the runtime parameter when
    parametric, a dense block).
    """
    nx, n = problem.nx, settings.horizon
    blocks = []
    for _ in range(n):
        blocks += [2 * problem.Q, 2 * problem.R]
    p = ca.SX.sym("p", nlp["p"].numel() if "p" in nlp else 0)
    if "p" in nlp:
        last = 2 * ca.reshape(p[p.numel() - nx * nx :], nx, nx)
        if settings.terminal == "none":
            last = ca.SX(nx, nx)
        stages = ca.sparsify(ca.diagcat(*[ca.DM(block) for block in blocks]))
        hessian = ca.diagcat(ca.SX(stages), last)
    else:
        blocks.append(2 * P if settings.terminal != "none" else np.zeros((nx, nx)))
        hessian = ca.SX(ca.sparsify(ca.diagcat(*[ca.DM(block) for block in blocks])))
    w = ca.SX.sym("w", nlp["x"].numel())
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", nlp["g"].numel())
    return ca.Function(
        "nlp_hess_l",
        [w, p, lam_f, lam_g],
        [lam_f * hessian],
        ["x", "p", "lam_f", "lam_g"],
        ["hess_gamma_x_x"],
    )


#: The iteration limit of one `qrqp` QP. A warm QP needs a handful of active-set changes and a cold one
#: fewer than 100 on the built-in arms (trajectories with 100 equal those with qrqp's default 1000,
#: bitwise); an infeasible QP used all 1000 at every SQP iteration, so that one failed UR5 solve took
#: about 19 s (0.6 s at 100) before the step's fallback could act.
QRQP_MAX_ITER = 200


def qp_options(settings: MPCSettings, nx: int, nu: int, hpipm_mode: str = "speed") -> dict[str, Any]:
    """Options of the QP solver `settings.qp_solver` (for `sqpmethod`'s `qpsol_options` and `conic`).

    hpipm gets the stage structure of the interleaved NLP explicitly: `N` stages of `nx` states and
    `nu` inputs, then the terminal state (`nu_N = 0`); the gap rows `x_{k+1} - F(x_k, u_k)` are its
    dynamics (their `+I` block on `x_{k+1}` is read from the Jacobian), and the only general
    constraint is the terminal set's `V(x_N) <= alpha_v` on the last stage (`ng_N = 1`). `x_0` stays
    a stage-0 state fixed by equal bounds, as the NLP has it. `hpipm_mode` is hpipm's mode
    (`etmpc_gym.mpc.settings.HPIPM_MODES`; the real-time iteration takes `MPCSettings.rti_hpipm_mode`).
    """
    n = settings.horizon
    if settings.qp_solver == "hpipm":
        return {
            "N": n,
            "nx": [nx] * (n + 1),
            "nu": [nu] * n + [0],
            "ng": [0] * n + [1 if settings.terminal == "set" else 0],
            "hpipm": {"mode": hpipm_mode},
            "error_on_fail": False,
        }
    return {
        "max_iter": QRQP_MAX_ITER,
        "print_iter": False,
        "print_header": False,
        "print_info": False,
        "error_on_fail": False,
    }


def rollout_function(f: ca.Function, dt: float, horizon: int, substeps: int, compile: bool) -> Any:
    """`x, u (N nu) -> x_next (N nx)`: the RK4 step over `dt / substeps`, accumulated over the horizon.

    Returns:
        A `BufferedFunction`, compiled to C (cached on disk) when `compile` and a compiler is available.
    """
    from etmpc_gym.mpc.compiled import BufferedFunction, compiled_function

    nx, nu, n = f.numel_in(0), f.numel_in(1), horizon
    step = rk4_step(f, dt, substeps=substeps, name=f"nmpc_F{substeps}")
    x = ca.MX.sym("x", nx)
    u = ca.MX.sym("u", nu * n)  # row-major (N, nu): u_0, u_1, ...
    states = step.mapaccum("rollout", n)(x, ca.reshape(u, nu, n))
    # The name is the C symbol of the compiled library; the cache key is the generated source.
    rollout = ca.Function(f"nmpc_rollout_{substeps}", [x, u], [ca.vec(states)], ["x", "u"], ["x_next"])
    return BufferedFunction(compiled_function(rollout) if compile else rollout)
