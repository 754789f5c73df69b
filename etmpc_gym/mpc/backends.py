"""The NLP solvers behind `etmpc_gym.mpc.solver.OCPSolver`, all called through CasADi's buffer interface.

- `make_solver`: CasADi's `sqpmethod` with the constant Gauss-Newton Hessian and full steps (compiled to C
  and cached on disk when `MPCSettings.compile`; `fast=False` is the interpreted retry with a line search),
  or `ipopt` (the reference);
- `make_rti`: the real-time iteration (`_RealTimeIteration`), one Gauss-Newton step in one compiled call.

Both take the inputs of an `nlpsol` (`x0`, `lam_x0`, `lam_g0`, `lbx`, `ubx`, `lbg`, `ubg`, `p`) and return
its outputs, and `solve(guess, bounds, x0_index, x0)` writes them, fixes `x_0` to the measured state and
returns the stats and the seconds the call took.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.compiled import BufferedFunction
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.transcription import Transcription, gauss_newton_hessian, qp_options

__all__ = ["compiled_linearisation", "make_rti", "make_solver"]


def _call_from(
    fun: BufferedFunction,
    guess: dict[str, np.ndarray],
    bounds: dict[str, np.ndarray],
    x0_index: np.ndarray | slice,
    x0: np.ndarray,
) -> float:
    """Write the guess and the bounds (with `x_0` fixed to `x0`) into `fun`'s inputs, call it; the seconds."""
    inputs = fun.inputs
    for values in (guess, bounds):
        for name, value in values.items():
            if inputs[name] is not value:  # the guess may have been written into them already
                np.copyto(inputs[name], value)
    inputs["lbx"][x0_index] = x0
    inputs["ubx"][x0_index] = x0
    start = time.perf_counter()
    fun()
    return time.perf_counter() - start


class _BufferedSolver(BufferedFunction):
    """An `nlpsol` through the buffer interface (`BufferedFunction`), with the OCP's bounds and `x_0`."""

    def solve(
        self,
        guess: dict[str, np.ndarray],
        bounds: dict[str, np.ndarray],
        x0_index: np.ndarray | slice,
        x0: np.ndarray,
    ) -> tuple[dict[str, Any], float]:
        """Solve with the initial guess and bounds (`x_0` fixed to `x0`); return stats and seconds."""
        elapsed = _call_from(self, guess, bounds, x0_index, x0)
        return self.buffer.stats(), elapsed


