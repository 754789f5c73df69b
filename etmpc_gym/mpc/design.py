"""The robust design of the OCP (acados' "OCP description"): the sets and constants the solver is given.

`design_robust(problem, settings, robot)` computes, from the problem and the settings,

- the terminal ingredients (`etmpc_gym.mpc.terminal`) and, in continuous time, their continuous twin;
- the constants of the paper (`etmpc_gym.mpc.estimation`, cached on disk by `etmpc_gym.cache`);
- the tightening: with `tightening="lipschitz"` the radii `r_j = gamma_d (L_fd^j - 1) / (L_fd - 1)`
  (discrete time, the derived form of the paper's `B_j`, docs/theory.md) or `r_j = gamma(j dt)` of (5)
  (continuous time), capped at `max_tightening` of the goal's margin, with the terminal set redone inside
  `X_{N-1}`; with `tightening="feedback"` the tube of the ancillary feedback (`etmpc_gym.mpc.tube`), its
  input region `U_R` and tightened inputs, and the terminal set inside the tightened sets;
- the disturbance bound up to which robust feasibility is guaranteed (an estimate), with a
  `GuaranteeWarning` when the settings' bound exceeds it or a radius had to be capped.

The result is a `RobustDesign`; `RobustNMPC` copies its fields onto itself and hands them to the solver.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from etmpc_gym.errors import GuaranteeWarning, warn
from etmpc_gym.mpc.constants import Constants, cached_constants
from etmpc_gym.mpc.estimation import estimate_constants
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.terminal import TerminalIngredients, continuous_terminal, discrete_terminal

__all__ = ["RobustDesign", "constants_cache_key", "design_robust", "estimate_region"]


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
        robust_bound: The disturbance bound of guaranteed robust feasibility (estimate).
        ancillary: The ancillary feedback with `tightening="feedback"`, else `None`.
        robust_bound_terminal: Feedback tube: the bound from the terminal set's margin (else `None`).
        robust_bound_fit: Feedback tube: the largest bound whose tube fits the caps (else `None`).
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
            f"disturbance bound {s.disturbance_bound:g} exceeds the estimated robust-feasibility bound "
            f"{robust_bound:.3g} of {robot.name} (N={s.horizon}, dt={s.dt}, L_fd="
            f"{constants.L_fd:.3g}): recursive feasibility is not guaranteed",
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


def _design_feedback(
    problem: OCPProblem, settings: MPCSettings, robot: Any, common: dict[str, Any], base: dict[str, Any]
) -> RobustDesign:
    """`tightening="feedback"`: ancillary feedback, tube radii, tightened sets, terminal set, bound.

    See `etmpc_gym.mpc.tube` and docs/theory.md, Section 10. The contraction rate is estimated twice:
    at the plan points, then with deviations sampled in the tube that first rate gives.
    """
    from etmpc_gym.mpc.tube import design_ancillary

    s, p = settings, problem
    n, gamma = s.horizon, (s.disturbance_bound if s.robust else 0.0)
    disturbed = np.arange(p.nx) if s.disturbance_target == "state" else np.arange(robot.nq, p.nx)
    design = {
        "omega": s.feedback_omega,
        "zeta": s.feedback_damping,
        "input_fraction": np.asarray(s.feedback_input_fraction, dtype=float),
        "samples": s.constants_samples,
        "seed": s.seed,
        "safety_factor": s.safety_factor,
        "centre": p.u_goal,  # U_R about the goal's gravity torque: symmetric feedback headroom
        "cache": s.cache,
    }
    args = (p.F, robot.nq, s.dt, p.x_min, p.x_max, p.u_min, p.u_max, disturbed)
    anc = design_ancillary(*args, tube_radius=0.0, **design)
    if gamma > 0:
        anc = design_ancillary(*args, tube_radius=anc.radius_limit(gamma), **design)
    if not np.all((anc.u_lo < p.u_goal) & (p.u_goal < anc.u_hi)):
        raise ValueError(
            f"the goal input {p.u_goal} is outside the feedback's input region U_R [{anc.u_lo}, "
            f"{anc.u_hi}]: raise feedback_input_fraction"
        )
    state_radii = anc.state_tightening(gamma, n)
    input_radii = anc.input_tightening(gamma, n)
    state_cap = s.max_tightening * np.minimum(p.x_goal - p.x_min, p.x_max - p.x_goal)
    input_cap = s.max_tightening * np.minimum(p.u_goal - anc.u_lo, anc.u_hi - p.u_goal)
    # Largest disturbance whose tube (every N: the limit radius) keeps the goal inside the caps.
    unit = anc.radius_limit(1.0)
    fit = min(
        float(np.min(state_cap / (unit * anc.state_spread))),
        float(np.min(input_cap / np.maximum(unit * anc.input_spread, 1e-300))),
    )
    over = np.any(state_radii > state_cap) or np.any(input_radii > input_cap)
    if over:
        warn(
            f"the feedback tube at disturbance bound {gamma:g} exceeds {s.max_tightening:g} of the goal"
            f"'s margin (tube fits up to {fit:.3g}): radii capped; constraint satisfaction under the "
            "disturbance is no longer guaranteed",
            GuaranteeWarning,
        )
        state_radii = np.minimum(state_radii, state_cap)
        input_radii = np.minimum(input_radii, input_cap)
    terminal = discrete_terminal(
        dataclasses.replace(p, u_min=anc.u_lo, u_max=anc.u_hi),
        tightening=state_radii[-1],
        input_tightening=input_radii[-1],
        **common,
    )
    # The shifted candidate's state at N-1 lies within rho^(N-1) c_w (P-norm) of x_N in X_f; in V's
    # norm within c_PV times that; it is in Phi when sqrt(alpha_v) + that <= sqrt(alpha).
    P_inv_half = np.linalg.inv(np.linalg.cholesky(anc.P)).T
    c_pv = math.sqrt(float(np.linalg.eigvalsh(P_inv_half.T @ terminal.P @ P_inv_half).max()))
    gap = math.sqrt(terminal.alpha) - math.sqrt(terminal.alpha_v)
    terminal_bound = gap / (c_pv * anc.disturbance_gain * anc.rho ** (n - 1))
    robust_bound = min(terminal_bound, fit)
    if s.robust and gamma > robust_bound and not over:
        warn(
            f"disturbance bound {gamma:g} exceeds the estimated robust-feasibility bound "
            f"{robust_bound:.3g} of {robot.name} (feedback tube, rho = {anc.rho:.4g}): recursive "
            "feasibility is not guaranteed",
            GuaranteeWarning,
        )
    return RobustDesign(
        terminal=terminal,
        radii=anc.radii(gamma, n),
        state_radii=state_radii,
        input_radii=input_radii,
        u_lower=anc.u_lo.copy(),
        u_upper=anc.u_hi.copy(),
        robust_bound=robust_bound,
        ancillary=anc,
        robust_bound_terminal=terminal_bound,
        robust_bound_fit=fit,
        **base,
    )
