"""Validated settings of the robust NMPC."""

from __future__ import annotations

import dataclasses
import math
import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from etmpc_gym._validation import choice, integer, positive_seconds, real_number, spd_matrix, switch
from etmpc_gym.dynamics import TIME_MODELS

if TYPE_CHECKING:
    from etmpc_gym.mpc.tube_goal_set import GoalRegion

__all__ = [
    "BACKENDS",
    "CONSTANTS_REGIONS",
    "DISTURBANCE_TARGETS",
    "HPIPM_MODES",
    "LINEARISATIONS",
    "MAX_HORIZON",
    "MAX_ITER",
    "MAX_SAMPLES",
    "QP_SOLVERS",
    "TERMINALS",
    "TIGHTENINGS",
    "MPCSettings",
    "settings_or_default",
]

#: Solver backends: `"sqp"` (CasADi sqpmethod + the qrqp active-set QP, with the constant Gauss-Newton
#: Hessian of the quadratic cost; the fast default) and `"ipopt"` (interior point with the exact Hessian;
#: the robust reference).
BACKENDS = ("sqp", "ipopt")
#: QP solvers of the `"sqp"` backend: `"qrqp"` (CasADi's dense-algebra active-set solver over all
#: `N (nx + nu) + nx` variables; the reference) and `"hpipm"` (the interior-point solver of HPIPM on the
#: stage structure `x_0, u_0, x_1, ...`, a Riccati recursion linear in `N`; shipped with CasADi).
QP_SOLVERS = ("qrqp", "hpipm")
#: How the `"sqp"` backend linearises the gaps `x_{k+1} - F(x_k, u_k)`: `"stage"` (the Jacobian of one
#: RK4 stage, `etmpc_gym.mpc.transcription.stage_jacobian`, mapped over the horizon: the generated code
#: holds it once; a linearisation 4-5x and a warm real-time iteration about 2x faster on UR5 and Panda,
#: same values to round-off) or `"nlp"` (CasADi's AD of the whole constraint vector; the reference).
LINEARISATIONS = ("stage", "nlp")
#: hpipm's modes (its own presets of tolerances and algorithm options), for `MPCSettings.rti_hpipm_mode`:
#: `"speed_abs"` (the step's variables themselves, stopping on the complementarity alone, no residuals
#: computed), `"speed"`, `"balance"`, `"robust"` (more iterative refinement, more iterations allowed).
HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")
#: Terminal ingredients: `"set"` (cost V and constraint V <= alpha_v, the paper's (23d)), `"cost"` (V only),
#: `"none"`.
TERMINALS = ("set", "cost", "none")
#: Where the NMPC's own Lipschitz constants are estimated: `"box"` (X x U, the theory's literal
#: requirement), `"terminal"` (the terminal region and its local controller); `estimate_constants` also
#: takes given samples (`etmpc_gym.mpc.constants.ESTIMATION_REGIONS`).
CONSTANTS_REGIONS = ("box", "terminal")
#: How the state constraints are tightened: `"lipschitz"` (the paper's open-loop radii from `L_fd`),
#: `"feedback"` (the tube of an ancillary feedback, `etmpc_gym.mpc.tube`; discrete time only) or `"auto"`
#: (the tube where it designs and covers the disturbance bound, else the Lipschitz radii with a warning).
TIGHTENINGS = ("lipschitz", "feedback", "auto")
#: The largest `max_iter`: CasADi's solvers take the limit as a C `int`.
MAX_ITER = 2**31 - 1
#: The largest `horizon`: the dense QP of the default `"qrqp"` solver holds `(N (nx + nu) + nx)^2`
#: doubles and its factorisation costs their cube; at `N = 1000` on a 6-joint arm that is 2.6 GB and
#: minutes per solve, so a larger horizon is refused rather than left to exhaust the memory.
MAX_HORIZON = 1000
#: The most samples of the constants' estimation: each holds a state and an input, and the estimation
#: keeps Jacobians of all of them; 10^6 samples of a 7-joint arm are already several GB.
MAX_SAMPLES = 10**6
#: Where the disturbance enters: the joint velocities or the whole state.
DISTURBANCE_TARGETS = ("velocity", "state")