class _RealTimeIteration(BufferedFunction):
    """One full Gauss-Newton SQP step from the warm start: one linearisation, one QP, no convergence check.

    `sqpmethod` with `max_iter = 1` linearises twice (before the step, and after it to report the
    convergence measures), which made a real-time iteration cost as much as a warm full solve (that
    converges after one step too). Here one CasADi function takes the inputs of an `nlpsol` (`x0`,
    `lam_x0`, `lam_g0`, `lbx`, `ubx`, `lbg`, `ubg`) and returns its outputs: it linearises the NLP at
    `x0` (`g`, `grad f`, `jac g`, `f`: one compiled function), solves the QP for the step `dw` with the
    constant Gauss-Newton Hessian (`conic` with the solver of `MPCSettings.qp_solver`, warm-started with
    the multipliers), and returns `x0 + dw` with the QP's multipliers and the exact cost (`f` is
    quadratic: `f(w + dw) = f(w) + grad f' dw + dw' H dw / 2`). The QP is embedded in the function
    (called on its work vectors, as `sqpmethod` calls it) and the whole step goes through one buffer call.
    Its `g` output is the linearised `g + jac g dw`; its `ok` output judges the step by it (finite,
    within the bounds to `tol`, an input) since the QP's own status does not reach the buffer. The
    linearisation is `Transcription.linearisation` when given (the stage Jacobians, used as given:
    `compiled_linearisation` compiles it), else CasADi's AD of the NLP (compiled here when `compile`).
    """

    def __init__(
        self,
        nlp: dict[str, Any],
        hessian: ca.DM | ca.Function,
        qp_solver: str,
        qp_options: dict[str, Any],
        compile: bool,
        tol: float,
        linearisation: ca.Function | None = None,
    ) -> None:
        w, g = nlp["x"], nlp["g"]
        parametric = "p" in nlp
        p = nlp["p"] if parametric else ca.MX.sym("p", 0)
        if linearisation is None:  # CasADi's AD of the NLP, compiled here (a given one comes compiled)
            linearisation = _ad_linearisation(nlp, p)
            if compile:
                from etmpc_gym.mpc.compiled import compiled_function

                linearisation = compiled_function(linearisation)
        jac_sparsity = linearisation.sparsity_out("jac_g_x")
        # A parametric NLP's Hessian is the function of p of `_gauss_newton_hessian` (the 2 P block).
        h_sparsity = hessian.sparsity_out(0) if parametric else hessian.sparsity()
        qp = ca.conic("nmpc_rti_qp", qp_solver, {"h": h_sparsity, "a": jac_sparsity}, qp_options)
        names = ("x0", "lam_x0", "lam_g0", "lbx", "ubx", "lbg", "ubg") + (("p",) if parametric else ())
        n_w, n_g = int(w.numel()), int(g.numel())
        sizes = {"lam_g0": n_g, "lbg": n_g, "ubg": n_g, "p": int(p.numel())}
        args = {name: ca.MX.sym(name, sizes.get(name, n_w)) for name in names}
        w0 = args["x0"]
        p0 = args["p"] if parametric else ca.MX(0, 1)
        f0, grad, g0, jac_value = linearisation(w0, p0)
        h_value = hessian(w0, p0, 1.0, ca.MX.zeros(n_g)) if parametric else ca.MX(hessian)
        sol = qp(
            h=h_value,
            g=grad,
            a=jac_value,
            lba=args["lbg"] - g0,
            uba=args["ubg"] - g0,
            lbx=args["lbx"] - w0,
            ubx=args["ubx"] - w0,
            x0=ca.MX.zeros(n_w),
            lam_x0=args["lam_x0"],
            lam_a0=args["lam_g0"],
        )
        step = sol["x"]
        outputs = {
            "x": w0 + step,
            "f": f0 + sol["cost"],
            "g": g0 + ca.mtimes(jac_value, step),
            "lam_x": sol["lam_x"],
            "lam_g": sol["lam_a"],
        }
        # The step's check, in the call: within the bounds to `tol` (an input, so that it can change),
        # finite, with finite multipliers; one 0/1 output instead of a dozen numpy reductions after it.
        names += ("tol",)
        args["tol"] = ca.MX.sym("tol")
        outputs["ok"] = _usable_step(outputs, args)
        super().__init__(
            ca.Function("nmpc_rti", [args[n] for n in names], list(outputs.values()), names, list(outputs))
        )
        self.tol = tol

    @property
    def tol(self) -> float:
        """How far (absolute) the step may leave its bounds and still count as a solved step."""
        return float(self.inputs["tol"][0])

    @tol.setter
    def tol(self, value: float) -> None:
        self.inputs["tol"][0] = value

    def solve(
        self,
        guess: dict[str, np.ndarray],
        bounds: dict[str, np.ndarray],
        x0_index: np.ndarray | slice,
        x0: np.ndarray,
    ) -> tuple[dict[str, Any], float]:
        """One step from `guess["x0"]` (with `x_0` fixed to `x0`); return a status and the seconds."""
        elapsed = _call_from(self, guess, bounds, x0_index, x0)
        ok = bool(self.outputs["ok"][0] == 1.0)
        status = "RTI_Step" if ok else "RTI_Step_Infeasible"
        return {"success": ok, "return_status": status, "iter_count": 1}, elapsed


def _usable_step(outputs: dict[str, ca.MX], args: dict[str, ca.MX]) -> ca.MX:
    """1 if the step's `x` and `g` lie within their bounds to `tol` and it and `lam_g` are finite, else 0.

    A comparison with NaN is false, and so is `|v| < inf` for an infinite `v`: a non-finite step gives 0
    (the minimum of the 0/1 comparisons; `mmin` of the values themselves would skip a NaN, and CasADi
    simplifies `v - v` to 0).
    """
    w, g, lam_g, tol = outputs["x"], outputs["g"], outputs["lam_g"], args["tol"]
    checks = [
        w >= args["lbx"] - tol,
        w <= args["ubx"] + tol,
        g >= args["lbg"] - tol,
        g <= args["ubg"] + tol,
        ca.fabs(w) < ca.inf,
        ca.fabs(lam_g) < ca.inf,
    ]
    return ca.mmin(ca.vertcat(*checks))


