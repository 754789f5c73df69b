"""The robust NMPC: the paper's discrete-time OCP (23) on the CasADi twin of the Pinocchio model.

`RobustNMPC(robot, settings).solve(x) -> Plan` solves

    min  sum_{k=0}^{N-1} L(x_k, u_k) + V(x_N)
    s.t. x_0 = x (the measured state),  x_{k+1} = F(x_k, u_k),
         x_j in X_j = X - B(r_j)  (j = 1..N),  u_k in U,  V(x_N) <= alpha_v  (terminal set X_f),

with `F` the same RK4 step the plant takes (`etmpc_gym.mpc.symbolic`), `L` the quadratic stage cost of the
environments (`etmpc_gym.cost`), `V` and `alpha_v` from `etmpc_gym.mpc.terminal`, and the tightening radii
`r_j` from the estimated Lipschitz constants (`etmpc_gym.mpc.constants`). A Pontryagin difference of a box
and a Euclidean ball shrinks every bound by the radius.

`RobustNMPC` is the facade; the work is split as acados splits an OCP description from its solver:

- `etmpc_gym.mpc.problem.OCPProblem`: the dynamics, weights, goal and boxes, validated once;
- `etmpc_gym.mpc.design`: the robust design (terminal set, constants, tightening radii, the feedback tube,
  the robust-feasibility bound);
- `etmpc_gym.mpc.transcription`: the multiple-shooting NLP, variables interleaved `x_0, u_0, x_1, ...,
  x_N` and `x_0` fixed by its bounds;
- `etmpc_gym.mpc.solver` and `etmpc_gym.mpc.backends`: the solvers and the warm start.

The default backend is CasADi's `sqpmethod` with a constant Gauss-Newton Hessian
(the Hessian of the quadratic cost; the dynamics' curvature is ignored), full steps (a warm solve is one
step, then a linearisation that confirms convergence), warm-started from the previous solution shifted
by the steps elapsed, primal and dual; a solve that fails is retried with a line search.
Its QP solver is `qrqp` (dense
active-set, the reference) or `hpipm` (`MPCSettings.qp_solver`: the Riccati-structured interior point of
HPIPM on the stage structure, linear in `N`; same closed loop to rounding). With `real_time_iteration`, a
warm solve is one Gauss-Newton step: one linearisation and one QP in a single compiled call
(`etmpc_gym.mpc.backends`), about half the work of a warm full solve (which linearises again to check
convergence); a step whose QP fails is replaced by a full solve. The horizon is one RK4 step mapped N
times, its NLP functions are compiled to C once and cached on disk (`etmpc_gym.mpc.compiled`), and the
solver is called through CasADi's buffer interface. Measured here (N = 20, warm median of the solver's
own time): 0.3 ms on the 2-link arm, 3-4 ms on UR5, 4-6 ms on Panda (`benchmarks/speed/`).
A failed solve never raises: `Plan.success` is `False` and `Plan.status` says why.

With `MPCSettings(parametric=True)` the task is a runtime parameter of the compiled NLP,
`p = [x_ref(0..N), u_ref(0..N-1), vec(P)]`: the stage cost is `L` on `x_k - x_ref(k)`, `u_k - u_ref(k)`,
the terminal cost and set are `(x_N - x_ref(N))' P (x_N - x_ref(N)) (<= alpha_v)`, and the Gauss-Newton
Hessian's terminal block is `2 P` from `p`. `set_goal` moves the goal (terminal ingredients per goal from
`etmpc_gym.mpc.goal_design.GoalTerminalDesign`, a few milliseconds), `set_reference` writes a trajectory
over the horizon; neither rebuilds anything (`etmpc_gym.mpc.parametric`). The tightening radii and the
Lipschitz constants stay those designed at the robot's own goal.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.mpc.compiled import BufferedFunction
from etmpc_gym.mpc.design import constants_cache_key, design_robust, estimate_region
from etmpc_gym.mpc.local_control import clipped_feedback
from etmpc_gym.mpc.parametric import ParametricTask
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings, settings_or_default
from etmpc_gym.mpc.solver import OCPSolver, Plan
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.mpc.transcription import rollout_function
from etmpc_gym.robots import Robot

__all__ = ["Plan", "RobustNMPC"]


class RobustNMPC(ParametricTask):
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
        problem: The OCP at the robot's goal (`OCPProblem`: `f`, `F`, the weights, the goal, the boxes).
        terminal: Terminal ingredients (`P`, `K`, `alpha`, `alpha_v`).
        terminal_continuous: The continuous-time ingredients (`time_model="continuous"`), else `None`.
        constants: Estimated Lipschitz constants and the other constants of the paper.
        radii: Tightening radius of every predicted state `x_j`, `j = 0..N` (`r_0 = 0`), after the cap
            (Euclidean; with `tightening="feedback"` the radius of the tube in the feedback's `P`-norm).
        state_radii: Per-coordinate shrink of `X` for every `x_j`, `(N + 1, nx)`.
        input_radii: Per-joint shrink of the input box for every `u_j`, `(N + 1, nu)` (zero unless
            `tightening="feedback"`).
        u_lower: Lower corner of the OCP's input box before its tightening (`U`, or `U_R` of the feedback).
        u_upper: Its upper corner.
        ancillary: The ancillary feedback (`etmpc_gym.mpc.ancillary.AncillaryFeedback`) with
            `tightening="feedback"`, else `None`.
        robust_bound: The disturbance bound up to which robust feasibility is guaranteed (an estimate;
            with `tightening="feedback"` of the kind `ancillary.certificate` names). `hold_bound(m)` and
            `max_hold(gamma)` give it after an `m`-step hold.
        robust_bound_terminal: With `tightening="feedback"`: the bound from the terminal set's margin.
        robust_bound_fit: With `tightening="feedback"`: the largest bound whose tube fits the caps.
        robust_bound_rate: With `tightening="feedback"`: the largest disturbance whose tube lies in the
            one the rate was searched or proven on (at least the design's own bound); `robust_bound`
            beyond it is not backed by the rate (`RobustDesign.backed_bound`), else `None`.
        tightening_used: `"lipschitz"` or `"feedback"`: the tightening in force (`tightening="auto"`
            picks one, `etmpc_gym.mpc.design.RobustDesign.tightening_used`).
        certificate: How far `robust_bound` can be trusted: `"estimate"` (Lipschitz) or the tube
            rate's kind (`"falsified"`, `"sampled"`, `"certified"`).
        build_log: What the compiled build did (`etmpc_gym.mpc.compiled`); empty when interpreted.
        build_time: Seconds spent building the solvers.
    """

    def __init__(self, robot: Robot, settings: MPCSettings | None = None, **overrides: Any) -> None:
        settings = settings_or_default(settings)
        if overrides:
            settings = dataclasses.replace(settings, **overrides)
        self.robot = robot
        self.settings = settings
        self.cost = QuadraticCost.for_robot(robot, settings.Q, settings.R)
        self.f = continuous_dynamics(robot.model)
        self.F = rk4_step(self.f, settings.dt)
        self.problem = OCPProblem.for_robot(robot, self.cost, self.f, self.F, settings.dt)
        self._design = design = design_robust(self.problem, settings, robot, self._cache_key())
        self.terminal, self.terminal_continuous = design.terminal, design.terminal_continuous
        self.constants, self.ancillary = design.constants, design.ancillary
        self.radii, self.state_radii, self.input_radii = design.radii, design.state_radii, design.input_radii
        self.u_lower, self.u_upper = design.u_lower, design.u_upper
        self.robust_bound, self.robust_bound_fit = design.robust_bound, design.robust_bound_fit
        self.robust_bound_terminal = design.robust_bound_terminal
        self.robust_bound_rate = design.robust_bound_rate
        self.tightening_used, self.certificate = design.tightening_used, design.certificate
        # The goal the design above was made for (the per-goal design is calibrated on it).
        self._nominal_goal = (self.cost.x_goal, self.cost.u_goal)
        self._nominal_terminal = self.terminal
        ocp_problem = self.problem
        if design.x_lower is not None:  # the feedback tube keeps the plan in its state region X_R
            ocp_problem = dataclasses.replace(ocp_problem, x_min=design.x_lower, x_max=design.x_upper)
        self._ocp = OCPSolver(
            ocp_problem,
            settings,
            self.terminal,
            self.state_radii,
            self.input_radii,
            self.u_lower,
            self.u_upper,
            self.local_control,
        )
        self.build_log, self.build_time = self._ocp.build_log, self._ocp.build_time
        self._goal_design: Any = None
        self._goal_covered = True  # `goal_covered`: the design's own goal meets its terminal conditions
        self._rollouts: dict[int, BufferedFunction] = {}

    @classmethod
    def for_env(cls, env: Any, settings: MPCSettings | None = None, **overrides: Any) -> RobustNMPC:
        """Build the controller for an etmpc_gym environment: its robot, `dt`, time model, bound and weights.

        Args:
            env: A `ManipulatorEnv` or any wrapper of one.
            settings: Base settings; the environment's `dt`, `time_model`, disturbance bound and target,
                and its stage cost's `Q` and `R` replace theirs unless given in `overrides`.
            **overrides: Fields of `MPCSettings`.

        Raises:
            ValueError: `settings` has a `Q` or `R` of its own that is not the environment's (and no
                override replaces it): the NMPC optimises the environment's stage cost, its reward.
        """
        base = env.unwrapped
        settings = settings_or_default(settings)
        for name in ("Q", "R"):
            weight = getattr(settings, name)
            if (
                name not in overrides
                and weight is not None
                and not np.array_equal(weight, getattr(base.cost, name))
            ):
                raise ValueError(
                    f"the settings' {name} differs from the environment's: the NMPC optimises the "
                    f"environment's stage cost (its reward), so give the weight to the environment "
                    f"(gym.make(..., {name}=...)) and leave the settings' {name} unset"
                )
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

    # -- what the solves reported --------------------------------------------------------------------------
    def solver_report(self) -> dict[str, Any]:
        """Counts of what went wrong in the solves so far, for an episode's `info` or a run's summary.

        CasADi's own warning lines (one per NaN evaluation) are turned off; this is their summary.

        Returns:
            `{"failed": failed solves, "by_status": {status: count}, "nan_evaluations": solve attempts
            whose functions evaluated to NaN}`.
        """
        failures = self._ocp.failures
        return {
            "failed": sum(failures.values()),
            "by_status": dict(failures),
            "nan_evaluations": self._ocp.nan_evaluations,
        }

    # -- the solver's state, under the names tests and benchmarks use --------------------------------------
    @property
    def _bounds(self) -> dict[str, np.ndarray]:
        """The bounds (and runtime parameter) written into the solvers at every solve (`OCPSolver.bounds`)."""
        return self._ocp.bounds

    @property
    def _solver(self) -> Any:
        """The main NLP solver (`OCPSolver.solver`)."""
        return self._ocp.solver

    @property
    def _rti_solver(self) -> Any:
        """The real-time iteration (`OCPSolver.rti`), `None` without `real_time_iteration`."""
        return self._ocp.rti

    @property
    def _x_index(self) -> np.ndarray:
        """Indices of `x_0..x_N` in the NLP's variables (`OCPSolver.x_index`)."""
        return self._ocp.x_index

    # -- design ---------------------------------------------------------------------------------------------
    @property
    def design(self) -> Any:
        """The robust design (`etmpc_gym.mpc.design.RobustDesign`): sets, constants, bounds."""
        return self._design

    def hold_bound(self, m: int) -> float:
        """The robust-feasibility bound after an `m`-step hold (`RobustDesign.hold_bound`; feedback tube)."""
        return self._design.hold_bound(m)

    def max_hold(self, gamma: float | None = None) -> int:
        """The longest hold covered at `gamma` (default the settings' bound; `RobustDesign.max_hold`)."""
        return self._design.max_hold(self.settings.disturbance_bound if gamma is None else gamma)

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
        if not hasattr(self, "_gain_jacobians"):  # Pinocchio's analytical Jacobians on a large map
            from etmpc_gym.mpc.tube_jacobian import analytic_jacobians
            from etmpc_gym.mpc.tube_region import ANALYTIC_MIN_INSTRUCTIONS

            big = self.ancillary.gain_instructions > ANALYTIC_MIN_INSTRUCTIONS
            model = self.robot.model if big else None  # no model: no analytical Jacobians
            self._gain_jacobians = analytic_jacobians(self.F, model, self.settings.dt)
        return self.ancillary.gains(x, u, self._gain_jacobians)

    def constants_for(self, region: str) -> Any:
        """The paper's constants estimated over `region` (`"box"` or `"terminal"`), cached like `constants`.

        The NMPC's own `constants` (used by its tightening) are those of `settings.constants_region`; the
        triggering rules may ask for another region. Like those, they are estimated at the robot's own goal.
        """
        if region == self.settings.constants_region:
            return self.constants
        design = self._design
        key = {**self._cache_key(), "region": region}
        terminal, terminal_c = design.terminal_for_constants, design.terminal_continuous
        return estimate_region(self.problem, self.settings, region, terminal, terminal_c, key)

    def _cache_key(self) -> dict[str, Any]:
        """Everything the constants depend on: the model's whole content, never its file name."""
        return constants_cache_key(self.problem, self.settings, self.robot.model)

    # -- solving --------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (the next solve is cold)."""
        self._ocp.reset()

    def warm_start(self) -> dict[str, np.ndarray] | None:
        """A copy of the next solve's warm start (the last good solve's iterate and multipliers), or `None`.

        With `set_warm_start` one NMPC can serve several closed loops, each with its own warm start (a
        vectorised environment keeps one per environment): take it after a loop's solve, give it back
        before its next one.
        """
        return self._ocp.warm_start()

    def set_warm_start(self, warm: dict[str, np.ndarray] | None) -> None:
        """Make `warm` (from `warm_start()`) the next solve's warm start; `None`: the next solve is cold.

        Raises:
            ValueError: Arrays that are not `warm_start()`'s keys and shapes.
        """
        self._ocp.set_warm_start(warm)

    def start_from(self, states: np.ndarray, inputs: np.ndarray) -> None:
        """Make a given plan the next solve's warm start: its states and inputs, the multipliers zero.

        For a plan the solver did not produce, e.g. a certified candidate after a failed solve
        (`TriggerEnv.solve_now`): `solve(x, shift=0)` then starts at it, `solve(x, shift=k)` at it
        shifted by `k` stages.

        Args:
            states: `(N + 1, nx)`.
            inputs: `(N, nu)`.

        Raises:
            ValueError: Arrays of other shapes, or not finite.
        """
        self._ocp.start_from(states, inputs)

    def solve(self, x: np.ndarray, *, shift: int = 1, warm_start: bool = True, relaxed: bool = False) -> Plan:
        """Solve the OCP from the measured state `x`.

        Args:
            x: Measured state `[q, v]`, shape `(nx,)`.
            shift: Steps elapsed since the previous solve: the warm start is that solution shifted by
                `shift` stages (padded with the terminal controller).
            warm_start: Use the previous solution (if any); `False` for a cold start.
            relaxed: Solve the recovery problem instead: `X` and `U` untightened and no terminal
                constraint (`OCPSolver.relaxed_bounds`). Its plan carries no robust guarantee; it is
                what a caller can apply when the OCP itself has no solution from `x`.

        Returns:
            The plan. Never raises on a solver failure: `success=False` and `status` says why.

        Raises:
            ValueError: If `x` has the wrong shape (a programming error, not a solver failure).
        """
        return self._ocp.solve(x, shift=shift, warm_start=warm_start, relaxed=relaxed)

    def objective(self, plan: Plan) -> float:
        """Evaluate `J_N` of a plan (its own inputs and predicted states)."""
        return self._ocp.objective(plan)

    # -- helpers ----------------------------------------------------------------------------------------
    def local_control(self, x: np.ndarray) -> np.ndarray:
        """The terminal controller `h(x) = K (x - x_g) + u_g`, clipped into U (one state or a batch)."""
        t = self.terminal
        return clipped_feedback(x, t.x_goal, t.u_goal, t.K, self.robot.u_min, self.robot.u_max)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The tightened state boxes `X_j = X - B(r_j)`, `j = 0..N`: lower and upper, `(N + 1, nx)` each."""
        return self._ocp.state_bounds()

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The OCP's input boxes of `u_j`, `j = 0..N-1`: lower and upper, `(N, nu)` each.

        `U` itself with the Lipschitz tightening; with `tightening="feedback"` the feedback's region `U_R`
        shrunk by the feedback's largest torque at each step (`input_radii`), inside `U`.
        """
        return self._design.tightened_inputs()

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
        s = self.settings
        function = self._rollouts.get(substeps)
        if function is None:
            function = rollout_function(self.f, s.dt, s.horizon, substeps, s.compile)
            self._rollouts[substeps] = function
        function.inputs["x"][:] = x
        function.inputs["u"][:] = np.ravel(np.asarray(u, dtype=float))  # u_0, u_1, ...
        function()
        states = np.empty((s.horizon + 1, self.robot.nx))
        states[0] = x
        states[1:] = function.outputs["x_next"].reshape(s.horizon, self.robot.nx)
        return states
