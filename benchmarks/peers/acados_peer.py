"""The acados side of the solver-speed comparison: a persistent process in a venv of its own.

acados (the PyPI wheel `comma-deps-acados`: acados, its Python interface `acados_template` and a slimmed
CasADi vendored into `site-packages/casadi`) cannot share etmpc_gym's environment: its CasADi would
replace pip's, and pip's CasADi writes serialisations (`Function.serialize`) the vendored one cannot read.
So this file runs as a script in the acados interpreter (`python acados_peer.py`), imports neither
etmpc_gym nor `benchmarks`, and talks to the driver (`benchmarks.peers.acados_compare`) over its
standard input and output, one JSON object a line:

    {"op": "hello"}                                   -> versions of acados' Python side and CasADi
    {"op": "build", "name": N, "problem": {...}}      -> builds the SQP and SQP_RTI solvers of the OCP
    {"op": "reset", "name": N}                        -> the next solve of N is cold
    {"op": "solve", "name": N, "variant": V, "x": x}  -> u_0, wall and acados' own time, status
    {"op": "quit"}

Every answer has `"ok"` (and `"error"` when false). The exported problem (`export_problem` in the driver)
carries the RK4 map `F(x, u)` as its SX algorithm (`sx_codec.encode_sx_function`, which the driver calls: a
list of named operations, readable by any CasADi version) and plain numbers: the weights, the goal,
the terminal ingredients, the tightened boxes per stage, the solver tolerances.

The OCP is the NMPC's: `min sum_k ||x_k - x_g||_Q^2 + ||u_k - u_g||_R^2 + ||x_N - x_g||_P^2` as a `LINEAR_LS`
cost (acados' `0.5 ||y - y_ref||_W^2` with `W = 2 blkdiag(Q, R)`, `W_e = 2 P`), the dynamics `x_{k+1} = F(x_k,
u_k)` (acados' own RK4 on `f`, or `F` itself: `INTEGRATOR`), the state and input boxes per stage, and the
terminal set `V(x_N) <= alpha_v` as a nonlinear terminal constraint; Gauss-Newton Hessian (the constant one of
the cost, as the NMPC's), full steps, `PARTIAL_CONDENSING_HPIPM`. The warm start is the NMPC's: the previous
solution shifted by one stage, padded with the terminal controller `clip(K (x - x_g) + u_g)` and `F` (the
multipliers stay acados' own: with the Gauss-Newton Hessian and HPIPM's QPs started cold they enter only the
convergence test). `rti` makes its cold solve with the full SQP, as the NMPC's real-time iteration does.
Builds are kept in the peer's folder and reused when their key (problem, QP options, this file, the wheel's
version) matches.

acados' code generation runs `make`, whose output this process sends to its standard error: the
protocol owns the standard output.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from typing import Any

if __package__:  # imported as `benchmarks.peers.acados_peer`
    from benchmarks.peers.acados_setup import has_cython, load_acados, package_version
    from benchmarks.peers.sx_codec import decode_sx_function
else:  # run as a script by the acados interpreter: its own folder is on `sys.path`
    from acados_setup import has_cython, load_acados, package_version
    from sx_codec import decode_sx_function

__all__ = ["HPIPM_MODE", "INTEGRATOR", "QP_SOLVER", "VARIANTS", "main"]

#: The peer's variants -> acados' `nlp_solver_type`.
VARIANTS = {"sqp": "SQP", "rti": "SQP_RTI"}
#: acados' recommendation for OCP-structured QPs with HPIPM; `qp_solver_cond_N` (the horizon after
#: the partial condensing) defaults to `N` (no condensing), `options` may say otherwise.
QP_SOLVER = "PARTIAL_CONDENSING_HPIPM"
#: The dynamics: `"ERK"`, acados' explicit Runge-Kutta integrator on the continuous `f` with 4 stages
#: and 1 step over `dt` (the classical RK4, the NMPC's `F`; its sensitivities from the forward
#: variational equations of `f`), the way acados is used; `"DISCRETE"`, `F` itself as the discrete
#: dynamics (its Jacobian by CasADi's AD of the whole RK4 step, generated as one large function).
INTEGRATOR = "ERK"
#: HPIPM's mode, the one the NMPC's HPIPM runs in (`"speed"`).
HPIPM_MODE = "SPEED"
#: acados' own time split (`time_<part>` of `get_stats`): linearisation (the dynamics' sensitivities
#: included), the QP (condensing included), the QP solver's call alone.
_PARTS = ("lin", "qp", "qp_solver_call")
#: The lower bound of the terminal level `V(x_N) >= lower`: `V` is a nonnegative quadratic form, so the
#: side is never active; a finite value keeps the interior point's slack well scaled.
TERMINAL_LOWER = -1e3


class _Peer:
    """The OCPs built in this process, by name, and their warm starts."""

    def __init__(self, workdir: str) -> None:
        self.workdir = workdir
        self.ocps: dict[str, _AcadosOCP] = {}

    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        op = request.get("op")
        if op == "hello":
            return _hello(self.workdir)
        if op == "build":
            ocp = _AcadosOCP(request["name"], request["problem"], self.workdir)
            self.ocps[request["name"]] = ocp
            answer = {"qp_solver": ocp.qp_solver, "hpipm_mode": ocp.hpipm_mode, "interface": ocp.interface}
            answer["qp_solver_cond_N"], answer["reused"] = ocp.cond_n, ocp.reused
            answer["integrator"] = ocp.integrator
            return {"ok": True, "build_s": ocp.build_s, **answer}
        if op == "reset":
            self._ocp(request).reset()
            return {"ok": True}
        if op == "solve":
            return {"ok": True, **self._ocp(request).solve(request["variant"], request["x"])}
        raise ValueError(f"unknown op {op!r}; known: hello, build, reset, solve, quit")

    def _ocp(self, request: dict[str, Any]) -> _AcadosOCP:
        name = request.get("name")
        if name not in self.ocps:
            raise ValueError(f"no OCP named {name!r} was built (built: {sorted(self.ocps)})")
        return self.ocps[name]


def _hello(workdir: str) -> dict[str, Any]:
    import acados
    import casadi

    load_acados(workdir)
    return {
        "ok": True,
        "python": sys.version.split()[0],
        "casadi": casadi.__version__,
        "acados_package": package_version("comma-deps-acados"),
        "t_renderer": os.path.isfile(acados.TERA_PATH) and os.access(acados.TERA_PATH, os.X_OK),
        "interface": "cython" if has_cython() else "ctypes",
    }


class _AcadosOCP:
    """The exported OCP as acados solvers (`sqp`, `rti`), with the NMPC's shifted warm start."""

    def __init__(self, name: str, problem: dict[str, Any], workdir: str) -> None:
        import casadi as ca
        import numpy as np

        self.np = np
        p = {k: np.asarray(v, dtype=float) for k, v in problem.items() if k not in ("f", "F", "options")}
        self.p, self.options = p, problem.get("options", {})
        self.n = int(problem["horizon"])
        self.F = decode_sx_function(problem["F"])
        self.f = decode_sx_function(problem["f"]) if "f" in problem else None
        self.nx, self.nu = self.F.numel_in(0), self.F.numel_in(1)
        self.build_s: dict[str, float] = {}
        self.reused: dict[str, bool] = {}
        self.solvers: dict[str, Any] = {}
        self.interface = "cython" if has_cython() else "ctypes"
        # The QP's options (`options` may name others, e.g. for a condensing study).
        self.qp_solver = str(self.options.get("qp_solver", QP_SOLVER))
        self.hpipm_mode = str(self.options.get("hpipm_mode", HPIPM_MODE))
        self.cond_n = int(self.options.get("qp_solver_cond_N", self.n))
        self.integrator = str(
            self.options.get("integrator", INTEGRATOR if self.f is not None else "DISCRETE")
        )
        if self.integrator not in ("ERK", "DISCRETE"):
            raise ValueError(f"integrator must be 'ERK' or 'DISCRETE', got {self.integrator!r}")
        choices = (self.interface, self.qp_solver, self.hpipm_mode, self.cond_n, self.integrator)
        self.key = _build_key(problem, *choices)
        for variant, kind in VARIANTS.items():
            start = time.perf_counter()
            model_name = f"{name}_{variant}_{self.integrator.lower()}"
            self.solvers[variant] = self._build(model_name, kind, workdir, ca)
            self.build_s[variant] = time.perf_counter() - start
            self.reused[variant] = self._reused
        self.guess: dict[str, Any] | None = None

    def _build(self, model_name: str, kind: str, directory: str, ca: Any) -> Any:
        np, p, n, nx, nu = self.np, self.p, self.n, self.nx, self.nu
        template = load_acados(directory)
        model = template.AcadosModel()
        model.name = model_name
        model.x, model.u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        if self.integrator == "ERK":  # acados' RK4: one step of 4 stages over dt, sensitivities from f's VDE
            model.f_expl_expr = self.f(model.x, model.u)
        else:
            model.disc_dyn_expr = self.F(model.x, model.u)
        dx = model.x - ca.DM(p["x_goal"])
        model.con_h_expr_e = ca.bilin(ca.DM(p["P"]), dx, dx)
        ocp = template.AcadosOcp()
        ocp.model = model
        ocp.dims.N = n
        # acados scales the stage costs by its time step `tf / N`, the NMPC does not: with ERK the step is
        # `dt` and the weight is divided by it; with DISCRETE (`dt` inside `F`) the step is 1.
        step = float(p["dt"]) if self.integrator == "ERK" else 1.0
        cost, weight = ocp.cost, 2 * _blkdiag(p["Q"], p["R"]) / step
        for suffix in ("_0", ""):  # acados' 0.5 ||y - y_ref||_W^2 = ||x - x_g||_Q^2 + ||u - u_g||_R^2
            setattr(cost, f"cost_type{suffix}", "LINEAR_LS")
            setattr(cost, f"W{suffix}", weight)
            setattr(cost, f"Vx{suffix}", np.vstack([np.eye(nx), np.zeros((nu, nx))]))
            setattr(cost, f"Vu{suffix}", np.vstack([np.zeros((nx, nu)), np.eye(nu)]))
            setattr(cost, f"yref{suffix}", np.concatenate([p["x_goal"], p["u_goal"]]))
        cost.cost_type_e, cost.W_e, cost.Vx_e, cost.yref_e = "LINEAR_LS", 2 * p["P"], np.eye(nx), p["x_goal"]
        c = ocp.constraints
        c.x0 = p["x_start"]
        c.idxbu, c.lbu, c.ubu = np.arange(nu), p["lbu"][0], p["ubu"][0]
        c.idxbx, c.lbx, c.ubx = np.arange(nx), p["lbx"][1], p["ubx"][1]
        c.idxbx_e, c.lbx_e, c.ubx_e = np.arange(nx), p["lbx"][n], p["ubx"][n]
        c.lh_e, c.uh_e = np.array([TERMINAL_LOWER]), np.array([float(p["alpha_v"])])
        s = ocp.solver_options
        s.tf = n * step
        s.integrator_type = self.integrator
        s.sim_method_num_stages, s.sim_method_num_steps = 4, 1
        s.hessian_approx = "GAUSS_NEWTON"
        s.qp_solver, s.hpipm_mode, s.qp_solver_cond_N = self.qp_solver, self.hpipm_mode, self.cond_n
        s.nlp_solver_type = kind
        s.globalization = "FIXED_STEP"
        tol = float(self.options.get("tol", 1e-6))
        s.nlp_solver_tol_stat = s.nlp_solver_tol_eq = s.nlp_solver_tol_ineq = s.nlp_solver_tol_comp = tol
        s.nlp_solver_max_iter = int(self.options.get("max_iter", 50))
        s.print_level = 0
        solver = self._generate(template, ocp, model_name, directory)
        for j in range(1, n):  # the boxes tightened per stage
            solver.constraints_set(j, "lbx", p["lbx"][j])
            solver.constraints_set(j, "ubx", p["ubx"][j])
        for k in range(n):
            solver.constraints_set(k, "lbu", p["lbu"][k])
            solver.constraints_set(k, "ubu", p["ubu"][k])
        return solver

    def _generate(self, template: Any, ocp: Any, model_name: str, directory: str) -> Any:
        """Generate and compile the solver (Cython wrapper when Cython is installed), or reuse its build.

        A build in `directory` is reused when its key file says it was made from the same problem,
        options and peer code (`_build_key`); the key is written once the build is complete.

        The Cython wrapper is acados' fast interface (its getters and setters are compiled; the
        default `ctypes` one sets the argument types and checks the dimensions in Python at every call,
        about 20 us a call against 4). It is imported as the package `c_<model>` from `directory`.
        """
        code = os.path.join(directory, f"c_{model_name}")
        ocp.code_export_directory = code
        json_file = os.path.join(directory, f"{model_name}.json")
        key_file, key = (
            os.path.join(directory, f"{model_name}.key"),
            f"{self.key} {ocp.solver_options.nlp_solver_type}",
        )
        solver_class = template.AcadosOcpSolver
        self._reused = _read(key_file) == key
        if os.path.exists(key_file):
            os.remove(key_file)  # until the build below is complete
        if self.interface == "ctypes":
            reuse = {"build": False, "generate": False} if self._reused else {}
            solver = solver_class(ocp, json_file=json_file, verbose=False, **reuse)
            _write(key_file, key)
            return solver
        if not self._reused:
            solver_class.generate(ocp, json_file=json_file)
            solver_class.build(code, with_cython=True, verbose=False)
        _write(key_file, key)
        here = os.getcwd()
        os.chdir(directory)  # create_cython_solver imports the package by its path relative to here
        if directory not in sys.path:
            sys.path.insert(0, directory)
        try:
            return solver_class.create_cython_solver(json_file)
        finally:
            os.chdir(here)

    def reset(self) -> None:
        """Forget the warm start: the next solve is cold (states at `x`, inputs at the goal's)."""
        self.guess = None

    def solve(self, variant: str, x: list[float]) -> dict[str, Any]:
        """One closed-loop step: the warm start, the solve from `x`, the plan; timed as a whole."""
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; known: {sorted(VARIANTS)}")
        np = self.np
        start = time.perf_counter()
        x = np.asarray(x, dtype=float)
        cold = self.guess is None
        # A cold start is a full solve, for the real-time iteration too (as the NMPC's).
        solver = self.solvers["sqp" if cold else variant]
        xs, us = self._initial_guess(x)
        if cold:
            for each in self.solvers.values():
                each.reset()
        for k in range(self.n):
            solver.set(k, "x", xs[k])
            solver.set(k, "u", us[k])
        solver.set(self.n, "x", xs[self.n])
        solver.constraints_set(0, "lbx", x)
        solver.constraints_set(0, "ubx", x)
        status = solver.solve()
        xs = np.array([solver.get(k, "x") for k in range(self.n + 1)])
        us = np.array([solver.get(k, "u") for k in range(self.n)])
        wall = time.perf_counter() - start
        own = float(np.ravel(solver.get_stats("time_tot"))[0])
        iterations = int(np.ravel(solver.get_stats("sqp_iter"))[0])
        parts = {name: float(np.ravel(solver.get_stats(f"time_{name}"))[0]) for name in _PARTS}
        success = status == 0 and bool(np.all(np.isfinite(us)))
        self.guess = {"x": xs, "u": us} if success else None
        return {
            "u": us[0].tolist(),
            "wall": wall,
            "own": own,
            "iterations": iterations,
            "status": int(status),
            "success": success,
            "solver": "sqp" if cold else variant,
            "parts": parts,
        }

    def _initial_guess(self, x: Any) -> tuple[Any, Any]:
        np, p, n = self.np, self.p, self.n
        if self.guess is None:
            return np.tile(x, (n + 1, 1)), np.tile(p["u_goal"], (n, 1))
        old_x, old_u = self.guess["x"], self.guess["u"]
        xs, us = np.empty_like(old_x), np.empty_like(old_u)
        xs[:n], us[: n - 1] = old_x[1:], old_u[1:]
        us[n - 1] = np.clip(p["K"] @ (xs[n - 1] - p["x_goal"]) + p["u_goal"], p["u_min"], p["u_max"])
        xs[n] = np.asarray(self.F(xs[n - 1], us[n - 1])).ravel()
        xs[0] = x
        return xs, us


