"""The feedback tube's part of the robust design (`MPCSettings(tightening="feedback")` or `"auto"`).

`design_feedback` searches the tube (`etmpc_gym.mpc.tube.design_tube`) for the settings' knobs
(`tube_pinned`) on the regions' data of the robot (`tube_data`), tightens the state region `X_R` and the
input region `U_R` by the tube, redoes the terminal set inside them and computes the robust-feasibility
bounds (terminal, tube fit). `etmpc_gym.mpc.design.design_robust` turns the result into a `RobustDesign`,
and warns or (`tightening="auto"`) falls back to the Lipschitz tightening where the guarantee does not cover
the settings' disturbance bound.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from etmpc_gym.errors import breach
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.terminal import TerminalIngredients, discrete_terminal
from etmpc_gym.mpc.tube_search import TubeRegionData

__all__ = [
    "design_feedback",
    "terminal_gap",
    "terminal_region",
    "terminal_robust_bound",
    "tube_data",
    "tube_pinned",
]


def tube_data(problem: OCPProblem, settings: MPCSettings, robot: Any) -> TubeRegionData:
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
    data = TubeRegionData(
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
    if settings.feedback_goal_region is None:
        return data
    from etmpc_gym.mpc.tube_goal_set import goal_set_data  # the regions cover a task's goal set

    return goal_set_data(data, settings.feedback_goal_region, robot, settings.max_tightening)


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


def design_feedback(
    problem: OCPProblem, settings: MPCSettings, robot: Any, common: dict[str, Any]
) -> tuple[dict[str, Any], list[str]]:
    """The feedback tube's part of the robust design, and what its guarantee does not cover.

    Ancillary feedback, tube radii, tightened sets, terminal set and bounds (`etmpc_gym.mpc.tube`,
    `etmpc_gym.mpc.tube_search`, docs/theory.md, Section 10). The knobs the settings leave at `None` are
    searched; the rate is the fixed point on the tube of its own radius, falsified by a worst-case ascent.

    Returns:
        The `RobustDesign` fields it sets (`etmpc_gym.mpc.design`), and the messages of the
        `GuaranteeWarning`s it calls for (empty when the design covers the settings' disturbance bound):
        the caller warns them, or (`tightening="auto"`) falls back to the Lipschitz tightening.

    Raises:
        ValueError: No ancillary feedback contracts (the search says what it tried), or the goal input
            lies outside the input region.
    """
    from etmpc_gym.mpc.certify_rate import proven_disturbance
    from etmpc_gym.mpc.tube import data_fit, design_margins, design_tube, input_band

    s, p = settings, problem
    n, gamma = s.horizon, (s.disturbance_bound if s.robust else 0.0)
    disturbed = np.arange(p.nx) if s.disturbance_target == "state" else np.arange(robot.nq, p.nx)
    data = tube_data(p, s, robot)
    anc = design_tube(
        p.F,
        data,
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
    band = input_band(anc)
    region = terminal_region(p, anc, band)
    tube_x = anc.state_tightening(gamma, n)
    input_radii = anc.input_tightening(gamma, n)
    state_margin, input_margin = design_margins(anc, data)
    state_cap, input_cap = s.max_tightening * state_margin, s.max_tightening * input_margin
    fit = data_fit(anc, data, s.max_tightening)
    over = np.any(tube_x > state_cap) or np.any(input_radii > input_cap)
    issues: list[str] = []
    if over:
        issues.append(
            f"the feedback tube at disturbance bound {gamma:g} exceeds {s.max_tightening:g} of the goal"
            f"'s margin (tube fits up to {fit:.3g}): radii capped; constraint satisfaction under the "
            "disturbance is no longer guaranteed"
        )
        tube_x = np.minimum(tube_x, state_cap)
        input_radii = np.minimum(input_radii, input_cap)
    terminal = discrete_terminal(region, tightening=tube_x[-1], input_tightening=input_radii[-1], **common)
    if band is not None:
        terminal, band_issue = _banded_terminal(terminal, anc, band, input_radii, robot, s.seed)
        issues += [band_issue] if band_issue else []
    terminal_bound = terminal_robust_bound(anc, terminal, n)
    robust_bound = min(terminal_bound, fit)
    if s.robust and gamma > robust_bound and not over:
        issues.append(
            f"{breach(gamma, robust_bound)} of {robot.name} (feedback tube, rho = {anc.rho:.4g}, "
            f"{anc.certificate}): recursive feasibility is not guaranteed"
        )
    fields = dict(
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
        # the rate was searched (or proven) on the tube of radius `anc.tube_radius`: the disturbances
        # whose limit tube lies in it (`certify_rate.proven_disturbance`; at least the design's own)
        robust_bound_rate=max(gamma, proven_disturbance(anc)),
        x_lower=anc.x_lo.copy(),
        x_upper=anc.x_hi.copy(),
        horizon=n,
        tightening_used="feedback",
        certificate=anc.certificate,
    )
    return fields, issues


def terminal_region(
    problem: OCPProblem,
    anc: Any,
    band: np.ndarray | None,
    goal: tuple[np.ndarray, np.ndarray] | None = None,
) -> OCPProblem:
    """`problem` with the boxes the tube's terminal set is designed in: `X_R` and `U_R`.

    With a gravity-relative band (its half widths `band`) only half the band about the goal's input of
    `U_R`: the gravity's change over the terminal region may take the other half (`_banded_terminal`
    checks it). `goal` replaces the problem's goal `(x_goal, u_goal)`. `discrete_terminal` shrinks the
    boxes further by the tube's last radii.

    Raises:
        ValueError: The goal is not strictly inside the boxes (`OCPProblem`'s check).
    """
    x_goal, u_goal = (problem.x_goal, problem.u_goal) if goal is None else goal
    u_min, u_max = anc.u_lo, anc.u_hi
    if band is not None:
        u_min, u_max = np.maximum(u_min, u_goal - band / 2), np.minimum(u_max, u_goal + band / 2)
    return dataclasses.replace(
        problem, x_min=anc.x_lo, x_max=anc.x_hi, u_min=u_min, u_max=u_max, x_goal=x_goal, u_goal=u_goal
    )


def _banded_terminal(
    terminal: TerminalIngredients,
    anc: Any,
    band: np.ndarray,
    input_radii: np.ndarray,
    robot: Any,
    seed: int,
) -> tuple[TerminalIngredients, str]:
    """The terminal ingredients carrying the OCP's input band, and what the band's guarantee misses.

    The terminal controller keeps `|u - u_g| <= h/2 - s r` on `Phi` (its input box); the band needs
    `|u - g(q)| <= h - s r` there, which holds when the gravity's change over `Phi`, at most
    `sqrt(alpha) max ||G_i P_f^-1/2||` over `X_R`'s positions, is within `h/2`.
    """
    from etmpc_gym.mpc.tube_band import BandedTerminal, InputBand, gravity_function, gravity_spread

    nq = robot.nq
    spread = gravity_spread(robot.model, anc.x_lo[:nq], anc.x_hi[:nq], terminal.P, seed=seed)
    change = math.sqrt(terminal.alpha) * spread
    issue = ""
    if np.any(change > band / 2):
        issue = (
            f"the gravity torque changes by up to {np.round(change, 4)} over the terminal region, more "
            f"than half the input band {np.round(band / 2, 4)}: the terminal controller may leave the band"
        )
    fields = {f.name: getattr(terminal, f.name) for f in dataclasses.fields(terminal)}
    fields["input_band"] = InputBand(
        gravity_function(robot.model), band, np.asarray(input_radii, dtype=float)
    )
    return BandedTerminal(**fields), issue


def terminal_robust_bound(anc: Any, terminal: TerminalIngredients, horizon: int) -> float:
    """The terminal set's robust bound: the largest `gamma` its room covers.

    The room `terminal_gap` from `X_f` to the edge of `Phi` must hold the shift
    `disturbance_gain gamma rho^(N-1)`.
    """
    return terminal_gap(anc, terminal) / (anc.disturbance_gain * anc.rho ** (horizon - 1))


def terminal_gap(anc: Any, terminal: TerminalIngredients) -> float:
    """`(sqrt(alpha) - sqrt(alpha_v)) / c_PV`: the `P`-norm room from `X_f` to the edge of `Phi`.

    `c_PV^2 = lambda_max(P^-1/2 P_V P^-1/2)`: a deviation of `P`-norm `d` changes `sqrt(V)` by at most
    `c_PV d`.
    """
    P_inv_half = np.linalg.inv(np.linalg.cholesky(anc.P)).T
    c_pv = math.sqrt(float(np.linalg.eigvalsh(P_inv_half.T @ terminal.P @ P_inv_half).max()))
    return (math.sqrt(terminal.alpha) - math.sqrt(terminal.alpha_v)) / c_pv