def compiled_linearisation(tr: Transcription, settings: MPCSettings) -> Transcription:
    """`tr` with its stage-wise linearisation compiled (`MPCSettings.compile`), once for all the solvers.

    sqpmethod takes it as `jac_fg`, and its generated code (`compiled_nlpsol`) leaves out a function
    given as an option: compiled on its own, the one library serves the full-step SQP, the real-time
    iteration and the interpreted retry alike. It is compiled with `MPCSettings.linearisation_flags`
    (`COMPILE_FLAGS` if the compiler rejects them).
    """
    if tr.linearisation is None or not settings.compile or settings.backend != "sqp":
        return tr
    from etmpc_gym.mpc.compiled import COMPILE_FLAGS, compiled_function

    flags = settings.compiler_flags()
    compiled = compiled_function(tr.linearisation, flags, fallback_flags=COMPILE_FLAGS)
    return dataclasses.replace(tr, linearisation=compiled)


def _ad_linearisation(nlp: dict[str, Any], p: ca.MX) -> ca.Function:
    """`(w, p) -> f, grad_f_x, g, jac_g_x` by CasADi's AD of the NLP (`MPCSettings.linearisation="nlp"`)."""
    w, f, g = nlp["x"], nlp["f"], nlp["g"]
    name = "nmpc_linearise_p" if "p" in nlp else "nmpc_linearise"
    outputs = [f, ca.gradient(f, w), g, ca.jacobian(g, w)]
    return ca.Function(name, [w, p], outputs, ["x", "p"], ["f", "grad_f_x", "g", "jac_g_x"])


def make_rti(
    tr: Transcription, problem: OCPProblem, settings: MPCSettings, P: np.ndarray
) -> _RealTimeIteration:
    """The real-time iteration: one Gauss-Newton SQP step, one linearisation and one QP."""
    hessian = gauss_newton_hessian(tr.nlp, problem, settings, P)
    if "p" not in tr.nlp:
        hessian = ca.DM(hessian(np.zeros(tr.n_w), [], 1.0, np.zeros(tr.n_g)))
    return _RealTimeIteration(
        tr.nlp,
        hessian,
        settings.qp_solver,
        qp_options(settings, problem.nx, problem.nu, settings.rti_hpipm_mode),
        settings.compile,
        10 * settings.tol,
        tr.linearisation,
    )


def make_solver(
    tr: Transcription,
    problem: OCPProblem,
    settings: MPCSettings,
    P: np.ndarray,
    max_iter: int,
    fast: bool,
    deadline: ca.Callback | None = None,
) -> tuple[_BufferedSolver, dict[str, Any]]:
    """The NLP solver of `settings.backend`, and the log of its compiled build (empty when interpreted).

    Args:
        tr: The NLP.
        problem: The OCP (its dimensions and weights, for the Hessian and the QP options).
        settings: The settings.
        P: The terminal weight (the Hessian's terminal block of a non-parametric NLP).
        max_iter: Iteration limit.
        fast: Full steps (`max_iter_ls = 0`), compiled when `settings.compile`; else the interpreted
            retry with a line search.
        deadline: The solver's iteration callback that stops it at the wall-time limit
            (`etmpc_gym.mpc.deadline.Deadline`), or `None`.
    """
    s, nlp = settings, tr.nlp
    # CasADi prints a warning line for every function evaluation that gives NaN (hundreds per failed
    # episode); the solve's status reports the failure, and `OCPSolver` counts and logs it instead.
    limit = {"show_eval_warnings": False}
    if deadline is not None:
        limit["iteration_callback"] = deadline
    if s.backend == "ipopt":
        options = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": s.tol,
            "ipopt.max_iter": max_iter,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
            "print_time": False,
            "error_on_fail": False,
            **limit,
        }
        return _BufferedSolver(ca.nlpsol("nmpc", "ipopt", nlp, options)), {}
    options = {
        "qpsol": s.qp_solver,
        "qpsol_options": qp_options(s, problem.nx, problem.nu),
        "hess_lag": gauss_newton_hessian(nlp, problem, s, P),
        "max_iter": max_iter,
        "tol_pr": s.tol,
        "tol_du": s.tol,
        "min_step_size": 1e-12,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "print_time": False,
        "error_on_fail": False,
        **limit,
    }
    if tr.linearisation is not None:  # the stage Jacobians, instead of sqpmethod's AD of g
        options["jac_fg"] = tr.linearisation
    if not fast:
        return _BufferedSolver(ca.nlpsol("nmpc_ls", "sqpmethod", nlp, options)), {}
    options["max_iter_ls"] = 0
    if not s.compile:
        return _BufferedSolver(ca.nlpsol("nmpc", "sqpmethod", nlp, options)), {}
    from etmpc_gym.mpc.compiled import compiled_nlpsol

    solver, log = compiled_nlpsol("nmpc", "sqpmethod", nlp, options)
    return _BufferedSolver(solver), log
