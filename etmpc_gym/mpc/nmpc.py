"""The robust NMPC: the paper's discrete-time OCP (23) on the CasADi twin of the Pinocchio model.

`RobustNMPC(robot, settings).solve(x) -> Plan` solves

    min  sum_{k=0}^{N-1} L(x_k, u_k) + V(x_N)
    s.t. x_0 = x (the measured state),  x_{k+1} = F(x_k, u_k),
         x_j in X_j = X - B(r_j)  (j = 1..N),  u_k in U,  V(x_N) <= alpha_v  (terminal set X_f),

with `F` the same RK4 step the plant takes (`etmpc_gym.mpc.symbolic`), `L` the quadratic stage cost of the
environments (`etmpc_gym.cost`), `V` and `alpha_v` from `etmpc_gym.mpc.terminal`, and the tightening radii
`r_j` from the estimated Lipschitz constants (`etmpc_gym.mpc.constants`): discrete time
`r_j = gamma_d (L_fd^j - 1) / (L_fd - 1)` (the derived form of the paper's `B_j`, see docs/theory.md),
continuous
time `r_j = gamma(j dt)` of (5). A Pontryagin difference of a box and a Euclidean ball shrinks every bound by
the radius.

The problem is a multiple-shooting NLP with the variables interleaved `x_0, u_0, x_1, ..., x_N` and `x_0`
fixed by its bounds. The default backend is CasADi's `sqpmethod` with a constant Gauss-Newton Hessian
(the Hessian of the quadratic cost; the dynamics' curvature is ignored), full steps (a warm solve is one
step, then a linearisation that confirms convergence), warm-started from the previous solution shifted
by the steps elapsed, primal and dual; a solve that fails is retried with a line search.
Its QP solver is `qrqp` (dense
active-set, the reference) or `hpipm` (`MPCSettings.qp_solver`: the Riccati-structured interior point of
HPIPM on the stage structure, linear in `N`; same closed loop to rounding). With `real_time_iteration`, a
warm solve is one Gauss-Newton step: one linearisation and one QP in a single compiled call
(`_RealTimeIteration`), about half the work of a warm full solve (which linearises again to check
convergence); a step whose QP fails is replaced by a full solve. The horizon is one RK4 step mapped N
times, its NLP functions are compiled to C once and cached on disk (`etmpc_gym.mpc.compiled`), and the
solver is called through CasADi's buffer interface. Measured here (N = 20, warm median of the solver's
own time): 0.3 ms on the 2-link arm, 3-4 ms on UR5, 4-6 ms on Panda (`benchmarks/solver_speed.py`).
A failed solve never raises: `Plan.success` is `False` and `Plan.status` says why.

With `MPCSettings(parametric=True)` the task is a runtime parameter of the compiled NLP,
`p = [x_ref(0..N), u_ref(0..N-1), vec(P)]`: the stage cost is `L` on `x_k - x_ref(k)`, `u_k - u_ref(k)`,
the terminal cost and set are `(x_N - x_ref(N))' P (x_N - x_ref(N)) (<= alpha_v)`, and the Gauss-Newton
Hessian's terminal block is `2 P` from `p`. `set_goal` moves the goal (terminal ingredients per goal from
`etmpc_gym.mpc.terminal.GoalTerminalDesign`, a few milliseconds), `set_reference` writes a trajectory
over the horizon; neither rebuilds anything. The tightening radii and the Lipschitz constants stay those
designed at the robot's own goal.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.compiled import BufferedFunction
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.robots import Robot

__all__ = ["Plan", "RobustNMPC"]

logger = logging.getLogger(__name__)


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


class RobustNMPC:
    """Robust NMPC on a robot (see the module docstring).

    Args:
        robot: The robot (its model, limits and goal).
        settings: The settings; `None` for the defaults.
        **overrides: Fields of `MPCSettings` that replace those of `settings`.

    Attributes:
        robot: The robot.
        settings: The settings in force.
        cost: The stage cost (the environments' reward uses the same).
        f: CasADi `f(x, u)`, continuous dynamics.
        F: CasADi `F(x, u)`, one RK4 step over `dt` (the discrete plant's map).
        terminal: Terminal ingredients (`P`, `K`, `alpha`, `alpha_v`).
        constants: Estimated Lipschitz constants and the other constants of the paper.
        radii: Tightening radius of every predicted state `x_j`, `j = 0..N` (`r_0 = 0`), after the cap
            (Euclidean; with `tightening="feedback"` the radius of the tube in the feedback's `P`-norm).
        state_radii: Per-coordinate shrink of `X` for every `x_j`, `(N + 1, nx)`.
        input_radii: Per-joint shrink of the input box for every `u_j`, `(N + 1, nu)` (zero unless
            `tightening="feedback"`).
        u_lower: Lower corner of the OCP's input box before its tightening (`U`, or `U_R` of the feedback).
        u_upper: Its upper corner.
        ancillary: The ancillary feedback (`etmpc_gym.mpc.tube.AncillaryFeedback`) with
            `tightening="feedback"`, else `None`.
        robust_bound: The disturbance bound up to which robust feasibility is guaranteed (estimate).
    """

    def __init__(self, robot: Robot, settings: MPCSettings | None = None, **overrides: Any) -> None:
        settings = settings or MPCSettings()
        if overrides:
            settings = dataclasses.replace(settings, **overrides)
        self.robot = robot
        self.settings = settings
        self.cost = QuadraticCost.for_robot(robot, settings.Q, settings.R)
        self.f = continuous_dynamics(robot.model)
        self.F = rk4_step(self.f, settings.dt)
        self._design_constraints()
        # The goal the design above was made for (the per-goal design is calibrated on it).
        self._nominal_goal = (self.cost.x_goal, self.cost.u_goal)
        self._nominal_terminal = self.terminal
        self._u_guess = np.tile(self.cost.u_goal, (settings.horizon, 1))
        self._build()
        self._warm: dict[str, np.ndarray] | None = None
        self._rollouts: dict[int, BufferedFunction] = {}

    @classmethod
    def for_env(cls, env: Any, settings: MPCSettings | None = None, **overrides: Any) -> RobustNMPC:
        """Build the controller for an etmpc_gym environment: its robot, `dt`, time model and bound.

        Args:
            env: A `ManipulatorEnv` or any wrapper of one.
            settings: Base settings; the environment's `dt`, `time_model` and disturbance bound replace
                theirs unless given in `overrides`.
            **overrides: Fields of `MPCSettings`.
        """
        base = env.unwrapped
        fields = {
            "dt": base.dt,
            "time_model": base.time_model,
            "disturbance_bound": base.disturbance_bound,
            "disturbance_target": "state" if base.time_model == "continuous" else base.disturbance_target,
            "Q": base.cost.Q,
            "R": base.cost.R,
        }
        fields.update(overrides)
        return cls(base.robot, settings, **fields)

    # -- design: terminal set, constants, tightening ------------------------------------------------
    def _design_constraints(self) -> None:
        from etmpc_gym.mpc.constants import cached_constants
        from etmpc_gym.mpc.terminal import continuous_terminal, discrete_terminal

        s, robot, cost = self.settings, self.robot, self.cost
        box = (cost.Q, cost.R, cost.x_goal, cost.u_goal, robot.x_min, robot.x_max, robot.u_min, robot.u_max)
        common = {"samples": s.constants_samples, "seed": s.seed}
        terminal = discrete_terminal(self.F, *box, **common)
        continuous = s.time_model == "continuous"
        terminal_c = continuous_terminal(self.f, *box, dt=s.dt, **common) if continuous else None

        def compute() -> Any:
            return self._estimate(s.constants_region, terminal, terminal_c)

        terminal_for_constants = terminal
        constants = cached_constants(self._cache_key(), compute) if s.cache else compute()
        self.constants = constants
        self.terminal_continuous = terminal_c
        self._terminal_for_constants = (terminal_for_constants, terminal_c)
        self.ancillary = None
        self.u_lower, self.u_upper = robot.u_min.copy(), robot.u_max.copy()
        if s.tightening == "feedback":
            self._design_feedback(box, common)
            return
        radii = self._tightening(constants)
        if s.terminal != "none" and radii[-2] > 0:
            # Phi must lie in the tightened X_{N-1}: redo the terminal set inside it.
            terminal = discrete_terminal(self.F, *box, tightening=float(radii[-2]), **common)
        self.terminal = terminal
        self.radii = radii
        self.state_radii = np.outer(radii, np.ones(robot.nx))
        self.input_radii = np.zeros((s.horizon + 1, robot.nu))
        if s.time_model == "discrete":
            self.robust_bound = constants.robust_bound_discrete(terminal, s.horizon)
        else:
            self.robust_bound = constants.robust_bound_continuous(terminal_c, s.prediction_time)
        if s.robust and s.disturbance_bound > self.robust_bound:
            warnings.warn(
                f"disturbance bound {s.disturbance_bound:g} exceeds the estimated robust-feasibility bound "
                f"{self.robust_bound:.3g} of {robot.name} (N={s.horizon}, dt={s.dt}, L_fd="
                f"{constants.L_fd:.3g}): recursive feasibility is not guaranteed",
                GuaranteeWarning,
                stacklevel=3,
            )

    def _design_feedback(self, box: tuple, common: dict[str, Any]) -> None:
        """`tightening="feedback"`: ancillary feedback, tube radii, tightened sets, terminal set, bound.

        See `etmpc_gym.mpc.tube` and docs/theory.md, Section 10. The contraction rate is estimated twice:
        at the plan points, then with deviations sampled in the tube that first rate gives.
        """
        from etmpc_gym.mpc.terminal import discrete_terminal
        from etmpc_gym.mpc.tube import design_ancillary

        s, robot, cost = self.settings, self.robot, self.cost
        n, gamma = s.horizon, (s.disturbance_bound if s.robust else 0.0)
        disturbed = np.arange(robot.nx) if s.disturbance_target == "state" else np.arange(robot.nq, robot.nx)
        design = {
            "omega": s.feedback_omega,
            "zeta": s.feedback_damping,
            "input_fraction": np.asarray(s.feedback_input_fraction, dtype=float),
            "samples": s.constants_samples,
            "seed": s.seed,
            "safety_factor": s.safety_factor,
            "centre": cost.u_goal,  # U_R about the goal's gravity torque: symmetric feedback headroom
            "cache": s.cache,
        }
        args = (self.F, robot.nq, s.dt, robot.x_min, robot.x_max, robot.u_min, robot.u_max, disturbed)
        anc = design_ancillary(*args, tube_radius=0.0, **design)
        if gamma > 0:
            anc = design_ancillary(*args, tube_radius=anc.radius_limit(gamma), **design)
        self.ancillary = anc
        self.u_lower, self.u_upper = anc.u_lo.copy(), anc.u_hi.copy()
        if not np.all((anc.u_lo < cost.u_goal) & (cost.u_goal < anc.u_hi)):
            raise ValueError(
                f"the goal input {cost.u_goal} is outside the feedback's input region U_R [{anc.u_lo}, "
                f"{anc.u_hi}]: raise feedback_input_fraction"
            )
        state_radii = anc.state_tightening(gamma, n)
        input_radii = anc.input_tightening(gamma, n)
        goal = cost.x_goal
        state_cap = s.max_tightening * np.minimum(goal - robot.x_min, robot.x_max - goal)
        input_cap = s.max_tightening * np.minimum(cost.u_goal - anc.u_lo, anc.u_hi - cost.u_goal)
        # Largest disturbance whose tube (every N: the limit radius) keeps the goal inside the caps.
        unit = anc.radius_limit(1.0)
        fit = min(
            float(np.min(state_cap / (unit * anc.state_spread))),
            float(np.min(input_cap / np.maximum(unit * anc.input_spread, 1e-300))),
        )
        over = np.any(state_radii > state_cap) or np.any(input_radii > input_cap)
        if over:
            warnings.warn(
                f"the feedback tube at disturbance bound {gamma:g} exceeds {s.max_tightening:g} of the goal"
                f"'s margin (tube fits up to {fit:.3g}): radii capped; constraint satisfaction under the "
                "disturbance is no longer guaranteed",
                GuaranteeWarning,
                stacklevel=4,
            )
            state_radii = np.minimum(state_radii, state_cap)
            input_radii = np.minimum(input_radii, input_cap)
        terminal = discrete_terminal(
            self.F,
            *box[:6],
            anc.u_lo,
            anc.u_hi,
            tightening=state_radii[-1],
            input_tightening=input_radii[-1],
            **common,
        )
        self.terminal = terminal
        self.radii = anc.radii(gamma, n)
        self.state_radii, self.input_radii = state_radii, input_radii
        # The shifted candidate's state at N-1 lies within rho^(N-1) c_w (P-norm) of x_N in X_f; in V's
        # norm within c_PV times that; it is in Phi when sqrt(alpha_v) + that <= sqrt(alpha).
        P_inv_half = np.linalg.inv(np.linalg.cholesky(anc.P)).T
        c_pv = math.sqrt(float(np.linalg.eigvalsh(P_inv_half.T @ terminal.P @ P_inv_half).max()))
        gap = math.sqrt(terminal.alpha) - math.sqrt(terminal.alpha_v)
        terminal_bound = gap / (c_pv * anc.disturbance_gain * anc.rho ** (n - 1))
        self.robust_bound_terminal = terminal_bound
        self.robust_bound_fit = fit
        self.robust_bound = min(terminal_bound, fit)
        if s.robust and gamma > self.robust_bound and not over:
            warnings.warn(
                f"disturbance bound {gamma:g} exceeds the estimated robust-feasibility bound "
                f"{self.robust_bound:.3g} of {robot.name} (feedback tube, rho = {anc.rho:.4g}): recursive "
                "feasibility is not guaranteed",
                GuaranteeWarning,
                stacklevel=3,
            )

    def ancillary_gains(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The ancillary feedback's gains `K(z_l, v_l)` along a plan (`tightening="feedback"`).

        Args:
            x: The plan's states `(N + 1, nx)` (or `(N, nx)`).
            u: Its inputs `(N, nu)`.

        Returns:
            `(N, nu, nx)`: the applied input at plan index `l` is `u_l + K_l (x - z_l)`.

        Raises:
            ValueError: Without the feedback tightening.
        """
        if self.ancillary is None:
            raise ValueError("ancillary_gains needs MPCSettings(tightening='feedback')")
        return self.ancillary.gains(x, u)

    def _estimate(self, region: str, terminal: Any, terminal_c: Any) -> Any:
        from etmpc_gym.mpc.constants import estimate_constants

        s, robot, cost = self.settings, self.robot, self.cost
        box = (cost.Q, cost.R, cost.x_goal, cost.u_goal, robot.x_min, robot.x_max, robot.u_min, robot.u_max)
        return estimate_constants(
            self.f,
            self.F,
            *box,
            terminal,
            terminal_c,
            region=region,
            samples=s.constants_samples,
            safety_factor=s.safety_factor,
            seed=s.seed,
        )

    def constants_for(self, region: str) -> Any:
        """The paper's constants estimated over `region` (`"box"` or `"terminal"`), cached like `constants`.

        The NMPC's own `constants` (used by its tightening) are those of `settings.constants_region`; the
        triggering rules may ask for another region.
        """
        from etmpc_gym.mpc.constants import cached_constants

        if region == self.settings.constants_region:
            return self.constants
        terminal, terminal_c = self._terminal_for_constants

        def compute() -> Any:
            return self._estimate(region, terminal, terminal_c)

        key = {**self._cache_key(), "region": region}
        return cached_constants(key, compute) if self.settings.cache else compute()

    def _cache_key(self) -> dict[str, Any]:
        """Everything the constants depend on: the model's whole content, never its file name."""
        from etmpc_gym.cache import model_content

        s, robot = self.settings, self.robot
        return {
            "model": model_content(robot.model),
            "x_min": robot.x_min.tolist(),
            "x_max": robot.x_max.tolist(),
            "u_min": robot.u_min.tolist(),
            "u_max": robot.u_max.tolist(),
            "x_goal": self.cost.x_goal.tolist(),
            "u_goal": self.cost.u_goal.tolist(),
            "dt": s.dt,
            "Q": self.cost.Q.tolist(),
            "R": self.cost.R.tolist(),
            "time_model": s.time_model,
            "region": s.constants_region,
            "samples": s.constants_samples,
            "safety_factor": s.safety_factor,
            "seed": s.seed,
        }

    def _tightening(self, constants: Any) -> np.ndarray:
        s = self.settings
        n = s.horizon
        if not s.robust or s.disturbance_bound == 0:
            return np.zeros(n + 1)
        if s.time_model == "discrete":
            radii = np.asarray(constants.tightening_radii(s.disturbance_bound, n), dtype=float)
        else:
            radii = np.array([constants.gamma(j * s.dt, s.disturbance_bound) for j in range(n + 1)])
        goal = self.cost.x_goal
        margin = float(np.min(np.minimum(goal - self.robot.x_min, self.robot.x_max - goal)))
        cap = s.max_tightening * margin
        if np.any(~np.isfinite(radii) | (radii > cap)):
            first = int(np.argmax(~np.isfinite(radii) | (radii > cap)))
            warnings.warn(
                f"tightening radius exceeds {s.max_tightening:g} of the goal's margin to X from "
                f"step {first} on (r_{first} = {radii[first]:.3g}, L_fd = {constants.L_fd:.3g}): capped at "
                f"{cap:.3g}; constraint satisfaction under the disturbance is no longer guaranteed",
                GuaranteeWarning,
                stacklevel=4,
            )
            radii = np.where(np.isfinite(radii), np.minimum(radii, cap), cap)
        return radii

    # -- the NLP --------------------------------------------------------------------------------------
    def _build(self) -> None:
        s, robot, cost = self.settings, self.robot, self.cost
        nx, nu, n = robot.nx, robot.nu, s.horizon
        stride = nx + nu
        n_w = n * stride + nx
        w = ca.MX.sym("w", n_w)
        stages = ca.reshape(w[: n * stride], stride, n)
        xs, us, x_n = stages[:nx, :], stages[nx:, :], w[n * stride :]
        # One RK4 step written once and mapped over the horizon, on a dynamics function whose
        # derivatives come from its own (small) Jacobian: compact generated code, fast to compile.
        step = _chained_rk4(self.f, s.dt)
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
            dx = xs - ca.repmat(ca.DM(cost.x_goal), 1, n)
            du = us - ca.repmat(ca.DM(cost.u_goal), 1, n)
            dx_n = x_n - ca.DM(cost.x_goal)
            weight_n = ca.DM(self.terminal.P)
        objective = ca.sum2(ca.sum1(dx * ca.mtimes(ca.DM(cost.Q), dx)))
        objective += ca.sum2(ca.sum1(du * ca.mtimes(ca.DM(cost.R), du)))
        terminal_value = ca.bilin(weight_n, dx_n, dx_n)
        if s.terminal != "none":
            objective += terminal_value
        constraints = [ca.vec(gaps)]
        if s.terminal == "set":
            constraints.append(terminal_value)
        g = ca.vertcat(*constraints)
        nlp = {"x": w, "f": objective, "g": g}
        if s.parametric:
            nlp["p"] = p

        # Layout of w: stage k holds x_k then u_k; x_N last. x_0 is fixed by its bounds at every solve
        # (not by an equality constraint), which keeps the QP in the plain OCP shape.
        self._x_index = np.array([np.arange(nx) + k * stride for k in range(n + 1)])
        self._u_index = np.array([np.arange(nu) + nx + k * stride for k in range(n)])
        self._n_w = n_w
        self._n_g = int(g.numel())
        lbw, ubw = np.full(n_w, -np.inf), np.full(n_w, np.inf)
        for j in range(1, n + 1):
            lbw[self._x_index[j]] = robot.x_min + self.state_radii[j]
            ubw[self._x_index[j]] = robot.x_max - self.state_radii[j]
        for k in range(n):
            lbw[self._u_index[k]] = self.u_lower + self.input_radii[k]
            ubw[self._u_index[k]] = self.u_upper - self.input_radii[k]
        lbg, ubg = np.zeros(self._n_g), np.zeros(self._n_g)
        if s.terminal == "set":
            lbg[-1], ubg[-1] = -np.inf, self.terminal.alpha_v
        self._bounds = {"lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": ubg}
        if s.parametric:  # the runtime parameter is written into the solvers with the bounds
            self._bounds["p"] = self._parameter(
                np.tile(cost.x_goal, (n + 1, 1)), np.tile(cost.u_goal, (n, 1)), self.terminal.P
            )
            self._goal_design: Any = None

        start = time.perf_counter()
        self.build_log: dict[str, Any] = {}
        self._solver = self._make_solver(nlp, s.max_iter, fast=True)
        self._rti_solver = self._make_rti(nlp) if s.real_time_iteration else None
        # Full steps (no line search) make warm solves one iteration long; when that fails, the same
        # problem is retried with a line search (interpreted: it is rarely needed).
        self._fallback = self._make_solver(nlp, s.max_iter, fast=False) if s.backend == "sqp" else None
        self.build_time = time.perf_counter() - start
        self._cost_fn = ca.Function("J", [w, p], [objective])

    def _gauss_newton_hessian(self, nlp: dict[str, Any]) -> ca.Function:
        """Constant Hessian of the quadratic objective, as sqpmethod's `hess_lag` (full, symmetric)."""
        nx, n = self.robot.nx, self.settings.horizon
        blocks = []
        for _ in range(n):
            blocks += [2 * self.cost.Q, 2 * self.cost.R]
        p = ca.SX.sym("p", nlp["p"].numel() if "p" in nlp else 0)
        if "p" in nlp:  # the terminal block is 2 P, P read from the parameter (a dense block)
            last = 2 * ca.reshape(p[p.numel() - nx * nx :], nx, nx)
            if self.settings.terminal == "none":
                last = ca.SX(nx, nx)
            stages = ca.sparsify(ca.diagcat(*[ca.DM(block) for block in blocks]))
            hessian = ca.diagcat(ca.SX(stages), last)
        else:
            blocks.append(2 * self.terminal.P if self.settings.terminal != "none" else np.zeros((nx, nx)))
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

    def _make_rti(self, nlp: dict[str, Any]) -> _RealTimeIteration:
        """The real-time iteration: one Gauss-Newton SQP step, one linearisation and one QP."""
        hessian = self._gauss_newton_hessian(nlp)
        if "p" not in nlp:
            hessian = ca.DM(hessian(np.zeros(self._n_w), [], 1.0, np.zeros(self._n_g)))
        return _RealTimeIteration(
            nlp,
            hessian,
            self.settings.qp_solver,
            self._qp_options(),
            self.settings.compile,
            10 * self.settings.tol,
        )

    def _qp_options(self) -> dict[str, Any]:
        """Options of the QP solver `settings.qp_solver` (for `sqpmethod`'s `qpsol_options` and `conic`).

        hpipm gets the stage structure of the interleaved NLP explicitly: `N` stages of `nx` states and
        `nu` inputs, then the terminal state (`nu_N = 0`); the gap rows `x_{k+1} - F(x_k, u_k)` are its
        dynamics (their `+I` block on `x_{k+1}` is read from the Jacobian), and the only general
        constraint is the terminal set's `V(x_N) <= alpha_v` on the last stage (`ng_N = 1`). `x_0` stays
        a stage-0 state fixed by equal bounds, as the NLP has it.
        """
        s, nx, nu = self.settings, self.robot.nx, self.robot.nu
        n = s.horizon
        if s.qp_solver == "hpipm":
            return {
                "N": n,
                "nx": [nx] * (n + 1),
                "nu": [nu] * n + [0],
                "ng": [0] * n + [1 if s.terminal == "set" else 0],
                "hpipm": {"mode": "speed"},
                "error_on_fail": False,
            }
        return {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}

    def _make_solver(self, nlp: dict[str, Any], max_iter: int, fast: bool) -> _BufferedSolver:
        s = self.settings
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
            }
            return _BufferedSolver(ca.nlpsol("nmpc", "ipopt", nlp, options))
        options = {
            "qpsol": s.qp_solver,
            "qpsol_options": self._qp_options(),
            "hess_lag": self._gauss_newton_hessian(nlp),
            "max_iter": max_iter,
            "tol_pr": s.tol,
            "tol_du": s.tol,
            "min_step_size": 1e-12,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }
        if not fast:
            return _BufferedSolver(ca.nlpsol("nmpc_ls", "sqpmethod", nlp, options))
        options["max_iter_ls"] = 0
        if not s.compile:
            return _BufferedSolver(ca.nlpsol("nmpc", "sqpmethod", nlp, options))
        from etmpc_gym.mpc.compiled import compiled_nlpsol

        solver, log = compiled_nlpsol("nmpc", "sqpmethod", nlp, options)
        self.build_log = log
        return _BufferedSolver(solver)

    # -- solving --------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (the next solve is cold)."""
        self._warm = None

    def solve(self, x: np.ndarray, *, shift: int = 1, warm_start: bool = True) -> Plan:
        """Solve the OCP from the measured state `x`.

        Args:
            x: Measured state `[q, v]`, shape `(nx,)`.
            shift: Steps elapsed since the previous solve: the warm start is that solution shifted by
                `shift` stages (padded with the terminal controller).
            warm_start: Use the previous solution (if any); `False` for a cold start.

        Returns:
            The plan. Never raises on a solver failure: `success=False` and `status` says why.

        Raises:
            ValueError: If `x` has the wrong shape (a programming error, not a solver failure).
        """
        start = time.perf_counter()
        x = np.asarray(x, dtype=float)
        if x.shape != (self.robot.nx,):
            raise ValueError(f"x must have shape ({self.robot.nx},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            return self._failed(x, "non-finite state", start)
        warm = warm_start and self._warm is not None
        guess = self._initial_guess(x, shift if warm_start else None)
        solver = self._rti_solver if (self._rti_solver is not None and warm) else self._solver
        try:
            stats, solver_time = solver.solve(guess, self._bounds, self._x_index[0], x)
            success, status = self._judge(solver, stats)
            if not success and solver is self._rti_solver:  # the step's QP failed: a full solve
                stats, more = self._solver.solve(guess, self._bounds, self._x_index[0], x)
                solver_time += more
                solver = self._solver
                success, status = self._judge(solver, stats)
            if not success and self._fallback is not None and solver is not self._rti_solver:
                stats, more = self._fallback.solve(guess, self._bounds, self._x_index[0], x)
                solver_time += more
                solver = self._fallback
                success, status = self._judge(solver, stats)
        except RuntimeError as err:  # CasADi raises on evaluation errors (e.g. NaN in the dynamics)
            return self._failed(x, f"solver error: {err}", start)
        w = solver.outputs["x"].copy()
        if not np.all(np.isfinite(w)):
            return self._failed(x, f"non-finite iterate ({status})", start)
        if success:
            self._warm = {
                "w": w,
                "lam_x": solver.outputs["lam_x"].copy(),
                "lam_g": solver.outputs["lam_g"].copy(),
            }
        else:
            self._warm = None
        x_plan = w[self._x_index]
        x_plan[0] = x
        return Plan(
            u=w[self._u_index],
            x=x_plan,
            cost=float(solver.outputs["f"][0]),
            success=success,
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            wall_time=time.perf_counter() - start,
            solver_time=solver_time,
        )

    def _judge(self, solver: _BufferedSolver | _RealTimeIteration, stats: dict[str, Any]) -> tuple[bool, str]:
        status = str(stats.get("return_status", "unknown"))
        success = bool(stats.get("success", False))
        if solver is self._rti_solver:
            return success, status  # the step's QP solved: its iterate is the plan
        if not success and self.settings.backend == "sqp" and status in _ACCEPTABLE:
            success = self._feasible(solver.outputs["g"], solver.outputs["x"])
        return success, status

    def _feasible(self, g: np.ndarray, w: np.ndarray, tol: float = 1e-6) -> bool:
        b = self._bounds
        inside = (w >= b["lbx"] - tol) & (w <= b["ubx"] + tol)
        inside[self._x_index[0]] = True  # fixed to the measurement at every solve
        return bool(np.all(g >= b["lbg"] - tol) and np.all(g <= b["ubg"] + tol) and np.all(inside))

    def _failed(self, x: np.ndarray, reason: str, start: float) -> Plan:
        n = self.settings.horizon
        self._warm = None
        return Plan(
            u=self._u_guess.copy(),
            x=np.tile(x, (n + 1, 1)),
            cost=math.nan,
            success=False,
            status=reason,
            iterations=0,
            wall_time=time.perf_counter() - start,
            solver_time=0.0,
        )

    def _initial_guess(self, x: np.ndarray, shift: int | None) -> dict[str, np.ndarray]:
        n = self.settings.horizon
        if shift is None or self._warm is None:
            w = np.empty(self._n_w)
            w[self._x_index] = x
            w[self._u_index] = self._u_guess
            return {"x0": w, "lam_x0": np.zeros(self._n_w), "lam_g0": np.zeros(self._n_g)}
        shift = int(min(max(shift, 0), n))
        old = self._warm["w"]
        x_old, u_old = old[self._x_index], old[self._u_index]
        x_new = np.empty_like(x_old)
        u_new = np.empty_like(u_old)
        x_new[: n + 1 - shift] = x_old[shift:]
        u_new[: n - shift] = u_old[shift:]
        for k in range(n - shift, n):  # pad with the terminal controller
            u_new[k] = self.local_control(x_new[k])
            x_new[k + 1] = np.asarray(self.F(x_new[k], u_new[k])).ravel()
        x_new[0] = x
        w = np.empty(self._n_w)
        w[self._x_index] = x_new
        w[self._u_index] = u_new
        lam_x = self._shift_multipliers(self._warm["lam_x"], shift, self.robot.nx + self.robot.nu)
        n_gaps = n * self.robot.nx
        lam_g = self._warm["lam_g"].copy()
        lam_g[:n_gaps] = self._shift_multipliers(lam_g[:n_gaps], shift, self.robot.nx)
        return {"x0": w, "lam_x0": lam_x, "lam_g0": lam_g}

    @staticmethod
    def _shift_multipliers(lam: np.ndarray, shift: int, stride: int) -> np.ndarray:
        if shift == 0:
            return lam
        shifted = lam.copy()
        cut = shift * stride
        shifted[: len(lam) - cut] = lam[cut:]
        return shifted

    # -- helpers ----------------------------------------------------------------------------------------
    def local_control(self, x: np.ndarray) -> np.ndarray:
        """The terminal controller `h(x) = K (x - x_g) + u_g`, clipped into U (one state or a batch)."""
        return np.clip(self.terminal.h(x), self.robot.u_min, self.robot.u_max)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The tightened state boxes `X_j = X - B(r_j)`, `j = 0..N`: lower and upper, `(N + 1, nx)` each."""
        lower = self._bounds["lbx"][self._x_index].copy()
        upper = self._bounds["ubx"][self._x_index].copy()
        lower[0], upper[0] = self.robot.x_min, self.robot.x_max
        return lower, upper

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal prediction `xhat` of `F` from `x` under the inputs `u` (shape `(k, nu)`): `(k + 1, nx)`."""
        states = [np.asarray(x, dtype=float)]
        for u_k in np.atleast_2d(u):
            states.append(np.asarray(self.F(states[-1], u_k)).ravel())
        return np.array(states)

    def nominal_rollout(self, x: np.ndarray, u: np.ndarray, substeps: int = 1) -> np.ndarray:
        """The nominal states from `x` under a full plan `u` (shape `(N, nu)`): `(N + 1, nx)`.

        One call of a compiled function (the RK4 step over `dt / substeps`, `substeps` times per input,
        accumulated over the horizon), cached per `substeps`: the plant's own nominal map (`Plant`
        with the same `substeps`) to round-off, at the cost of a few microseconds instead of `N`
        Python plant steps. Measured agreement with `Plant.nominal_step` on the arms: about 1e-15
        relative per step, under 1e-12 over the horizon.

        Args:
            x: Initial state, `(nx,)`.
            u: Inputs, `(N, nu)` (the horizon's length).
            substeps: RK4 sub-steps per input (the plant's `substeps`).
        """
        function = self._rollouts.get(substeps)
        if function is None:
            function = self._rollouts[substeps] = self._rollout_function(substeps)
        function.inputs["x"][:] = x
        function.inputs["u"][:] = np.ravel(np.asarray(u, dtype=float))  # u_0, u_1, ...
        function()
        states = np.empty((self.settings.horizon + 1, self.robot.nx))
        states[0] = x
        states[1:] = function.outputs["x_next"].reshape(self.settings.horizon, self.robot.nx)
        return states

    def _rollout_function(self, substeps: int) -> BufferedFunction:
        from etmpc_gym.mpc.compiled import compiled_function

        nx, nu, n = self.robot.nx, self.robot.nu, self.settings.horizon
        step = rk4_step(self.f, self.settings.dt, substeps=substeps, name=f"nmpc_F{substeps}")
        x = ca.MX.sym("x", nx)
        u = ca.MX.sym("u", nu * n)  # row-major (N, nu): u_0, u_1, ...
        states = step.mapaccum("rollout", n)(x, ca.reshape(u, nu, n))
        # The name is the C symbol of the compiled library; the cache key is the generated source.
        rollout = ca.Function(f"nmpc_rollout_{substeps}", [x, u], [ca.vec(states)], ["x", "u"], ["x_next"])
        return BufferedFunction(compiled_function(rollout) if self.settings.compile else rollout)

    def objective(self, plan: Plan) -> float:
        """Evaluate `J_N` of a plan (its own inputs and predicted states)."""
        w = np.empty(self._n_w)
        w[self._x_index] = plan.x
        w[self._u_index] = plan.u
        return float(self._cost_fn(w, self._bounds.get("p", [])))

    # -- the task as a runtime parameter (settings.parametric) ---------------------------------------------
    def _parameter(self, x_ref: np.ndarray, u_ref: np.ndarray, P: np.ndarray) -> np.ndarray:
        """`p = [x_ref(0..N), u_ref(0..N-1), vec(P)]` (column-major, as the NLP reshapes it)."""
        return np.concatenate([np.ravel(x_ref), np.ravel(u_ref), np.ravel(P, order="F")])

    def _require_parametric(self, what: str) -> None:
        if not self.settings.parametric:
            raise ValueError(
                f"{what} needs an NMPC built with parametric=True (the goal is a constant of this NLP)"
            )

    @property
    def goal_design(self) -> Any:
        """The per-goal terminal design (`etmpc_gym.mpc.terminal.GoalTerminalDesign`), built on first use.

        Its levels are scaled by `min(1, alpha / alpha_fast)` at the robot's own goal, with `alpha` the
        thorough design of `discrete_terminal` and `alpha_fast` the per-goal one there: the fast design
        is calibrated once to be no larger than the thorough one at the goal both can afford.
        """
        self._require_parametric("goal_design")
        if self._goal_design is None:
            from etmpc_gym.mpc.terminal import GoalTerminalDesign

            s, robot, cost = self.settings, self.robot, self.cost
            design = GoalTerminalDesign(
                _chained_rk4(self.f, s.dt),
                cost.Q,
                cost.R,
                robot.x_min,
                robot.x_max,
                robot.u_min,
                robot.u_max,
                tightening=float(self.radii[-2]) if s.terminal != "none" else 0.0,
                seed=s.seed,
                compile=s.compile,
            )
            reference = design(self._nominal_goal[0], self._nominal_goal[1])
            design.level_scale = min(1.0, self._nominal_terminal.alpha / reference.alpha)
            self._goal_design = design
        return self._goal_design

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """The torque that holds the configuration `q` still, `g(q)` (the input reference at a goal)."""
        import pinocchio as pin

        model = self.robot.model
        return pin.computeGeneralizedGravity(model, model.createData(), np.asarray(q, dtype=float)).copy()

    def set_goal(self, x_goal: np.ndarray, u_goal: np.ndarray | None = None) -> Any:
        """Move the goal of the OCP to `x_goal` (`parametric=True`): no rebuild, a new runtime parameter.

        The stage cost, the terminal weight `P`, the terminal set level `alpha_v` and the local controller
        `h` become those of the new goal (`goal_design`: the LQR of the linearisation at the goal and its
        levels, a few milliseconds); the warm start is kept (the next solve starts from the old plan).

        Args:
            x_goal: The goal state `(nx,)`; an equilibrium needs zero velocities.
            u_goal: Its input reference; default the gravity torque `g(q_goal)` (which makes a goal at rest
                an equilibrium).

        Returns:
            The new terminal ingredients (also `self.terminal`).

        Raises:
            ValueError: If the NMPC is not parametric, the goal has the wrong shape or lies outside the
                tightened box, or its terminal design fails.
        """
        from etmpc_gym._validation import finite_vector
        from etmpc_gym.cost import QuadraticCost

        self._require_parametric("set_goal")
        nx, nu, n = self.robot.nx, self.robot.nu, self.settings.horizon
        x_goal = finite_vector(x_goal, nx, "x_goal")
        u_goal = (
            self.gravity(x_goal[: self.robot.nq]) if u_goal is None else finite_vector(u_goal, nu, "u_goal")
        )
        terminal = self.goal_design(x_goal, u_goal)
        self.terminal = terminal
        self.cost = QuadraticCost(self.cost.Q, self.cost.R, x_goal, u_goal)
        self._bounds["p"] = self._parameter(np.tile(x_goal, (n + 1, 1)), np.tile(u_goal, (n, 1)), terminal.P)
        if self.settings.terminal == "set":
            self._bounds["ubg"][-1] = terminal.alpha_v
        self._u_guess = np.tile(u_goal, (n, 1))
        return terminal

    def set_reference(
        self, x_ref: np.ndarray, u_ref: np.ndarray, terminal: Any, *, terminal_set: bool = False
    ) -> None:
        """Track a time-varying reference over the horizon (`parametric=True`): no rebuild.

        Args:
            x_ref: Reference states `x_ref(k..k+N)`, `(N + 1, nx)`, for the stage cost and, at `N`, the
                terminal cost `(x_N - x_ref(N))' P (x_N - x_ref(N))`.
            u_ref: Reference inputs `(N, nu)`.
            terminal: Terminal ingredients whose `P` weighs the terminal error and whose gain `K` is the
                local controller about the reference (`h(x) = K (x - x_ref(0)) + u_ref(0)`), e.g. those of
                `set_goal` at the reference's centre.
            terminal_set: Keep the terminal constraint `V(x_N) <= alpha_v` about `x_ref(N)`; off by
                default: about a moving reference, `{V <= alpha_v}` is not an invariant set of `h`, so the
                OCP keeps the terminal cost only.

        Raises:
            ValueError: If the NMPC is not parametric or a reference has the wrong shape or is not finite.
        """
        from etmpc_gym.cost import QuadraticCost
        from etmpc_gym.mpc.terminal import TerminalIngredients

        self._require_parametric("set_reference")
        nx, nu, n = self.robot.nx, self.robot.nu, self.settings.horizon
        x_ref = np.asarray(x_ref, dtype=float)
        u_ref = np.asarray(u_ref, dtype=float)
        if x_ref.shape != (n + 1, nx) or u_ref.shape != (n, nu):
            raise ValueError(
                f"x_ref must be ({n + 1}, {nx}) and u_ref ({n}, {nu}), got {x_ref.shape}, {u_ref.shape}"
            )
        if not (np.all(np.isfinite(x_ref)) and np.all(np.isfinite(u_ref))):
            raise ValueError("x_ref and u_ref must be finite")
        # The local controller and V about the reference's current point.
        self.terminal = TerminalIngredients(
            terminal.P, terminal.K, x_ref[0], u_ref[0], terminal.alpha, terminal.alpha_v, terminal.time_model
        )
        self.cost = QuadraticCost(self.cost.Q, self.cost.R, x_ref[0].copy(), u_ref[0].copy())
        self._bounds["p"] = self._parameter(x_ref, u_ref, terminal.P)
        if self.settings.terminal == "set":
            self._bounds["ubg"][-1] = terminal.alpha_v if terminal_set else np.inf
        self._u_guess = u_ref.copy()


def _chained_rk4(f: ca.Function, dt: float) -> ca.Function:
    """The RK4 step of `etmpc_gym.mpc.symbolic.rk4_step` in MX over four calls of `f`.

    `f` is wrapped with `jac_penalty = 0`, so CasADi differentiates its calls through its full Jacobian
    (one small SX function) instead of forward sweeps through the articulated-body expression: the NLP's
    generated code shrinks about tenfold on a 6-7 DoF arm (7 MB -> 0.8 MB of C on UR5).
    """
    x_sx = ca.SX.sym("x", f.sparsity_in(0))
    u_sx = ca.SX.sym("u", f.sparsity_in(1))
    f_jac = ca.Function("f_jac", [x_sx, u_sx], [f(x_sx, u_sx)], ["x", "u"], ["xdot"], {"jac_penalty": 0})
    x = ca.MX.sym("x", f.sparsity_in(0))
    u = ca.MX.sym("u", f.sparsity_in(1))
    k1 = f_jac(x, u)
    k2 = f_jac(x + dt / 2 * k1, u)
    k3 = f_jac(x + dt / 2 * k2, u)
    k4 = f_jac(x + dt * k3, u)
    return ca.Function("F_chain", [x, u], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)], ["x", "u"], ["x_next"])


def _call_from(
    fun: BufferedFunction,
    guess: dict[str, np.ndarray],
    bounds: dict[str, np.ndarray],
    x0_index: np.ndarray,
    x0: np.ndarray,
) -> float:
    """Write the guess and the bounds (with `x_0` fixed to `x0`) into `fun`'s inputs, call it; the seconds."""
    for name, value in (*guess.items(), *bounds.items()):
        fun.inputs[name][:] = value
    fun.inputs["lbx"][x0_index] = x0
    fun.inputs["ubx"][x0_index] = x0
    start = time.perf_counter()
    fun()
    return time.perf_counter() - start


class _BufferedSolver(BufferedFunction):
    """An `nlpsol` through the buffer interface (`BufferedFunction`), with the OCP's bounds and `x_0`."""

    def solve(
        self,
        guess: dict[str, np.ndarray],
        bounds: dict[str, np.ndarray],
        x0_index: np.ndarray,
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
    Its `g` output is the linearised `g + jac g dw`; `solve` judges the step by it (finite, within the
    bounds to `tol`) since the QP's own status does not reach the buffer.
    """

    def __init__(
        self,
        nlp: dict[str, Any],
        hessian: ca.DM | ca.Function,
        qp_solver: str,
        qp_options: dict[str, Any],
        compile: bool,
        tol: float,
    ) -> None:
        w, f, g = nlp["x"], nlp["f"], nlp["g"]
        parametric = "p" in nlp
        p = nlp["p"] if parametric else ca.MX.sym("p", 0)
        jac = ca.jacobian(g, w)
        if parametric:
            linearise = ca.Function(
                "nmpc_linearise_p",
                [w, p],
                [g, ca.gradient(f, w), jac, f],
                ["w", "p"],
                ["g", "grad_f", "jac_g", "f"],
            )
        else:
            linearise = ca.Function(
                "nmpc_linearise", [w], [g, ca.gradient(f, w), jac, f], ["w"], ["g", "grad_f", "jac_g", "f"]
            )
        if compile:
            from etmpc_gym.mpc.compiled import compiled_function

            linearise = compiled_function(linearise)
        # A parametric NLP's Hessian is the function of p of `_gauss_newton_hessian` (the 2 P block).
        h_sparsity = hessian.sparsity_out(0) if parametric else hessian.sparsity()
        qp = ca.conic("nmpc_rti_qp", qp_solver, {"h": h_sparsity, "a": jac.sparsity()}, qp_options)
        names = ("x0", "lam_x0", "lam_g0", "lbx", "ubx", "lbg", "ubg") + (("p",) if parametric else ())
        n_w, n_g = int(w.numel()), int(g.numel())
        sizes = {"lam_g0": n_g, "lbg": n_g, "ubg": n_g, "p": int(p.numel())}
        args = {name: ca.MX.sym(name, sizes.get(name, n_w)) for name in names}
        w0 = args["x0"]
        if parametric:
            g0, grad, jac_value, f0 = linearise(w0, args["p"])
            h_value = hessian(w0, args["p"], 1.0, ca.MX.zeros(n_g))
        else:
            g0, grad, jac_value, f0 = linearise(w0)
            h_value = ca.MX(hessian)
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
        super().__init__(
            ca.Function("nmpc_rti", [args[n] for n in names], list(outputs.values()), names, list(outputs))
        )
        self.tol = tol

    def solve(
        self,
        guess: dict[str, np.ndarray],
        bounds: dict[str, np.ndarray],
        x0_index: np.ndarray,
        x0: np.ndarray,
    ) -> tuple[dict[str, Any], float]:
        """One step from `guess["x0"]` (with `x_0` fixed to `x0`); return a status and the seconds."""
        elapsed = _call_from(self, guess, bounds, x0_index, x0)
        out, tol = self.outputs, self.tol
        w, g = out["x"], out["g"]
        ok = bool(
            np.all(np.isfinite(w))
            and np.all(np.isfinite(out["lam_g"]))
            and np.all(w >= bounds["lbx"] - tol)
            and np.all(w <= bounds["ubx"] + tol)
            and np.all(g >= bounds["lbg"] - tol)
            and np.all(g <= bounds["ubg"] + tol)
        )
        status = "RTI_Step" if ok else "RTI_Step_Infeasible"
        return {"success": ok, "return_status": status, "iter_count": 1}, elapsed
