"""The OCP solver (acados' "OCP solver"): the NLP's solvers, the warm start, and one solve -> `Plan`.

`OCPSolver(problem, settings, terminal, ...)` transcribes the OCP (`etmpc_gym.mpc.transcription`), builds
its solvers (`etmpc_gym.mpc.backends`: the compiled full-step SQP, the real-time iteration, the
interpreted retry with a line search) and solves from a measured state, warm-started from the previous
solution shifted by the steps elapsed, primal and dual (padded with the local controller). A solve that
fails is retried: a failed real-time step with a full solve, a failed full-step SQP with a line search. A
failed solve never raises: `Plan.success` is `False` and `Plan.status` says why.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.backends import compiled_linearisation, make_rti, make_solver
from etmpc_gym.mpc.compiled import BufferedFunction
from etmpc_gym.mpc.deadline import Deadline
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.transcription import transcribe

__all__ = ["OCPSolver", "Plan"]

_LOG = logging.getLogger(__name__)

# sqpmethod statuses that still leave a usable iterate when it is feasible (checked in `solve`): at a
# converged point the step can shrink below its floor.
_ACCEPTABLE = ("Search_Direction_Becomes_Too_Small",)


@dataclass(frozen=True, eq=False)
class Plan:
    """The result of one solve.

    Attributes:
        u: Planned inputs `u*(k+i | k)`, shape `(N, nu)`.
        x: Predicted states `xhat(k+i | k)`, shape `(N + 1, nx)`; `x[0]` is the measured state.
        cost: Optimal cost `J_N*` (NaN if the solve failed before producing an iterate).
        success: Whether the solver converged (a real-time iteration counts as converged when its QP
            was solved).
        status: The solver's return status, or the reason of a failure.
        iterations: Solver iterations.
        wall_time: Wall time of the `solve` call in seconds (Python overhead included).
        solver_time: The solver's own time in seconds.
    """

    u: np.ndarray
    x: np.ndarray
    cost: float
    success: bool
    status: str
    iterations: int
    wall_time: float
    solver_time: float

    @property
    def horizon(self) -> int:
        """Number of planned inputs `N`."""
        return int(self.u.shape[0])


class OCPSolver:
    """The NLP of the OCP, its solvers and the warm start.

    Args:
        problem: The OCP (dynamics, weights, goal, state box).
        settings: The settings (horizon, backend, QP solver, tolerances, RTI, compile, parametric).
        terminal: Terminal ingredients of the design (`P`, `alpha_v`).
        state_radii: Per-coordinate shrink of `X` for every `x_j`, `(N + 1, nx)`.
        input_radii: Per-joint shrink of the input box for every `u_j`, `(N + 1, nu)`.
        u_lower: Lower corner of the input box before its tightening.
        u_upper: Its upper corner.
        local_control: `h(x)` clipped into U, which pads a shifted warm start.

    Attributes:
        bounds: The bounds (and the runtime parameter) written into the solvers at every solve; change
            its entries in place to move the goal or the terminal level.
        x_index: Indices of `x_0..x_N` in the NLP's variables, `(N + 1, nx)`.
        u_index: Indices of `u_0..u_{N-1}`, `(N, nu)`.
        u_guess: The inputs of a cold start, `(N, nu)`.
        solver: The main solver; `rti`: the real-time iteration (or `None`); `fallback`: the retry with
            a line search (`"sqp"` only, else `None`).
        build_log: What the compiled build did (`etmpc_gym.mpc.compiled`); empty when interpreted.
        build_time: Seconds spent building the solvers.
    """

    def __init__(
        self,
        problem: OCPProblem,
        settings: MPCSettings,
        terminal: Any,
        state_radii: np.ndarray,
        input_radii: np.ndarray,
        u_lower: np.ndarray,
        u_upper: np.ndarray,
        local_control: Callable[[np.ndarray], np.ndarray],
    ) -> None:
        s = settings
        self.problem, self.settings, self._local_control = problem, settings, local_control
        tr = transcribe(problem, s, terminal, state_radii, input_radii, u_lower, u_upper)
        self.x_index, self.u_index, self.bounds = tr.x_index, tr.u_index, tr.bounds
        self._n_w, self._n_g, self._cost_fn = tr.n_w, tr.n_g, tr.objective
        self.u_guess = np.tile(problem.u_goal, (s.horizon, 1))
        start = time.perf_counter()
        tr = compiled_linearisation(tr, s)
        #: The wall-time limit of a solve (`MPCSettings.max_solve_time`), armed by every `solve`.
        self.deadline = None
        if s.max_solve_time is not None:
            n_p = int(tr.nlp["p"].numel()) if "p" in tr.nlp else 0
            self.deadline = Deadline(s.max_solve_time, (tr.n_w, tr.n_g, n_p))
        deadline = self.deadline
        self.solver, self.build_log = make_solver(tr, problem, s, terminal.P, s.max_iter, True, deadline)
        self.rti = make_rti(tr, problem, s, terminal.P) if s.real_time_iteration else None
        # Full steps (no line search) make warm solves one iteration long; when that fails, the same
        # problem is retried with a line search (interpreted: it is rarely needed).
        self.fallback = None
        if s.backend == "sqp":
            self.fallback = make_solver(tr, problem, s, terminal.P, s.max_iter, False, deadline)[0]
        self.build_time = time.perf_counter() - start
        # The warm start (the last successful solve's iterate and multipliers) and the initial guess
        # live in arrays allocated once: a warm solve shifts and copies slices of them (the stage
        # layout makes a shift by `k` stages a shift of the flat vectors), no fancy indexing.
        self._has_warm = False
        self._warm = {"w": np.zeros(tr.n_w), "lam_x": np.zeros(tr.n_w), "lam_g": np.zeros(tr.n_g)}
        # The guess is written straight into the inputs of the solver that a warm solve calls first
        # (the real-time iteration, else the full SQP), which then need no copy; the retries copy it.
        first = self.rti if self.rti is not None else self.solver
        self._guess = {name: first.inputs[name] for name in ("x0", "lam_x0", "lam_g0")}
        # x_0 is the first block of w (`x_index[0]`): a slice writes it without an index array.
        self._x0 = slice(0, problem.nx)
        # The prediction map through its buffer: a plain call with numpy arguments converts each of
        # them (about 0.1 ms apiece), which cost as much as the rest of a warm solve's padding.
        self._pad_step = BufferedFunction(_pad_function(problem.F, s))
        self._pad_names = (tuple(problem.F.name_in()), tuple(problem.F.name_out()[:1]))
        self._relaxed: dict[str, np.ndarray] | None = None
        #: Failed solves by final status, and attempts whose functions evaluated to NaN (CasADi's own
        #: warning lines are off; each failure is logged at DEBUG by `etmpc_gym.mpc.solver` instead).
        self.failures: Counter[str] = Counter()
        self.nan_evaluations = 0

    def reset(self) -> None:
        """Forget the warm start (the next solve is cold)."""
        self._has_warm = False

    def warm_start(self) -> dict[str, np.ndarray] | None:
        """A copy of the warm start (`w`, `lam_x`, `lam_g` of the last good solve), `None` if none."""
        if not self._has_warm:
            return None
        return {key: value.copy() for key, value in self._warm.items()}

    def set_warm_start(self, warm: dict[str, np.ndarray] | None) -> None:
        """Make `warm` (from `warm_start()` of this solver's problem; `None`: none) the next solve's start.

        Raises:
            ValueError: Arrays of other keys or shapes than `warm_start()`'s.
        """
        if warm is None:
            self._has_warm = False
            return
        kept = self._warm
        if set(warm) != set(kept) or any(np.shape(warm[k]) != v.shape for k, v in kept.items()):
            shapes = {k: v.shape for k, v in kept.items()}
            raise ValueError(f"warm must be a mapping of arrays of shapes {shapes} (from warm_start())")
        for key, value in kept.items():
            np.copyto(value, warm[key])
        self._has_warm = True

    def start_from(self, states: np.ndarray, inputs: np.ndarray) -> None:
        """Make a given plan the warm start: primal `states` `(N + 1, nx)` and `inputs` `(N, nu)`, duals 0.

        The next `solve(x, shift=k)` starts from it shifted by `k` stages (`k = 0`: as it is, its `x_0`
        replaced by the measurement), like from a solve's own iterate.

        Raises:
            ValueError: Arrays that are not of these shapes, or not finite.
        """
        n, nx, nu = self.settings.horizon, self.problem.nx, self.problem.nu
        states, inputs = np.asarray(states, dtype=float), np.asarray(inputs, dtype=float)
        if states.shape != (n + 1, nx) or inputs.shape != (n, nu):
            raise ValueError(
                f"states must be ({n + 1}, {nx}) and inputs ({n}, {nu}), got {states.shape}, {inputs.shape}"
            )
        if not (np.isfinite(states).all() and np.isfinite(inputs).all()):
            raise ValueError("states and inputs must be finite")
        kept = self._warm
        kept["w"][self.x_index] = states
        kept["w"][self.u_index] = inputs
        kept["lam_x"].fill(0.0)
        kept["lam_g"].fill(0.0)
        self._has_warm = True

    def solve(self, x: np.ndarray, *, shift: int = 1, warm_start: bool = True, relaxed: bool = False) -> Plan:
        """Solve the OCP from the measured state `x` (see `RobustNMPC.solve`)."""
        start = time.perf_counter()
        bounds = self.relaxed_bounds() if relaxed else self.bounds
        x = np.asarray(x, dtype=float)
        nx = self.problem.nx
        if x.shape != (nx,):
            raise ValueError(f"x must have shape ({nx},), got {x.shape}")
        if not np.isfinite(x).all():
            return self._failed(x, "non-finite state", start)
        warm = warm_start and self._has_warm
        guess = self._initial_guess(x, shift if warm else None)
        solver = self.rti if (self.rti is not None and warm) else self.solver
        x0_index = self._x0
        deadline = self.deadline
        if deadline is not None:
            deadline.start()
        try:
            stats, solver_time = solver.solve(guess, bounds, x0_index, x)
            success, status = self._judge(solver, stats, bounds)
            if not success and solver is self.rti and not _expired(deadline):  # the step failed: a full solve
                stats, more = self.solver.solve(guess, bounds, x0_index, x)
                solver_time += more
                solver = self.solver
                success, status = self._judge(solver, stats, bounds)
            retry = not success and self.fallback is not None and solver is not self.rti
            if retry and not _expired(deadline):
                stats, more = self.fallback.solve(guess, bounds, x0_index, x)
                solver_time += more
                solver = self.fallback
                success, status = self._judge(solver, stats, bounds)
        except RuntimeError as err:  # CasADi raises on evaluation errors (e.g. NaN in the dynamics)
            _reraise_interrupt(err)
            return self._failed(x, f"solver error: {err}", start)
        if not success and deadline is not None and deadline.hit:
            status = deadline.status(status)
        out = solver.outputs
        w = out["x"]
        if not np.isfinite(w).all():
            return self._failed(x, f"non-finite iterate ({status})", start)
        self._has_warm = success
        if not success:
            self.failures[status] += 1
            _LOG.debug("solve failed: %s", status)
        if success:
            kept = self._warm
            np.copyto(kept["w"], w)
            np.copyto(kept["lam_x"], out["lam_x"])
            np.copyto(kept["lam_g"], out["lam_g"])
        x_plan = w[self.x_index]
        x_plan[0] = x
        return Plan(
            u=w[self.u_index],
            x=x_plan,
            cost=float(out["f"][0]),
            success=success,
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            wall_time=time.perf_counter() - start,
            solver_time=solver_time,
        )

    def objective(self, plan: Plan) -> float:
        """`J_N` of a plan (its own inputs and predicted states)."""
        w = np.empty(self._n_w)
        w[self.x_index] = plan.x
        w[self.u_index] = plan.u
        return float(self._cost_fn(w, self.bounds.get("p", [])))

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The tightened state boxes `X_j`, `j = 0..N` (`X` itself at `j = 0`), `(N + 1, nx)` each."""
        lower = self.bounds["lbx"][self.x_index].copy()
        upper = self.bounds["ubx"][self.x_index].copy()
        lower[0], upper[0] = self.problem.x_min, self.problem.x_max
        return lower, upper

    def relaxed_bounds(self) -> dict[str, np.ndarray]:
        """The bounds of the recovery problem: `X` and `U` untightened, no terminal constraint.

        It keeps the runtime parameter (goal, reference, `P`) of `bounds`; the terminal cost stays. From
        a state in `X` it is feasible whenever some input sequence in `U` keeps the prediction in `X`
        for `N` steps (for a manipulator near rest, braking does), which the tightened OCP with its
        terminal set need not be (a short horizon, a large disturbance bound).
        """
        if self._relaxed is None:
            p, n = self.problem, self.settings.horizon
            lbx, ubx = self.bounds["lbx"].copy(), self.bounds["ubx"].copy()
            lbx[self.x_index[1:]] = np.tile(p.x_min, (n, 1))
            ubx[self.x_index[1:]] = np.tile(p.x_max, (n, 1))
            lbx[self.u_index] = np.tile(p.u_min, (n, 1))
            ubx[self.u_index] = np.tile(p.u_max, (n, 1))
            ubg = self.bounds["ubg"].copy()
            if self.settings.terminal == "set":
                ubg[-1] = np.inf
            self._relaxed = {"lbx": lbx, "ubx": ubx, "lbg": self.bounds["lbg"], "ubg": ubg}
        relaxed = dict(self._relaxed)
        if "p" in self.bounds:
            relaxed["p"] = self.bounds["p"]
        return relaxed

    def _judge(self, solver: Any, stats: dict[str, Any], bounds: dict[str, np.ndarray]) -> tuple[bool, str]:
        status = str(stats.get("return_status", "unknown"))
        if stats.get("unified_return_status") == "SOLVER_RET_NAN":
            self.nan_evaluations += 1
            _LOG.debug("solve attempt: NaN in the NLP's functions (%s)", status)
        success = bool(stats.get("success", False))
        if solver is self.rti:
            return success, status  # the step's QP solved: its iterate is the plan
        if not success and self.settings.backend == "sqp" and status in _ACCEPTABLE:
            success = self._feasible(solver.outputs["g"], solver.outputs["x"], bounds)
        return success, status

    def _feasible(self, g: np.ndarray, w: np.ndarray, b: dict[str, np.ndarray], tol: float = 1e-6) -> bool:
        inside = (w >= b["lbx"] - tol) & (w <= b["ubx"] + tol)
        inside[self.x_index[0]] = True  # fixed to the measurement at every solve
        return bool(np.all(g >= b["lbg"] - tol) and np.all(g <= b["ubg"] + tol) and np.all(inside))

    def _failed(self, x: np.ndarray, reason: str, start: float) -> Plan:
        n = self.settings.horizon
        self._has_warm = False
        self.failures[reason] += 1
        _LOG.debug("solve failed: %s", reason)
        return Plan(
            u=self.u_guess.copy(),
            x=np.tile(x, (n + 1, 1)),
            cost=math.nan,
            success=False,
            status=reason,
            iterations=0,
            wall_time=time.perf_counter() - start,
            solver_time=0.0,
        )

    def _initial_guess(self, x: np.ndarray, shift: int | None) -> dict[str, np.ndarray]:
        """The guess of a solve from `x`, in the arrays of `_guess`: cold (`shift=None`) or warm.

        Warm: the last solution shifted `shift` stages earlier, primal and dual; the primal's free tail
        is padded with the local controller along the prediction map, the multipliers' keeps the old
        values. `w` is stage-major (`x_k, u_k`, then `x_N`), so that the shift is one of the flat vector.
        """
        n, nx, nu = self.settings.horizon, self.problem.nx, self.problem.nu
        guess = self._guess
        w, lam_x, lam_g = guess["x0"], guess["lam_x0"], guess["lam_g0"]
        stride, n_w = nx + nu, self._n_w
        if shift is None:
            stages = w[: n * stride].reshape(n, stride)
            stages[:, :nx] = x
            stages[:, nx:] = self.u_guess
            w[n * stride :] = x
            lam_x.fill(0.0)
            lam_g.fill(0.0)
            return guess
        shift = int(min(max(shift, 0), n))
        old = self._warm
        cut = shift * stride
        w[: n_w - cut] = old["w"][cut:]
        step, ((x_in, u_in), (x_out,)) = self._pad_step, self._pad_names
        for k in range(n - shift, n):  # pad with the terminal controller
            x_k = w[k * stride : k * stride + nx]
            u_k = self._local_control(x_k)
            w[k * stride + nx : (k + 1) * stride] = u_k
            step.inputs[x_in][:] = x_k
            step.inputs[u_in][:] = u_k
            step()
            w[(k + 1) * stride : (k + 1) * stride + nx] = step.outputs[x_out]
        w[:nx] = x
        _shift_into(lam_x, old["lam_x"], cut)
        gaps = n * nx
        _shift_into(lam_g[:gaps], old["lam_g"][:gaps], shift * nx)
        lam_g[gaps:] = old["lam_g"][gaps:]
        return guess


def _expired(deadline: Deadline | None) -> bool:
    """Whether the solve's time limit (if any) has passed: no retry starts after it."""
    return deadline is not None and deadline.expired()


def _reraise_interrupt(err: RuntimeError) -> None:
    """Raise `KeyboardInterrupt` if CasADi's error is an interrupt (Ctrl-C during a solve), else return.

    CasADi checks for Ctrl-C inside its solvers and turns it into a `RuntimeError` whose message names
    `KeyboardInterrupt`; taken as a failed solve it would be swallowed and the loop would go on.
    """
    if "KeyboardInterrupt" in str(err):
        raise KeyboardInterrupt(str(err).strip().splitlines()[-1] if str(err).strip() else "") from err


def _shift_into(out: np.ndarray, lam: np.ndarray, cut: int) -> None:
    """`out` = the multipliers `lam` shifted `cut` entries earlier (the last `cut` keep their old values)."""
    size = len(lam)
    out[: size - cut] = lam[cut:]
    out[size - cut :] = lam[size - cut :]


def _pad_function(F: ca.Function, settings: MPCSettings) -> ca.Function:
    """`F` for the padding of a warm start: compiled (`linearisation_flags`) when `settings.compile`.

    Interpreted, the step (RK4 over the rigid-body dynamics) took 27 us on UR5 and 57 us on Panda of
    every warm solve, a fifth of its Python overhead; compiled, a few microseconds. Cached like the
    other compiled functions; its values agree with `F`'s to round-off.
    """
    if not settings.compile:
        return F
    from etmpc_gym.mpc.compiled import COMPILE_FLAGS, compiled_function

    sym = ca.SX if F.is_a("SXFunction") else ca.MX
    x, u = sym.sym("x", F.sparsity_in(0)), sym.sym("u", F.sparsity_in(1))
    names = (F.name_in(), F.name_out()[:1])
    pad = ca.Function("ocp_pad_step", [x, u], [F.call([x, u])[0]], *names)
    return compiled_function(pad, settings.compiler_flags(), fallback_flags=COMPILE_FLAGS)
