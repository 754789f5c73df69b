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
  `GuaranteeWarning` when the settings' bound exceeds it or a radius had to be capped;
- with `tightening="auto"` the feedback tube where it designs and covers the settings' disturbance bound,
  else the Lipschitz tightening, with a `GuaranteeWarning` that says why (`RobustDesign.tightening_used`,
  `certificate`, `fallback`; the feedback part is `etmpc_gym.mpc.design_feedback`).

The result is a `RobustDesign`; `RobustNMPC` copies its fields onto itself and hands them to the solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from etmpc_gym.errors import GuaranteeWarning, breach, warn
from etmpc_gym.mpc.constants import Constants, cached_constants
from etmpc_gym.mpc.design_feedback import design_feedback, terminal_gap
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
        robust_bound: The disturbance bound of guaranteed robust feasibility: an estimate with the
            Lipschitz tightening (sampled constants); with the feedback tube as trustworthy as its rate,
            whose kind `ancillary.certificate` names (`"falsified"` for the built-in search).
        ancillary: The ancillary feedback with `tightening="feedback"`, else `None`.
        robust_bound_terminal: Feedback tube: the bound from the terminal set's margin (else `None`).
        robust_bound_fit: Feedback tube: the largest bound whose tube fits the caps (else `None`).
        robust_bound_rate: Feedback tube: the largest disturbance whose limit tube lies in the tube the
            rate was searched (or proven) on (`etmpc_gym.mpc.certify_rate.proven_disturbance`, at least
            the bound the design is for), else `None`. `robust_bound` above it rests on the rate where
            nothing checked it: `backed_bound` is the smaller of the two.
        x_lower: Feedback tube: lower corner of the state region `X_R` the OCP's states are kept in
            (shrunk by `state_radii`), else `None` (`X`).
        x_upper: Its upper corner.
        horizon: Feedback tube: the horizon `N` the bounds are for.
        tightening_used: The tightening the design applies, `"lipschitz"` or `"feedback"` (with
            `tightening="auto"` the tube where it designs at the settings' bound, else the Lipschitz one).
        certificate: How far `robust_bound` can be trusted: `"estimate"` (the Lipschitz tightening's
            sampled constants) or the tube rate's kind (`ancillary.certificate`: `"falsified"`,
            `"sampled"` or `"certified"`).
        fallback: With `tightening="auto"` on the Lipschitz tightening: why the tube was not used
            (else `None`).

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
    robust_bound_rate: float | None = None
    x_lower: np.ndarray | None = None
    x_upper: np.ndarray | None = None
    horizon: int | None = None
    tightening_used: str = "lipschitz"
    certificate: str = "estimate"
    fallback: str | None = None

    @property
    def backed_bound(self) -> float:
        """`robust_bound` where the rate backs it: `min(robust_bound, robust_bound_rate)` for the tube."""
        if self.robust_bound_rate is None:
            return float(self.robust_bound)
        return float(min(self.robust_bound, self.robust_bound_rate))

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
        return float(min(terminal_gap(anc, self.terminal) / reach, self.robust_bound_fit))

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
    fallback = None
    if s.tightening == "auto" and not s.covers_disturbance:
        fallback = "no disturbance to cover: the nominal problem needs no tightening"  # exact, no warning
    elif s.tightening in ("feedback", "auto"):
        tube, fallback = _try_tube(problem, s, robot, common)
        if tube is not None:
            return RobustDesign(**tube, **base)
        warn(
            f"tightening='auto' on {robot.name} falls back to the Lipschitz tightening: {fallback}",
            GuaranteeWarning,
        )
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
        fallback=fallback,
        **base,
    )


def _try_tube(
    problem: OCPProblem, settings: MPCSettings, robot: Any, common: dict[str, Any]
) -> tuple[dict[str, Any] | None, str | None]:
    """The feedback tube's design fields, or (`tightening="auto"`) `None` and why it is not used.

    With `tightening="feedback"` the tube is used whatever it covers (its `GuaranteeWarning`s are
    issued) and a failed search raises. With `"auto"` it is used only where it designs and its
    guarantee covers the settings' disturbance bound; otherwise the reason is returned.
    """
    if settings.tightening == "auto" and settings.time_model != "discrete":
        return None, "the feedback tube needs time_model='discrete'"
    try:
        fields, issues = design_feedback(problem, settings, robot, common)
    except ValueError as err:
        if settings.tightening == "feedback":
            raise
        return None, f"no feedback tube designs ({err})"
    if settings.tightening == "auto" and issues:
        return None, "; ".join(issues)
    for message in issues:
        warn(message, GuaranteeWarning)
    return fields, None


def _lipschitz_radii(problem: OCPProblem, settings: MPCSettings, constants: Constants) -> np.ndarray:
    """The paper's open-loop radii `r_0..r_N` (discrete or continuous time), capped (with a warning)."""
    s = settings
    n = s.horizon
    if not s.covers_disturbance:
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