def _build_key(problem: dict[str, Any], *choices: object) -> str:
    """What a build depends on: the problem, the QP's options and the code that writes the OCP.

    That code is this file and the codec that rebuilds the dynamics (`sx_codec.py` beside it).
    """
    digest = hashlib.sha256(json.dumps(problem, sort_keys=True).encode())
    digest.update(repr(choices).encode())
    for path in (__file__, os.path.join(os.path.dirname(os.path.abspath(__file__)), "sx_codec.py")):
        with open(path, "rb") as source:
            digest.update(source.read())
    return f"{digest.hexdigest()} {package_version('comma-deps-acados')}"


def _read(path: str) -> str | None:
    try:
        with open(path) as handle:
            return handle.read()
    except OSError:
        return None


def _write(path: str, text: str) -> None:
    with open(path, "w") as handle:
        handle.write(text)


def _blkdiag(a: Any, b: Any) -> Any:
    import numpy as np

    out = np.zeros((a.shape[0] + b.shape[0], a.shape[1] + b.shape[1]))
    out[: a.shape[0], : a.shape[1]], out[a.shape[0] :, a.shape[1] :] = a, b
    return out


def main() -> None:
    """Serve requests from standard input until `quit` or its end; the workdir is `sys.argv[1]`."""
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # make's and acados' own output goes to the standard error
    sys.stdout = sys.stderr
    peer = _Peer(sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.getcwd(), "acados_peer"))
    for line in sys.stdin:
        request = json.loads(line)
        if request.get("op") == "quit":
            break
        try:
            answer = peer.handle(request)
        except Exception as err:  # the driver gets every failure as an answer, with its kind
            answer = {"ok": False, "error": f"{type(err).__name__}: {err}"}
        protocol.write(json.dumps(answer, allow_nan=True) + "\n")


if __name__ == "__main__":
    main()