def _matrix(value: np.ndarray | list | None, name: str) -> np.ndarray | None:
    if value is None:
        return None
    array = spd_matrix(value, name)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class MPCSettings:
    """Settings of `etmpc_gym.mpc.RobustNMPC`.

    Attributes:
        horizon: Prediction horizon `N` in control steps (>= 1). Continuous time: `T_p = N dt`.
        dt: Control period in seconds (> 0); the controller of an environment takes the environment's.
        Q: State weight (SPD, `(nx, nx)` or its diagonal); `None` takes `etmpc_gym.cost.default_weights`.
        R: Input weight (SPD); `None` takes the default.
        backend: One of `BACKENDS`.
        qp_solver: One of `QP_SOLVERS` (`"sqp"` only; ignored by `"ipopt"`).
        tol: Convergence tolerance of the solver (> 0).
        max_iter: Iteration limit of a solve (>= 1, at most `MAX_ITER`).
        max_solve_time: Wall-time limit of one solve in seconds (> 0), or `None` (the default) for none.
            The solver stops at the first iteration after it (`etmpc_gym.mpc.deadline`), the solve counts
            as failed (its status starts with "time limit") and the caller's fallback applies; a solve
            whose first attempt ran out of time is not retried. Off by default because a limit in wall
            time makes a run depend on the machine's speed and load, where every other setting gives the
            same trajectory for the same seed; for closed-loop control at a fixed rate set it to a few
            control periods (e.g. `0.5`), which only ever cuts solves that would stall.
        linearisation: One of `LINEARISATIONS` (`"sqp"` only; `"ipopt"` takes CasADi's AD).
        linearisation_flags: C compiler flags of the compiled stage-wise linearisation, split like a
            shell does (a library of its own; the rest of the NLP keeps
            `etmpc_gym.mpc.compiled.COMPILE_FLAGS`, `-O1`). The default
            `-O2 -march=native` lets the compiler use the CPU's vector and fused multiply-add
            instructions: a linearisation 1.5-1.7x faster than at `-O1` on UR5 and Panda (`N = 20`),
            for the same compile time and memory on UR5 and about 1.5x the compile time on Panda
            (measured once, then cached); the library is cached per CPU, and a compiler that rejects
            the flags compiles with `COMPILE_FLAGS` instead. Fused multiply-adds round differently: the
            plans agree with `"-O1"` to round-off, not bit for bit. The same flags compile the warm
            start's padding step and, in the trigger environments, the plan analysis and the candidate
            check (the nominal rollout that gives `xhat` keeps `-O1`: its nominal prediction error,
            round-off that the paper's global constants multiply by 1e26, stays what it was).
        real_time_iteration: Warm solves take a single Gauss-Newton SQP step, one linearisation and one
            QP, without a convergence check (`"sqp"` only); the first solve, and any whose step fails, is
            full.
        rti_hpipm_mode: One of `HPIPM_MODES`: hpipm's mode in the real-time iteration's QP
            (`qp_solver="hpipm"`). `"speed_abs"` skips the residuals that `"speed"` computes at every
            iteration: a warm real-time iteration 10-20 % faster on UR5 and Panda (`N = 20`). Its
            stopping test is the complementarity alone, so its steps are less exact: over 150-step
            closed loops (nominal and perturbed) the costs agreed with `"speed"`'s to 6e-9 relative and
            the applied inputs to 1e-5 of the torque limits. The full SQP keeps `"speed"`: its
            convergence test needs those residuals small, and with `"speed_abs"` it took about twice
            the time.
        terminal: One of `TERMINALS`.
        robust: Tighten the state constraints for the disturbance bound (the paper's `X_j = X - B_j`).
        disturbance_bound: The bound `gamma` on `||w||` the controller assumes (>= 0).
        time_model: `"discrete"` (radii `gamma_d (L^j - 1)/(L - 1)`) or `"continuous"` (`gamma(j dt)`).
        max_tightening: Cap on each tightening radius as a fraction of the goal's margin to X (its
            smallest distance to a state bound), in `(0, 1)`, so that the goal stays strictly inside every
            tightened set. Where the Lipschitz radius exceeds it, the cap applies and a warning says the
            robust guarantee is void for that disturbance bound.
        tightening: One of `TIGHTENINGS`. With `"feedback"` the applied input is the plan's input plus the
            ancillary feedback on the deviation from the plan (`RobustNMPC.ancillary_gains`), the radii are
            those of its tube (bounded for every `N`), the inputs are restricted to the region `U_R` of
            the contraction estimate, tightened by the feedback's largest torque, and the terminal set
            lies in the tightened sets (docs/theory.md, Section 10). With `"auto"` the feedback tube is
            used where its design exists and its robust bound covers `disturbance_bound`; elsewhere (no
            contracting design, a bound it does not cover, continuous time) the Lipschitz tightening, with
            a `GuaranteeWarning` that says why. `RobustNMPC.tightening_used` and `certificate` say which.
        feedback_omega: Natural frequency (rad/s, > 0) of the ancillary feedback's target error dynamics;
            `None` (default): searched (`etmpc_gym.mpc.tube_search`). Every `feedback_*` knob left at
            `None` is searched for the largest robust bound; a given value wins.
        feedback_damping: Its damping ratio (> 0).
        feedback_input_fraction: Size of `U_R` relative to `U`, in `(0, 1]`, centred on the goal's input
            (shifted back inside `U` where it would leave it): one number or a tuple with one per joint;
            `None` (default): made from `feedback_acceleration`.
        feedback_acceleration: The input region's acceleration budget (rad/s^2, > 0, `inf` for all of
            `U`): per joint the torque `a / (M^-1)_ii` about the goal's input; `None`: searched.
        feedback_metric: `"inertia"` or `"identity"` (`etmpc_gym.mpc.tube_search.METRICS`); `None`:
            searched.
        feedback_position_margin: The state region's positions: the box of the start's and the goal's
            widened by this (rad, > 0; `inf`: all of `X`'s positions); `None`: searched.
        feedback_velocity_fraction: The state region's velocities: this fraction of `X`'s velocity box,
            in `(0, 1]`; `None`: searched.
        feedback_goal_region: The goals (and starts) of a goal-conditioned task the tube's regions must
            cover: a `etmpc_gym.mpc.tube_goal_set.GoalRegion` (or a mapping of its fields); `None`
            (default): the regions are made about the robot's own start and goal. `X_R`'s positions then
            span the region (widened by the margin), `U_R` its range of gravity torques plus the
            feedback's room, and the fit bound is the worst goal's (docs/theory.md, Section 10).
        disturbance_target: One of `DISTURBANCE_TARGETS` (the columns of `E` in the feedback tube).
        constants_region: One of `CONSTANTS_REGIONS`.
        constants_samples: Samples for the constants and the terminal set (>= 10).
        safety_factor: Factor (>= 1) on the sampled Lipschitz estimates.
        seed: Seed of the sampling (the constants are deterministic given it).
        cache: Cache the terminal set and the constants on disk (`ETMPC_GYM_CACHE`, default
            `~/.cache/etmpc_gym`).
        compile: Generate C for the NLP functions and compile it once with the system C compiler, cached
            on disk (`etmpc_gym.mpc.compiled`); without a compiler the interpreted solver is used.
        parametric: Make the reference (`x_ref(0..N)`, `u_ref(0..N-1)`) and the terminal weight `P`
            runtime parameters of the compiled NLP, so that `RobustNMPC.set_goal` and `set_reference`
            change the task without a rebuild (the goal-conditioned tasks, `etmpc_gym.tasks`). Off by
            default: the fixed-goal NLP keeps its goal as constants.
    """

    horizon: int = 20
    dt: float = 0.05
    Q: np.ndarray | None = field(default=None, compare=False)
    R: np.ndarray | None = field(default=None, compare=False)
    backend: str = "sqp"
    qp_solver: str = "qrqp"
    tol: float = 1e-6
    max_iter: int = 50
    max_solve_time: float | None = None
    linearisation: str = "stage"
    linearisation_flags: str = "-O2 -march=native"
    real_time_iteration: bool = False
    rti_hpipm_mode: str = "speed_abs"
    terminal: str = "set"
    robust: bool = True
    disturbance_bound: float = 0.0
    time_model: str = "discrete"
    max_tightening: float = 0.5
    tightening: str = "lipschitz"
    feedback_omega: float | None = None
    feedback_damping: float = 1.0
    feedback_input_fraction: float | tuple[float, ...] | None = None
    feedback_acceleration: float | None = None
    feedback_metric: str | None = None
    feedback_position_margin: float | None = None
    feedback_velocity_fraction: float | None = None
    feedback_goal_region: GoalRegion | None = None
    disturbance_target: str = "velocity"
    constants_region: str = "box"
    constants_samples: int = 2000
    safety_factor: float = 1.1
    seed: int = 0
    cache: bool = True
    compile: bool = True
    parametric: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not (
            isinstance(self.horizon, int | np.integer) and 1 <= self.horizon <= MAX_HORIZON
        ):
            raise ValueError(
                f"horizon (N) must be an integer in [1, {MAX_HORIZON}] (the NLP's memory and build time "
                f"grow with N: see MAX_HORIZON), got {self.horizon!r}"
            )
        object.__setattr__(self, "dt", positive_seconds(self.dt, "dt"))
        object.__setattr__(self, "Q", _matrix(self.Q, "Q"))
        object.__setattr__(self, "R", _matrix(self.R, "R"))
        choice(self.backend, BACKENDS, "backend")
        choice(self.qp_solver, QP_SOLVERS, "qp_solver")
        object.__setattr__(self, "tol", real_number(self.tol, "tol", 0.0, low_open=True))
        if isinstance(self.max_iter, bool) or not (
            isinstance(self.max_iter, int | np.integer) and 1 <= self.max_iter <= MAX_ITER
        ):
            raise ValueError(
                f"max_iter must be an integer in [1, {MAX_ITER}] (the solvers take a C int), "
                f"got {self.max_iter!r}"
            )
        if self.max_solve_time is not None:
            time_limit = self.max_solve_time
            if isinstance(time_limit, bool) or not (
                isinstance(time_limit, int | float | np.integer | np.floating)
                and math.isfinite(time_limit)
                and time_limit > 0
            ):
                raise ValueError(
                    f"max_solve_time must be None (no limit) or finite seconds > 0, got {time_limit!r}"
                )
            object.__setattr__(self, "max_solve_time", float(time_limit))
        choice(self.linearisation, LINEARISATIONS, "linearisation")
        self.compiler_flags()  # raises on flags that are not a string of shell words
        choice(self.rti_hpipm_mode, HPIPM_MODES, "rti_hpipm_mode")
        for name in ("real_time_iteration", "robust", "cache", "compile", "parametric"):
            object.__setattr__(self, name, switch(getattr(self, name), name))
        if self.real_time_iteration and self.backend != "sqp":
            raise ValueError("real_time_iteration needs backend='sqp'")
        choice(self.terminal, TERMINALS, "terminal")
        bound = real_number(self.disturbance_bound, "disturbance_bound", 0.0)
        object.__setattr__(self, "disturbance_bound", bound)
        choice(self.time_model, TIME_MODELS, "time_model")
        fraction_cap = real_number(
            self.max_tightening, "max_tightening", 0.0, 1.0, low_open=True, high_open=True
        )
        object.__setattr__(self, "max_tightening", fraction_cap)
        choice(self.tightening, TIGHTENINGS, "tightening")
        if self.tightening == "feedback" and self.time_model != "discrete":
            raise ValueError("tightening='feedback' needs time_model='discrete'")
        for name in ("feedback_omega", "feedback_damping"):
            value = getattr(self, name)
            if value is None and name == "feedback_omega":
                continue
            if isinstance(value, bool) or not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        for name, top in (("feedback_acceleration", math.inf), ("feedback_position_margin", math.inf)):
            value = getattr(self, name)
            if value is not None and (
                isinstance(value, bool) or not (isinstance(value, int | float) and 0 < value <= top)
            ):
                raise ValueError(f"{name} must be > 0 (inf allowed) or None (searched), got {value!r}")
        value = self.feedback_velocity_fraction
        if value is not None and (
            isinstance(value, bool) or not (isinstance(value, int | float) and 0 < value <= 1)
        ):
            raise ValueError(
                f"feedback_velocity_fraction must be in (0, 1] or None (searched), got {value!r}"
            )
        if self.feedback_metric is not None:
            choice(self.feedback_metric, ("inertia", "identity"), "feedback_metric")
        fraction = self.feedback_input_fraction
        if isinstance(fraction, list | np.ndarray):
            fraction = tuple(
                real_number(f, "feedback_input_fraction", 0.0, 1.0, low_open=True) for f in np.ravel(fraction)
            )
            object.__setattr__(self, "feedback_input_fraction", fraction)
        values = fraction if isinstance(fraction, tuple) else (fraction,)
        if fraction is not None and not (
            values
            and all(isinstance(f, int | float) and not isinstance(f, bool) and 0 < f <= 1 for f in values)
        ):
            raise ValueError(
                f"feedback_input_fraction must be in (0, 1] (a number or one per joint), got {fraction!r}"
            )
        from etmpc_gym.mpc.tube_goal_set import GoalRegion  # a task's goal set (tube_goal_set)

        object.__setattr__(self, "feedback_goal_region", GoalRegion.coerce(self.feedback_goal_region))
        choice(self.disturbance_target, DISTURBANCE_TARGETS, "disturbance_target")
        choice(self.constants_region, CONSTANTS_REGIONS, "constants_region")
        samples = integer(self.constants_samples, "constants_samples", 10, MAX_SAMPLES)
        object.__setattr__(self, "constants_samples", samples)
        object.__setattr__(self, "safety_factor", real_number(self.safety_factor, "safety_factor", 1.0))
        object.__setattr__(self, "seed", integer(self.seed, "seed", 0))

    def compiler_flags(self) -> tuple[str, ...]:
        """`linearisation_flags` as the compiler's arguments (split like a shell does)."""
        flags = self.linearisation_flags
        if not isinstance(flags, str):
            raise ValueError(f"linearisation_flags must be a string of compiler flags, got {flags!r}")
        try:
            return tuple(shlex.split(flags))
        except ValueError as err:
            raise ValueError(f"linearisation_flags={flags!r} cannot be split into flags ({err})") from None

    @property
    def prediction_time(self) -> float:
        """`T_p = N dt` in seconds."""
        return self.horizon * self.dt

    @property
    def covers_disturbance(self) -> bool:
        """Whether the design has a disturbance to cover (`robust` and `disturbance_bound > 0`).

        Without one no tightening applies, and `tightening="auto"` designs no tube.
        """
        return self.robust and self.disturbance_bound > 0


