"""One stage of the tube's search (`etmpc_gym.mpc.tube.design_tube`): screen, design the finalists, refine.

`search_stage` screens the grid of `etmpc_gym.mpc.tube_search` on shared samples, designs the finalists
with the fixed-point, falsified rate (`etmpc_gym.mpc.tube_feedback.design_once`) and keeps the design with
the largest fit bound (`etmpc_gym.mpc.tube_fit`). The extended stage adds the gravity-relative band, the
per-joint relief of the binding margin (`_relieve`) and the retreat of a failed finalist to a smaller
region (`_retreat`). On an arm of at most `CERTIFY_MAX_NQ` joints the chosen design is then certified when
asked (`etmpc_gym.mpc.tube_certify`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback
from etmpc_gym.mpc.tube_feedback import design_once
from etmpc_gym.mpc.tube_fit import data_fit, margin_fit, margin_terms
from etmpc_gym.mpc.tube_geometry import Region
from etmpc_gym.mpc.tube_region import metric_matrix, rate_model
from etmpc_gym.mpc.tube_search import (
    ACCELERATIONS,
    EXTENDED_METRICS,
    FINALISTS,
    INPUT_SHAPES,
    METRICS,
    OMEGAS,
    POSITION_MARGINS,
    SCREEN_SAMPLES,
    SCREEN_STARTS,
    SCREEN_STEPS,
    VELOCITY_FRACTIONS,
    TubeChoice,
    TubeRegionData,
    coordinate_search,
    grid_size,
)

__all__ = ["CERTIFY_MAX_NQ", "RELIEF_CANDIDATES", "RELIEF_FACTOR", "RELIEF_STEPS", "RETREATS", "search_stage"]

#: Relief of the binding margin (`_relieve`): candidates, the factor per step and the most steps.
RELIEF_CANDIDATES = 2
RELIEF_FACTOR = 1.5
RELIEF_STEPS = 8
#: Smaller regions tried after failed finalists (`_retreat`), at most.
RETREATS = 3

#: Largest number of joints whose design `design_tube` tries to certify.
CERTIFY_MAX_NQ = 2


def search_stage(
    F: ca.Function,
    data: TubeRegionData,
    *,
    dt: float,
    disturbed: np.ndarray,
    gamma: float,
    zeta: float,
    pinned: dict[str, object],
    max_tightening: float,
    samples: int,
    seed: int,
    safety_factor: float,
    certify: bool,
    robot_model: Any = None,
    extended: bool = False,
) -> AncillaryFeedback:
    """One stage of `design_tube` without the cache (`extended`: the second stage's grids and steps)."""
    nq = data.nq
    model = rate_model(F, robot_model, dt)
    idx = np.asarray(disturbed, dtype=int)
    screened: dict[TubeChoice, tuple[float, float]] = {}
    # The gravity-relative band needs the robot's gravity (and is made about one start and goal).
    band_model = None
    if extended and robot_model is not None and type(data) is TubeRegionData:
        from etmpc_gym.mpc.tube_band import gravity_function

        band_model = rate_model(F, robot_model, dt, gravity=gravity_function(robot_model))

    def regions(choice: TubeChoice) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        x_lo, x_hi = data.state_region(choice)
        u_lo, u_hi = data.input_region(choice)
        return x_lo, x_hi, u_lo, u_hi

    best_exact = [0.0]  # the best screened fit so far: a candidate that cannot beat it is not ascended
    pruned: set[TubeChoice] = set()

    terms: dict[TubeChoice, tuple[np.ndarray, np.ndarray]] = {}

    def fit_of(
        choice: TubeChoice,
        P: np.ndarray,
        A_star: np.ndarray,
        rho_s: float,
        spread: np.ndarray,
        band: np.ndarray | None = None,
    ) -> float:
        x_lo, x_hi, u_lo, u_hi = regions(choice)
        anc = AncillaryFeedback(
            P=P,
            A_star=A_star,
            rho=1.0 - (1.0 - rho_s) / safety_factor,
            rho_sampled=rho_s,
            disturbance_gain=math.sqrt(float(np.linalg.eigvalsh(P[np.ix_(idx, idx)]).max())),
            state_spread=np.sqrt(np.diag(np.linalg.inv(P))),
            input_spread=spread,
            u_lo=u_lo,
            u_hi=u_hi,
            omega=choice.omega,
            zeta=zeta,
            _gain=None,
            x_lo=x_lo,
            x_hi=x_hi,
        )
        margins = data.goal_margins(anc.x_lo, anc.x_hi, anc.u_lo, anc.u_hi)
        if band is not None:
            margins = (margins[0], np.minimum(margins[1], band))
        terms[choice] = margin_terms(anc, *margins, max_tightening)
        return margin_fit(anc, *margins, max_tightening)

    def screen(choice: TubeChoice, exact: bool = False) -> float:
        P, A_star = metric_matrix(nq, dt, choice.omega, zeta, data.metric_weight(choice))
        x_lo, x_hi, u_lo, u_hi = regions(choice)
        if not np.all((u_lo < data.u_goal) & (data.u_goal < u_hi)):
            screened[choice] = (math.inf, 0.0)
            return -math.inf
        region = Region(x_lo, x_hi, u_lo, u_hi)
        closed, band, gravity = model, None, 0.0
        if choice.input_shape == "band":
            band = data.band_half(choice)
            if band_model is None or band is None:
                screened[choice] = (math.inf, 0.0)
                return -math.inf
            # The rate and the feedback's spread over X_R x the band; the gravity's spread is added.
            from etmpc_gym.mpc.tube_band import gravity_spread

            closed, region = band_model, Region(x_lo, x_hi, -band, band)
            gravity = gravity_spread(robot_model, x_lo[:nq], x_hi[:nq], P, samples=SCREEN_SAMPLES, seed=seed)
        sizes = {"samples": SCREEN_SAMPLES, "seed": seed, "starts": SCREEN_STARTS, "steps": SCREEN_STEPS}
        if best_exact[0] > 0 and not exact:
            # Early rejection: the ascent only raises the rate, and the fit falls with the rate, so the
            # samples' fit bounds the screened one. Below the best so far the candidate cannot be chosen
            # (the coordinate ascent's current point is the best evaluated), and its ascent is skipped.
            est = closed.estimate(region, P, A_star, ascent=False, **sizes)
            bound = (
                fit_of(choice, P, A_star, est.rho, est.input_spread + gravity, band)
                if np.isfinite(est.rho) and est.rho < 1
                else -1.0
            )
            if bound < best_exact[0]:
                screened[choice] = (est.rho, min(bound, 0.0))
                pruned.add(choice)
                return bound
        est = closed.estimate(region, P, A_star, spread_ascent=False, **sizes)
        rho_s, spread = est.rho, est.input_spread + gravity
        if extended and gamma > 0 and np.isfinite(rho_s) and rho_s < 1:
            # One round of the fixed point: the rate on the tube its own radius gives (the finalists'
            # rate is evaluated there; a wide region whose rate contracts only on the plan fails there).
            c_w = math.sqrt(float(np.linalg.eigvalsh(P[np.ix_(idx, idx)]).max()))
            radius = c_w * gamma * safety_factor / (1.0 - rho_s)
            tube = closed.estimate(region.with_radius(radius), P, A_star, spread_ascent=False, **sizes)
            rho_s = max(rho_s, tube.rho)
        if not (np.isfinite(rho_s) and rho_s < 1):
            screened[choice] = (rho_s, 0.0)
            return -min(rho_s, 1e12) if np.isfinite(rho_s) else -1e12
        fit = fit_of(choice, P, A_star, rho_s, spread, band)
        screened[choice] = (rho_s, fit)
        best_exact[0] = max(best_exact[0], fit)
        return fit

    ranked = coordinate_search(screen, pinned, extended=extended)
    # The contenders are screened exactly: a rejected candidate whose bound ranks it among them is
    # ascended after all (its place then follows its screened fit), so that the order is the same.
    while True:
        lazy = [c for score, c in ranked if score > 0][: 4 * FINALISTS]
        lazy = [c for c in lazy if c in pruned]
        if not lazy:
            break
        exact = {c: screen(c, exact=True) for c in lazy}
        pruned.difference_update(lazy)
        ranked = sorted(((exact.get(c, score), c) for score, c in ranked), key=lambda item: -item[0])
    relieved: dict[TubeChoice, float] = {}

    def screen_once(choice: TubeChoice, exact: bool = False) -> float:
        if choice not in relieved:
            relieved[choice] = screen(choice, exact=True)
        return relieved[choice]

    if extended:
        ranked = _relieve(ranked, screen_once, terms, data, pinned)
    errors: list[str] = []

    def full(
        choice: TubeChoice, count: int, ascent: bool, initial_rho: float | None = None
    ) -> AncillaryFeedback:
        x_lo, x_hi, u_lo, u_hi = regions(choice)
        return design_once(
            F,
            nq=nq,
            dt=dt,
            x_lo=x_lo,
            x_hi=x_hi,
            u_lo=u_lo,
            u_hi=u_hi,
            disturbed=disturbed,
            omega=choice.omega,
            zeta=zeta,
            S=data.metric_weight(choice),
            metric=choice.metric,
            gamma=gamma,
            tube_radius=None,
            samples=count,
            seed=seed,
            safety_factor=safety_factor,
            ascent=ascent,
            choice=_choice_record(choice, data, extended),
            initial_rho=initial_rho,
            with_gain=ascent,
            robot_model=robot_model,
            band_half=data.band_half(choice) if band_model is not None else None,
        )

    # Rank the best screened candidates again on the tube of their own radius (sampled), then design
    # the best in full (falsified); on failure the next.
    contenders = [c for score, c in ranked if score > 0][: 4 * FINALISTS]
    reranked: list[tuple[float, TubeChoice]] = []
    first_rates: dict[TubeChoice, float] = {}
    for choice in contenders:
        if len(reranked) >= FINALISTS:
            break
        try:
            anc = full(choice, max(64, samples // 4), False)
        except ValueError as err:
            errors.append(f"{choice.describe()}: {err}")
            continue
        reranked.append((data_fit(anc, data, max_tightening), choice))
        first_rates[choice] = anc.rho
    best: tuple[float, AncillaryFeedback] | None = None
    order = [c for _, c in sorted(reranked, key=lambda item: -item[0])]
    order += [c for c in contenders if c not in order]
    attempts = order[: 2 * FINALISTS]
    tried = 0
    while tried < len(attempts) and tried < 2 * FINALISTS + (RETREATS if extended else 0):
        choice = attempts[tried]
        tried += 1
        try:
            anc = full(choice, samples, True, first_rates.get(choice))
        except ValueError as err:
            errors.append(f"{choice.describe()}: {err}")
            smaller = _retreat(choice, pinned) if extended else None
            if smaller is not None:
                # The failed finalist's smaller region is tried next, its binding margins relieved again.
                start = [(screen_once(smaller), smaller)]
                smaller = _relieve(start, screen_once, terms, data, pinned, candidates=1)[0][1]
                if smaller not in attempts:
                    attempts.insert(tried, smaller)
            continue
        best = (data_fit(anc, data, max_tightening), anc)
        origin = dataclasses.replace(choice, input_scale=None, velocity_scale=None)
        if extended and origin != choice and origin not in attempts[:tried]:
            # The relief was judged by the screening: its origin designed in full is kept if it fits more.
            try:
                plain = full(origin, samples, True, first_rates.get(origin))
            except ValueError as err:
                errors.append(f"{origin.describe()}: {err}")
            else:
                fit = data_fit(plain, data, max_tightening)
                if fit > best[0]:
                    best = (fit, plain)
        break
    if best is None:
        rates = sorted((r for r, _ in screened.values() if np.isfinite(r)), key=float)
        lowest = ", ".join(f"{r:.3g}" for r in rates[:5]) or "none finite"
        detail = "; ".join(errors[:3])
        raise ValueError(
            f"no ancillary feedback contracts: the search screened {len(screened)} of the "
            f"{grid_size(pinned, extended)} grid points over metric "
            f"{EXTENDED_METRICS if extended else METRICS}, omega {OMEGAS}, position margin "
            f"{POSITION_MARGINS}, velocity fraction {VELOCITY_FRACTIONS}, acceleration {ACCELERATIONS}"
            + (f", input shape {INPUT_SHAPES}" if extended else "")
            + f" (pinned: {pinned or 'none'}), lowest sampled rates {lowest}"
            + (f"; the finalists failed: {detail}" if detail else "")
            + ": give a smaller disturbance bound, or pin a smaller region (feedback_position_margin, "
            "feedback_velocity_fraction, feedback_acceleration)"
        )
    anc = best[1]
    if certify and nq <= CERTIFY_MAX_NQ:
        from etmpc_gym.mpc.tube_certify import certify_design

        anc = certify_design(F, anc)
    return anc


def _retreat(choice: TubeChoice, pinned: dict[str, object]) -> TubeChoice | None:
    """A failed finalist's next smaller region, or `None` when every region knob is pinned or smallest.

    The next smaller acceleration budget (its per-joint scales kept), else velocity fraction, else
    position margin, of those not pinned. The screening's short ascent at `e = 0` and one round on its
    tube can miss the worst case the full design finds on the tube of its own radius: the finalist's
    region was too large for its gains.
    """
    for axis, values in (
        ("acceleration", ACCELERATIONS),
        ("velocity_fraction", VELOCITY_FRACTIONS),
        ("position_margin", POSITION_MARGINS),
    ):
        if axis in pinned:
            continue
        value = getattr(choice, axis)
        smaller = [v for v in values if v < value]
        if smaller:
            # The per-joint scales were relieved for the larger region: they start afresh.
            return dataclasses.replace(choice, **{axis: max(smaller)}, input_scale=None, velocity_scale=None)
    return None


def _relieve(
    ranked: list[tuple[float, TubeChoice]],
    screen: Callable[..., float],
    terms: dict[TubeChoice, tuple[np.ndarray, np.ndarray]],
    data: TubeRegionData,
    pinned: dict[str, object],
    candidates: int = RELIEF_CANDIDATES,
) -> list[tuple[float, TubeChoice]]:
    """Widen, per joint, the margin that binds the fit bound of the best screened candidates.

    The fit bound is the smallest of per-coordinate terms (`fit_terms`): one joint's input margin, or one
    joint's velocity margin, usually decides it alone. From each of the `RELIEF_CANDIDATES` best
    candidates, that joint's budget torque (or velocity half width) is multiplied by `RELIEF_FACTOR`
    while the screened fit grows (at most `RELIEF_STEPS` times); a wider box raises the rate, which the
    screening sees. A binding position margin, a pinned knob (the acceleration, an explicit input
    fraction, the velocity fraction) or a box already at `X`'s or `U`'s size ends the relief.

    Returns:
        `ranked` with the relieved candidates' screened fits added, best first.
    """
    nq = data.nq
    can_input = "acceleration" not in pinned and data.input_fraction is None
    can_velocity = "velocity_fraction" not in pinned
    scores = {c: score for score, c in ranked}
    starts = [c for score, c in ranked if score > 0][:candidates]
    for current in starts:
        best = scores[current]
        for _ in range(RELIEF_STEPS):
            if current not in terms:
                break
            state, inputs = terms[current]
            coordinate = int(np.argmin(np.r_[state, inputs]))
            if coordinate < nq:
                break  # a position margin: the search's position margins decide it
            if coordinate < 2 * nq:
                if not can_velocity:
                    break
                trial = current.scaled("velocity", coordinate - nq, RELIEF_FACTOR, nq)
                if np.array_equal(data.state_region(trial)[1], data.state_region(current)[1]):
                    break
            else:
                joint = coordinate - 2 * nq
                if not can_input or not math.isfinite(current.acceleration):
                    break
                trial = current.scaled("input", joint, RELIEF_FACTOR, nq)
                band = data.band_half(trial)
                if band is not None and np.array_equal(band, data.band_half(current)):
                    break
                if band is None and np.array_equal(data.input_box(trial)[0], data.input_box(current)[0]):
                    break
            if trial not in scores:
                scores[trial] = screen(trial, exact=True)
            if not scores[trial] > best:
                break
            current, best = trial, scores[trial]
    return sorted(((score, c) for c, score in scores.items()), key=lambda item: -item[0])


def _choice_record(choice: TubeChoice, data: TubeRegionData, extended: bool) -> dict:
    """The design's record of its choice (the first stage's holds the fields it always held)."""
    record = dataclasses.asdict(choice)
    if not extended:
        for name in ("input_shape", "input_scale", "velocity_scale"):
            record.pop(name)
    record["input_fraction"] = data.input_fraction_for(choice).tolist()
    if extended:
        u_lo, u_hi = data.input_region(choice)
        record["input_centre"] = ((u_lo + u_hi) / 2).tolist()
    return record
