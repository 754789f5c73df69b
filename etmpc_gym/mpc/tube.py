"""Tightening with an ancillary feedback (`MPCSettings(tightening="feedback")`; docs/theory.md, Section 10).

The Lipschitz tightening grows like the open-loop gain of the RK4 map over `X x U`. Tube MPC (Köhler,
Müller, Allgöwer, ACC 2018) tightens with the *closed-loop* error dynamics instead: the applied input is
the plan's input plus an ancillary feedback on the deviation from the plan,

    u = v_j + K_j (x - z_j),   K_j = K(z_j, v_j),

and with an incremental Lyapunov function `||x - z||_P` that contracts at rate `rho < 1` under it, the
error after `j` steps from a solve is at most `r_j = c_w (1 - rho^j)/(1 - rho)` in the `P`-norm (`c_w =
sqrt(lambda_max(E' P E)) gamma_d` the disturbance's size in that norm), bounded for every horizon.

**The feedback: computed torque, linearised along the plan.** With a fixed gain (the LQR of the goal) the
closed loop contracts near the goal (0.93 per step in its `P`-norm on the 2-link arm) but not over the
configuration space: the inertia and the gravity gradient change with `q` (sampled rate 2.9 over `X x U`).
Computed torque, `tau = M(q)(a_ref - Kp e_q - Kd e_v) + b(q, v)`, makes the error dynamics the linear
`e'' = -Kp e_q - Kd e_v` at every `q`, in continuous time. Its discrete, plan-linearised form is used here:
with `A(z, v)`, `B(z, v)` the Jacobians of the RK4 map and `A*` the exact discretisation over `dt` of the
per-joint PD error system (`Kp = omega^2`, `Kd = 2 zeta omega`), the gain matches `A + B K` to `A*` in the
metric (weighted least squares; `B` has full column rank):

    K(z, v) = -(B' P B)^-1 B' P (A - A*).

It is affine in `x` for each plan step, so it is applied exactly as the feedback hold
(`etmpc_gym.trigger.hold`), and `K(z, z) e = 0` at a solve: a fresh plan's first input is unchanged.

**The metric.** `P = kron(P_1, S)`, `P_1` solving `P_1 = A_1*' P_1 A_1* + diag(omega^2, 1)` for one joint's
target (an energy-like weight) and `S` a power of the mass matrix at the goal: the identity, its square root
or the mass matrix itself (`etmpc_gym.mpc.tube_region.metric_matrix`, `tube_search.METRIC_EXPONENTS`).

**The rate (falsified).** `rho` bounds, over `(z, v)` in `X_R x U_R` and `e` in the tube `{||e||_P <= r}`,
`||P^1/2 J P^-1/2||_2`, `J = dF/dx + dF/du K(z, v)` at `(z + e, v + K(z, v) e)`: the mean-value theorem along
the segment from the plan to the state bounds the error's growth by the supremum of that norm (the
segment lies in the region when its ends do: boxes are convex). The value used is the worst found by
seeded samples and a many-start projected-gradient ascent from the worst of them
(`etmpc_gym.mpc.tube_rates`), with the safety factor on its margin, `rho = 1 - (1 - rho_found) /
safety_factor`, on the tube of its own radius (a fixed point). It is an estimate that no local search
could beat (`AncillaryFeedback.certificate == "falsified"`), not a proof; `etmpc_gym.mpc.certify_rate`
proves such bounds with Taylor models where the cells it needs are few (a pendulum; not yet an arm).

**The regions `X_R` and `U_R`.** Where opposite extreme torques accelerate a light distal link within one
step, or the configuration moves far from where the gain was linearised, the RK4 map is far from its
linearisation and no gain linearised at the step's start contracts (Panda's sampled rate is 1.65 at rest
over its whole position box). The rate is therefore bounded over a design region, and the OCP keeps its
plan there: its states in `X_R` shrunk by the tube, its inputs in `U_R` shrunk by the feedback's largest
torque, so the state stays in `X_R` and the applied input in `U_R` (inside `U`). `U_R` is centred on the
goal's input (its gravity torque; `etmpc_gym.mpc.tube_region.input_region`): that torque headroom is the
same on both sides of where the arm holds still. The knobs (metric, `omega`, `X_R`'s position margin and
velocity fraction, `U_R`'s acceleration budget or a given fraction and its shape, goal-centred or spanning
the gravity torques) are searched by `design_tube` (`etmpc_gym.mpc.tube_search`); the joint whose margin
binds the tube-fit bound is widened per joint (`_relieve`; a relieved finalist is compared with its origin
designed in full), and a finalist that does not contract on its own tube retreats to a smaller region
(`_retreat`). These refinements, the square-root metric, the span box and the gravity-relative band
`|v - g(z)| <= h` (`etmpc_gym.mpc.tube_band`: the OCP then keeps its plan's inputs in the band) belong to
the extended stage of the search, which runs only where the first does not cover the disturbance.

**The design.** `AncillaryFeedback` (`etmpc_gym.mpc.ancillary`) holds it; `design_ancillary`
(`etmpc_gym.mpc.tube_feedback`) designs it for given gains and regions. With `cache=True` it is stored on
disk (`etmpc_gym.mpc.ancillary.cached_ancillary`, the `ancillary` section of `etmpc_gym.cache`), keyed by
the serialised RK4 map and every argument (for `design_tube`: the regions' data, the pinned knobs, the
grids and the screening's sizes as well).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback, cached_ancillary, cached_failure
from etmpc_gym.mpc.tube_feedback import check_gains, design_once
from etmpc_gym.mpc.tube_geometry import Region
from etmpc_gym.mpc.tube_region import metric_matrix, rate_model
from etmpc_gym.mpc.tube_search import (
    ACCELERATIONS,
    EXTENDED_METRICS,
    FINALISTS,
    INPUT_SHAPES,
    METRIC_EXPONENTS,
    METRICS,
    OMEGAS,
    POSITION_MARGINS,
    SCREEN_SAMPLES,
    SCREEN_STARTS,
    SCREEN_STEPS,
    TRAVEL_FACTOR,
    VELOCITY_FRACTIONS,
    TubeChoice,
    TubeRegionData,
    coordinate_search,
    grid_size,
)

#: Relief of the binding margin (`_relieve`): candidates, the factor per step and the most steps.
RELIEF_CANDIDATES = 2
RELIEF_FACTOR = 1.5
RELIEF_STEPS = 8
#: Smaller regions tried after failed finalists (`_retreat`), at most.
RETREATS = 3

__all__ = [
    "CERTIFY_MAX_NQ",
    "data_fit",
    "design_margins",
    "design_tube",
    "fit_bound",
    "fit_terms",
    "input_band",
    "margin_fit",
    "margin_terms",
]


def fit_bound(anc: AncillaryFeedback, x_goal: np.ndarray, u_goal: np.ndarray, max_tightening: float) -> float:
    """The largest disturbance whose limit tube keeps the goal within `max_tightening` of its margins.

    The margins are the goal's to `X_R` and to `U_R`; the tube's radius for every horizon is
    `c_w / (1 - rho)`, its shrink of coordinate `i` that times `state_spread_i` (inputs: `input_spread`).
    The bound is the smallest of `fit_terms`.
    """
    state_margin = np.minimum(x_goal - anc.x_lo, anc.x_hi - x_goal)
    return margin_fit(anc, state_margin, np.minimum(u_goal - anc.u_lo, anc.u_hi - u_goal), max_tightening)


def margin_fit(
    anc: AncillaryFeedback, state_margin: np.ndarray, input_margin: np.ndarray, max_tightening: float
) -> float:
    """`fit_bound` for given margins to `X_R` and `U_R` (`TubeRegionData.goal_margins`: a goal set's)."""
    state, inputs = margin_terms(anc, state_margin, input_margin, max_tightening)
    if np.any(state <= 0) or np.any(inputs <= 0):
        return 0.0
    return float(min(np.min(state), np.min(inputs)))


def fit_terms(
    anc: AncillaryFeedback, x_goal: np.ndarray, u_goal: np.ndarray, max_tightening: float
) -> tuple[np.ndarray, np.ndarray]:
    """The disturbance each state coordinate's and each joint's input margin alone admits (`fit_bound`).

    Returns:
        `(nx,)` and `(nu,)`: the margin's `max_tightening` share over the limit tube's shrink of the
        coordinate per unit disturbance (0 where the goal has no margin).
    """
    state_margin = np.minimum(x_goal - anc.x_lo, anc.x_hi - x_goal)
    input_margin = np.minimum(u_goal - anc.u_lo, anc.u_hi - u_goal)
    return margin_terms(anc, state_margin, input_margin, max_tightening)


def margin_terms(
    anc: AncillaryFeedback, state_margin: np.ndarray, input_margin: np.ndarray, max_tightening: float
) -> tuple[np.ndarray, np.ndarray]:
    """`fit_terms` for given margins to `X_R` and `U_R` (a goal set's: `TubeRegionData.goal_margins`)."""
    state_cap = max_tightening * state_margin
    input_cap = max_tightening * input_margin
    unit = anc.radius_limit(1.0)
    state = np.where(state_cap > 0, state_cap / (unit * anc.state_spread), 0.0)
    inputs = np.where(input_cap > 0, input_cap / np.maximum(unit * anc.input_spread, 1e-300), 0.0)
    return state, inputs


def data_fit(anc: AncillaryFeedback, data: TubeRegionData, max_tightening: float) -> float:
    """`fit_bound` at the margins of `data`'s goal (or goal set) to the design's regions."""
    return margin_fit(anc, *design_margins(anc, data), max_tightening)


def input_band(anc: AncillaryFeedback) -> np.ndarray | None:
    """The half widths `h` of the design's gravity-relative input band (`tube_band`), or `None`."""
    band = (anc.choice or {}).get("input_band")
    return None if band is None else np.asarray(band, dtype=float)


def design_margins(anc: AncillaryFeedback, data: TubeRegionData) -> tuple[np.ndarray, np.ndarray]:
    """The goal's margins to `X_R` and to the inputs' region: `U_R`, and with a band also `h`.

    The goal's input is its gravity torque, so its margin to the band `|v - g(q)| <= h` is `h`.
    """
    state, inputs = data.goal_margins(anc.x_lo, anc.x_hi, anc.u_lo, anc.u_hi)
    band = input_band(anc)
    return state, inputs if band is None else np.minimum(inputs, band)


def design_tube(
    F: ca.Function,
    data: TubeRegionData,
    dt: float,
    disturbed: np.ndarray,
    *,
    gamma: float,
    zeta: float,
    pinned: dict[str, object],
    max_tightening: float,
    samples: int,
    seed: int,
    safety_factor: float,
    certify: bool = False,
    cache: bool = False,
    robot_model: Any = None,
) -> AncillaryFeedback:
    """The self-designed tube: search the knobs not `pinned`, keep the design with the largest fit bound.

    See `etmpc_gym.mpc.tube_search`. The screening's samples are shared by every candidate; the
    finalists are designed with the fixed-point, falsified rate. The search runs in two stages: the
    first over `METRICS` and the goal-centred input box; only when it finds no design, or its design's
    fit bound (`data_fit`) is below `gamma`, the extended stage runs: the square-root metric, the span box
    and the gravity-relative band (`etmpc_gym.mpc.tube_band`, with `robot_model` on a single goal), the
    screening's tube round, the per-joint relief of the binding margin (`_relieve`) and the retreat of a
    failed finalist (`_retreat`). Of the two, the design with the larger fit bound is kept. A design the
    first stage covers is therefore what the first stage alone gives (each stage is cached on its own). A
    pinned shape or metric that only the extended stage has (`input_shape`, `"sqrt_inertia"`) goes to it
    directly. On an arm of at most `CERTIFY_MAX_NQ`
    joints the chosen design's rate and input spread are then certified when `certify`
    (`etmpc_gym.mpc.tube_certify`; the certificate stays `"falsified"` when the bound it proves does
    not reach the rate used).

    Args:
        F: The RK4 map.
        data: The boxes, goal, start and inertia the regions are made from.
        dt: Control period (s).
        disturbed: Indices of the disturbed state components.
        gamma: The disturbance bound the tube is designed for (>= 0).
        zeta: Damping ratio of the target.
        pinned: Knobs given by the settings (`TubeChoice` field names); the rest are searched.
        max_tightening: The settings' cap on the tightening (the fit bound's margins).
        samples: Samples of a finalist's rate.
        seed: Seed of the samples.
        safety_factor: Factor dividing the contraction margin.
        certify: Try to certify the chosen design.
        cache: Load the design from the disk cache, or compute and store it (a search that finds no
            design is remembered too, and raises its `ValueError` again without searching).
        robot_model: The Pinocchio model of which `F` is the RK4 step over `dt` (optional): the rates'
            values then come from its analytical Jacobians (`etmpc_gym.mpc.tube_jacobian`, used only
            once they match `F`'s), which is faster and changes nothing but rounding.

    Raises:
        ValueError: No candidate contracts (the message lists what was tried and the rates found).
    """
    check_gains(float(pinned.get("omega", 1.0)), zeta)
    args = {
        "dt": float(dt),
        "disturbed": np.asarray(disturbed, dtype=int),
        "gamma": float(gamma),
        "zeta": float(zeta),
        "pinned": {k: pinned[k] for k in sorted(pinned)},
        "max_tightening": float(max_tightening),
        "samples": int(samples),
        "seed": int(seed),
        "safety_factor": float(safety_factor),
        "certify": bool(certify),
    }

    def stage(extended: bool) -> AncillaryFeedback:
        def compute() -> AncillaryFeedback:
            return _search(F, data, robot_model=robot_model, extended=extended, **args)

        if not cache:
            return compute()
        key = _cache_key(F, data, args, extended)
        if extended:
            key["band"] = robot_model is not None  # the band needs the robot's gravity
        return cached_failure(key, lambda: cached_ancillary(key, compute, F))

    if pinned.get("input_shape", "goal") != "goal" or pinned.get("metric") not in (None, *METRICS):
        return stage(True)  # a shape or metric only the extended search has
    first: AncillaryFeedback | None = None
    try:
        first = stage(False)
    except ValueError as err:
        failure = err
    else:
        if gamma <= 0 or data_fit(first, data, max_tightening) >= gamma:
            return first  # the first search covers the bound: its design, unchanged
    try:
        wider = stage(True)
    except ValueError as err:
        if first is not None:
            return first
        raise ValueError(f"{failure}; the extended search: {err}") from None
    if first is not None and data_fit(first, data, max_tightening) >= data_fit(wider, data, max_tightening):
        return first
    return wider


def _cache_key(F: ca.Function, data: TubeRegionData, args: dict[str, Any], extended: bool) -> dict[str, Any]:
    """The disk cache's key of one search stage (the first stage's is the one it always had)."""
    grids: dict[str, Any] = {
        "metrics": METRICS,
        "omegas": OMEGAS,
        "position_margins": POSITION_MARGINS,
        "velocity_fractions": VELOCITY_FRACTIONS,
        "accelerations": ACCELERATIONS,
        "screen_samples": SCREEN_SAMPLES,
        "screen_ascent": (SCREEN_STARTS, SCREEN_STEPS),
        "finalists": FINALISTS,
        "travel_factor": TRAVEL_FACTOR,
    }
    if extended:
        grids.update(
            metrics=EXTENDED_METRICS,
            metric_exponents=METRIC_EXPONENTS,
            input_shapes=INPUT_SHAPES,
            relief=(RELIEF_CANDIDATES, RELIEF_FACTOR, RELIEF_STEPS),
            retreats=RETREATS,
        )
    return {
        "F": F.serialize().encode(),
        "kind": "search-extended" if extended else "search",
        "data": {k: getattr(data, k) for k in data.__dataclass_fields__},
        "grids": grids,
        **args,
    }


#: Largest number of joints whose design `design_tube` tries to certify.
CERTIFY_MAX_NQ = 2


def _search(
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