def settings_or_default(settings: Any) -> MPCSettings:
    """`settings` itself, `MPCSettings()` for `None`, `MPCSettings(**settings)` for a mapping of its fields.

    A mapping is what configuration files give (YAML, Hydra, RL Zoo's `env_kwargs`): its keys must be
    fields of `MPCSettings` (which takes lists where it takes arrays or tuples). Anything else is refused
    with what to pass.

    Raises:
        TypeError: `settings` is neither an `MPCSettings` nor a mapping (a string, ...), or a mapping has
            keys that are not fields (the message names them and the fields).
    """
    if settings is None:
        return MPCSettings()
    if isinstance(settings, Mapping):
        fields = {field.name for field in dataclasses.fields(MPCSettings) if field.init}
        unknown = sorted(str(key) for key in settings if key not in fields)
        if unknown:
            raise TypeError(
                f"unknown NMPC settings {unknown}: the fields of MPCSettings are {sorted(fields)}"
            )
        return MPCSettings(**settings)
    if not isinstance(settings, MPCSettings):
        raise TypeError(
            "NMPC settings (settings=, or a trigger environment's mpc_settings=) must be an MPCSettings or "
            f"a mapping of its fields, got {type(settings).__name__} {settings!r:.60}: e.g. "
            "MPCSettings(horizon=10) (from etmpc_gym.mpc) or {'horizon': 10}"
        )
    return settings
