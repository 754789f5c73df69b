"""The robust design of the OCP (acados' "OCP description"): the sets and constants the solver is given.

`design_robust(problem, settings, robot)` computes, from the problem and the settings,

- the terminal ingredients (`etmpc_gym.mpc.terminal`) and, in continuous time, their continuous twin;
- the constants of the paper (`etmpc_gym.mpc.estimation`, cached on disk by `etmpc_gym.cache`);
- the tightening: with `tightening="lipschitz"` the radii `r_j = gamma_d (L_fd^j - 1) / (L_fd - 1)`
  (discrete time, the derived form of the paper's `B_j`, docs/theory.md) or `r_j = gamma(j dt)` of (5)
  (continuous time), capped at `max_tightening` of the goal's margin, with the terminal set redone inside
  `X_{N-1}`; with `tightening="feedback"` the tube of the ancillary feedback (`etmpc_gym.mpc.tube`), its
  input region `U_R` and tightened inputs, and the terminal set inside the tightened sets;
- the disturbance bound up to which robust feasibility is guaranteed (an estimate with the Lipschitz
  constants; with the feedback tube as good as its rate's certificate, `AncillaryFeedback.certificate`),
  the bound after an `m`-step hold (`RobustDesign.hold_bound`, `max_hold`), with a
  `GuaranteeWarning` when the settings' bound exceeds it or a radius had to be capped.

The result is a `RobustDesign`; `RobustNMPC` copies its fields onto itself and hands them to the solver.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from etmpc_gym.errors import GuaranteeWarning, breach, warn
from etmpc_gym.mpc.constants import Constants, cached_constants
from etmpc_gym.mpc.estimation import estimate_constants
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.terminal import TerminalIngredients, continuous_terminal, discrete_terminal
from etmpc_gym.mpc.tube_search import TubeRegionData

__all__ = ["RobustDesign", "constants_cache_key", "design_robust", "estimate_region", "tube_pinned"]


@dataclass(frozen=True, eq=False)
class RobustDesign:
    """The designed sets and constants (the attributes of the same names of `RobustNMPC`).

    Attributes:
        terminal: Terminal ingredients of the OCP (inside the tightened sets).
        terminal_continuous: The continuous-time ingredients (`time_model="continuous"`), else `None`.
        terminal_for_constants: The discrete ingredients the constants were estimated with (before the
            terminal set was redone inside the tightened set).
        constants: The constants over `settings.constants_region`.
        radii: Tightening radius of every predicted state, `(N + 1,)` (the feedback's `P`-norm tube
            with `tightening="feedback"`).
        state_radii: Per-coordinate shrink of `X` for every `x_j`, `(N + 1, nx)`.
        input_radii: Per-joint shrink of the input box for every `u_j`, `(N + 1, nu)`.
        u_lower: Lower corner of the OCP's input box before its tightening (`U`, or `U_R`).
        u_upper: Its upper corner.
        robust_bound: The disturbance bound of guaranteed robust feasibility: an estimate with the
            Lipschitz tightening (sampled constants); with the feedback tube as trustworthy as its rate,
            whose kind `ancillary.certificate` names (`"falsified"` for the built-in search).
        ancillary: The ancillary feedback with `tightening="feedback"`, else `None`.
        robust_bound_terminal: Feedback tube: the bound from the terminal set's margin (else `None`).
        robust_bound_fit: Feedback tube: the largest bound whose tube fits the caps (else `None`).
        x_lower: Feedback tube: lower corner of the state region `X_R` the OCP's states are kept in
            (shrunk by `state_radii`), else `None` (`X`).
        x_upper: Its upper corner.
        horizon: Feedback tube: the horizon `N` the bounds are for.

    The bounds are as trustworthy as the tube's rate: `ancillary.certificate` says whether it is
    certified, falsified (the worst a many-start ascent found) or sampled.
    """

    terminal: TerminalIngredients
    terminal_continuous: TerminalIngredients | None
    terminal_for_constants: TerminalIngredients
    constants: Constants
    radii: np.ndarray
    state_radii: np.ndarray
    input_radii: np.ndarray
    u_lower: np.ndarray
    u_upper: np.ndarray
    robust_bound: float
    ancillary: Any = None
    robust_bound_terminal: float | None = None
    robust_bound_fit: float | None = None
    x_lower: np.ndarray | None = None
    x_upper: np.ndarray | None = None
    horizon: int | None = None

    def hold_bound(self, m: int) -> float:
        """The robust-feasibility bound after an `m`-step hold, `1 <= m <= N` (feedback tube).

        Held for `m` steps under the ancillary feedback, the state lies within `r_m` (`P`-norm) of the
        plan's `z_m`; the candidate restarted from it under the same feedback stays within `rho^j r_m`
        of `z_(j+m)`, which satisfies every tightened constraint of the new OCP because `r_(j+m) = r_j +
        rho^j r_m`, and its state at `N - m` lies within `rho^(N-m) r_m` of `z_N` in `X_f`. It enters
        `Phi` (and the terminal controller's `m` more steps end in `X_f`) when

            gamma_d (1 - rho^m)/(1 - rho) c_w1 rho^(N-m) <= (sqrt(alpha) - sqrt(alpha_v)) / c_PV,

        `c_w1 = disturbance_gain` (docs/theory.md, Section 10). The bound is the smaller of the `gamma_d`
        this allows and the tube-fit bound; `m = 1` is `robust_bound`. The rate is the design's
        (`ancillary.certificate` says how far it can be trusted).

        Raises:
            ValueError: Not a feedback-tube design, or `m` not an integer in `[1, N]`.
        """
        anc, n = self._tube("hold_bound")
        if isinstance(m, bool) or not isinstance(m, int | np.integer) or not 1 <= m <= n:
            raise ValueError(f"m must be an integer in [1, N={n}], got {m!r}")
        if m == 1:
            return float(self.robust_bound)
        rho = anc.rho
        reach = anc.disturbance_gain * (1.0 - rho**m) / (1.0 - rho) * rho ** (n - m)
        return float(min(_terminal_gap(anc, self.terminal) / reach, self.robust_bound_fit))

    def max_hold(self, gamma: float) -> int:
        """The largest `m` in `[0, N]` whose `hold_bound(m)` covers `gamma` (0: not even one step).

        A trigger that holds a plan longer than this must solve: beyond it the candidate the held plan
        leaves need not be feasible for the OCP at disturbance `gamma`.

        Raises:
            ValueError: Not a feedback-tube design, or `gamma` not finite and >= 0.
        """
        _, n = self._tube("max_hold")
        if not (isinstance(gamma, int | float | np.floating) and math.isfinite(gamma) and gamma >= 0):
            raise ValueError(f"gamma must be finite and >= 0, got {gamma!r}")
        best = 0
        for m in range(1, n + 1):
            if self.hold_bound(m) >= gamma:
                best = m
            else:
                break  # the reach grows with m while rho^(N-m) (1 - rho^m) does
        return best

    def tightened_inputs(self) -> tuple[np.ndarray, np.ndarray]:
        """The OCP's input boxes `u_j`, `j = 0..N-1`: `[u_lower + input_radii_j, u_upper - input_radii_j]`."""
        n = self.input_radii.shape[0] - 1
        return self.u_lower + self.input_radii[:n], self.u_upper - self.input_radii[:n]

    def _tube(self, what: str) -> tuple[Any, int]:
        if self.ancillary is None or self.horizon is None:
            raise ValueError(f"{what} needs a feedback-tube design (MPCSettings(tightening='feedback'))")
        return self.ancillary, int(self.horizon)


def constants_cache_key(problem: OCPProblem, settings: MPCSettings, model: Any) -> dict[str, Any]:
    """Everything the constants depend on (their cache key).

    The model's whole content (never its file name), the boxes, the goal, `dt`, the weights and the
    estimate's settings.
    """
    from etmpc_gym.cache_keys import model_content

    s = settings
    return {
        "model": model_content(model),
        "x_min": problem.x_min.tolist(),
        "x_max": problem.x_max.tolist(),
        "u_min": problem.u_min.tolist(),
        "u_max": problem.u_max.tolist(),
        "x_goal": problem.x_goal.tolist(),
        "u_goal": problem.u_goal.tolist(),
        "dt": s.dt,
        "Q": problem.Q.tolist(),
        "R": problem.R.tolist(),
        "time_model": s.time_model,
        "region": s.constants_region,
        "samples": s.constants_samples,
        "safety_factor": s.safety_factor,
        "seed": s.seed,
    }


def estimate_region(
    problem: OCPProblem,
    settings: MPCSettings,
    region: str,
    terminal: TerminalIngredients,
    terminal_c: TerminalIngredients | None,
    cache_key: dict[str, Any],
) -> Constants:
    """The constants over `region`, from the disk cache when `settings.cache` (keyed by `cache_key`)."""
    s = settings

    def compute() -> Constants:
        return estimate_constants(
            problem,
            terminal,
            terminal_c,
            region=region,
            samples=s.constants_samples,
            safety_factor=s.safety_factor,
            seed=s.seed,
        )

    return cached_constants(cache_key, compute) if s.cache else compute()


def design_robust(
    problem: OCPProblem, settings: MPCSettings, robot: Any, cache_key: dict[str, Any]
) -> RobustDesign:
    """The robust design of the OCP (module docstring).

    Args:
        problem: The OCP at the robot's goal.
        settings: The settings.
        robot: The robot (its name for the warnings, `nq` for the feedback tube).
        cache_key: `constants_cache_key(...)` of the problem (the constants' cache entry).

    Raises:
        ValueError: If a terminal design fails, or the goal input lies outside the feedback's `U_R`.
    """
    s = settings
    common = {"samples": s.constants_samples, "seed": s.seed}
    terminal = discrete_terminal(problem, **common)
    terminal_c = continuous_terminal(problem, **common) if s.time_model == "continuous" else None
    constants = estimate_region(problem, s, s.constants_region, terminal, terminal_c, cache_key)
    base = {"terminal_continuous": terminal_c, "terminal_for_constants": terminal, "constants": constants}
    if s.tightening == "feedback":
        return _design_feedback(problem, s, robot, common, base)
    radii = _lipschitz_radii(problem, s, constants)
    if s.terminal != "none" and radii[-2] > 0:
        # Phi must lie in the tightened X_{N-1}: redo the terminal set inside it.
        terminal = discrete_terminal(problem, tightening=float(radii[-2]), **common)
    if s.time_model == "discrete":
        robust_bound = constants.robust_bound_discrete(terminal, s.horizon)
    else:
        robust_bound = constants.robust_bound_continuous(terminal_c, s.prediction_time)
    if s.robust and s.disturbance_bound > robust_bound:
        warn(
            f"{breach(s.disturbance_bound, robust_bound)} of {robot.name}, estimated (N={s.horizon}, "
            f"dt={s.dt}, L_fd={constants.L_fd:.3g}): recursive feasibility is not guaranteed",
            GuaranteeWarning,
        )
    return RobustDesign(
        terminal=terminal,
        radii=radii,
        state_radii=np.outer(radii, np.ones(problem.nx)),
        input_radii=np.zeros((s.horizon + 1, problem.nu)),
        u_lower=problem.u_min.copy(),
        u_upper=problem.u_max.copy(),
        robust_bound=robust_bound,
        **base,
    )


def _lipschitz_radii(problem: OCPProblem, settings: MPCSettings, constants: Constants) -> np.ndarray:
    """The paper's open-loop radii `r_0..r_N` (discrete or continuous time), capped (with a warning)."""
    s = settings
    n = s.horizon
    if not s.robust or s.disturbance_bound == 0:
        return np.zeros(n + 1)
    if s.time_model == "discrete":
        radii = np.asarray(constants.tightening_radii(s.disturbance_bound, n), dtype=float)
    else:
        radii = np.array([constants.gamma(j * s.dt, s.disturbance_bound) for j in range(n + 1)])
    goal = problem.x_goal
    margin = float(np.min(np.minimum(goal - problem.x_min, problem.x_max - goal)))
    cap = s.max_tightening * margin
    if np.any(~np.isfinite(radii) | (radii > cap)):
        first = int(np.argmax(~np.isfinite(radii) | (radii > cap)))
        warn(
            f"tightening radius exceeds {s.max_tightening:g} of the goal's margin to X from "
            f"step {first} on (r_{first} = {radii[first]:.3g}, L_fd = {constants.L_fd:.3g}): capped at "
            f"{cap:.3g}; constraint satisfaction under the disturbance is no longer guaranteed",
            GuaranteeWarning,
        )
        radii = np.where(np.isfinite(radii), np.minimum(radii, cap), cap)
    return radii


def _tube_data(problem: OCPProblem, settings: MPCSettings, robot: Any) -> TubeRegionData:
    """The boxes, goal, start, inertia and gravity torques the tube's regions are made from."""
    import pinocchio as pin

    p, nq = problem, robot.nq
    data = robot.model.createData()
    q_goal = p.x_goal[:nq]
    M = np.asarray(pin.crba(robot.model, data, q_goal), dtype=float)
    M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
    start = np.asarray(robot.x_start, dtype=float)
    u_start = np.asarray(pin.computeGeneralizedGravity(robot.model, data, start[:nq]), dtype=float)
    fraction = settings.feedback_input_fraction
    return TubeRegionData(
        x_min=p.x_min,
        x_max=p.x_max,
        u_min=p.u_min,
        u_max=p.u_max,
        x_goal=p.x_goal,
        u_goal=p.u_goal,
        x_start=start,
        u_start=u_start,
        mass_matrix=M,
        horizon_time=settings.horizon * settings.dt,
        input_fraction=None
        if fraction is None
        else np.broadcast_to(np.asarray(fraction, float), (p.nu,)).copy(),
    )


def tube_pinned(settings: MPCSettings) -> dict[str, object]:
    """The tube's knobs the settings give (`TubeChoice` fields, `etmpc_gym.mpc.tube_search`).

    The knobs the settings leave at `None` are searched.

    A given `feedback_input_fraction` pins the gains to those it was tuned with (`omega = 15`, the identity
    metric) unless they are given as well; the state region is still searched.
    """
    s = settings
    pinned: dict[str, object] = {}
    for field, name in (
        ("omega", "feedback_omega"),
        ("metric", "feedback_metric"),
        ("position_margin", "feedback_position_margin"),
        ("velocity_fraction", "feedback_velocity_fraction"),
        ("acceleration", "feedback_acceleration"),
    ):
        value = getattr(s, name)
        if value is not None:
            pinned[field] = value if isinstance(value, str) else float(value)
    if s.feedback_input_fraction is not None:
        # A given input region keeps the gains it was tuned with (omega 15, the identity metric, each
        # unless given too); the budget is replaced by the fraction; the state region is searched.
        pinned["acceleration"] = math.inf
        pinned.setdefault("omega", 15.0)
        pinned.setdefault("metric", "identity")
    return pinned


def _design_feedback(
    problem: OCPProblem, settings: MPCSettings, robot: Any, common: dict[str, Any], base: dict[str, Any]
) -> RobustDesign:
    """`tightening="feedback"`: ancillary feedback, tube radii, tightened sets, terminal set, bound.

    See `etmpc_gym.mpc.tube`, `etmpc_gym.mpc.tube_search` and docs/theory.md, Section 10. The knobs the
    settings leave at `None` are searched; the rate is the fixed point on the tube of its own radius,
    falsified by a worst-case ascent (certified on a 2-joint arm where the certificate closes).
    """
    from etmpc_gym.mpc.tube import design_tube, fit_bound

    s, p = settings, problem
    n, gamma = s.horizon, (s.disturbance_bound if s.robust else 0.0)
    disturbed = np.arange(p.nx) if s.disturbance_target == "state" else np.arange(robot.nq, p.nx)
    anc = design_tube(
        p.F,
        _tube_data(p, s, robot),
        s.dt,
        disturbed,
        gamma=gamma,
        zeta=s.feedback_damping,
        pinned=tube_pinned(s),
        max_tightening=s.max_tightening,
        samples=s.constants_samples,
        seed=s.seed,
        safety_factor=s.safety_factor,
        cache=s.cache,
        robot_model=getattr(robot, "model", None),
    )
    if not np.all((anc.u_lo < p.u_goal) & (p.u_goal < anc.u_hi)):
        raise ValueError(
            f"the goal input {p.u_goal} is outside the feedback's input region U_R [{anc.u_lo}, "
            f"{anc.u_hi}]: raise feedback_input_fraction"
        )
    region = dataclasses.replace(p, x_min=anc.x_lo, x_max=anc.x_hi, u_min=anc.u_lo, u_max=anc.u_hi)
    tube_x = anc.state_tightening(gamma, n)
    input_radii = anc.input_tightening(gamma, n)
    state_cap = s.max_tightening * np.minimum(p.x_goal - anc.x_lo, anc.x_hi - p.x_goal)
    input_cap = s.max_tightening * np.minimum(p.u_goal - anc.u_lo, anc.u_hi - p.u_goal)
    fit = fit_bound(anc, p.x_goal, p.u_goal, s.max_tightening)
    over = np.any(tube_x > state_cap) or np.any(input_radii > input_cap)
    if over:
        warn(
            f"the feedback tube at disturbance bound {gamma:g} exceeds {s.max_tightening:g} of the goal"
            f"'s margin (tube fits up to {fit:.3g}): radii capped; constraint satisfaction under the "
            "disturbance is no longer guaranteed",
            GuaranteeWarning,
        )
        tube_x = np.minimum(tube_x, state_cap)
        input_radii = np.minimum(input_radii, input_cap)
    terminal = discrete_terminal(region, tightening=tube_x[-1], input_tightening=input_radii[-1], **common)
    terminal_bound = _terminal_gap(anc, terminal) / (anc.disturbance_gain * anc.rho ** (n - 1))
    robust_bound = min(terminal_bound, fit)
    if s.robust and gamma > robust_bound and not over:
        warn(
            f"{breach(gamma, robust_bound)} of {robot.name} (feedback tube, rho = {anc.rho:.4g}, "
            f"{anc.certificate}): recursive feasibility is not guaranteed",
            GuaranteeWarning,
        )
    return RobustDesign(
        terminal=terminal,
        radii=anc.radii(gamma, n),
        state_radii=tube_x,
        input_radii=input_radii,
        u_lower=anc.u_lo.copy(),
        u_upper=anc.u_hi.copy(),
        robust_bound=robust_bound,
        ancillary=anc,
        robust_bound_terminal=terminal_bound,
        robust_bound_fit=fit,
        x_lower=anc.x_lo.copy(),
        x_upper=anc.x_hi.copy(),
        horizon=n,
        **base,
    )


def _terminal_gap(anc: Any, terminal: TerminalIngredients) -> float:
    """`(sqrt(alpha) - sqrt(alpha_v)) / c_PV`: the `P`-norm room from `X_f` to the edge of `Phi`.

    `c_PV^2 = lambda_max(P^-1/2 P_V P^-1/2)`: a deviation of `P`-norm `d` changes `sqrt(V)` by at most
    `c_PV d`.
    """
    P_inv_half = np.linalg.inv(np.linalg.cholesky(anc.P)).T
    c_pv = math.sqrt(float(np.linalg.eigvalsh(P_inv_half.T @ terminal.P @ P_inv_half).max()))
    return (math.sqrt(terminal.alpha) - math.sqrt(terminal.alpha_v)) / c_pv
