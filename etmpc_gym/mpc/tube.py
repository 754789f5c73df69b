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
target (an energy-like weight) and `S` the identity or the mass matrix at the goal (`metric_matrix`).

**The rate (falsified).** `rho` bounds, over `(z, v)` in `X_R x U_R` and `e` in the tube `{||e||_P <= r}`,
`||P^1/2 J P^-1/2||_2`, `J = dF/dx + dF/du K(z, v)` at `(z + e, v + K(z, v) e)`: the mean-value theorem along
the segment from the plan to the state bounds the error's growth by the supremum of that norm (the
segment lies in the region when its ends do: boxes are convex). The value used is the worst found by
seeded samples and a many-start projected-gradient ascent from the worst of them
(`etmpc_gym.mpc.tube_rates`), with the safety factor on its margin, `rho = 1 - (1 - rho_found) /
safety_factor`, on the tube of its own radius (a fixed point). It is an estimate that no local search
could beat (`AncillaryFeedback.certificate == "falsified"`), not a proof; `etmpc_gym.mpc.tube_certify`
proves such bounds by interval arithmetic where the enclosures are tight enough (not on an arm's RK4 map).

**The regions `X_R` and `U_R`.** Where opposite extreme torques accelerate a light distal link within one
step, or the configuration moves far from where the gain was linearised, the RK4 map is far from its
linearisation and no gain linearised at the step's start contracts (Panda's sampled rate is 1.65 at rest
over its whole position box). The rate is therefore bounded over a design region, and the OCP keeps its
plan there: its states in `X_R` shrunk by the tube, its inputs in `U_R` shrunk by the feedback's largest
torque, so the state stays in `X_R` and the applied input in `U_R` (inside `U`). `U_R` is centred on the
goal's input (its gravity torque; `input_region`): that torque headroom is the same on both sides of where
the arm holds still. The knobs (metric, `omega`, `X_R`'s position margin and velocity fraction, `U_R`'s
acceleration budget or a given fraction) are searched by `design_tube` (`etmpc_gym.mpc.tube_search`).

**The design.** `AncillaryFeedback` (`etmpc_gym.mpc.ancillary`) holds it. With `cache=True` it is stored on
disk (`etmpc_gym.mpc.ancillary.cached_ancillary`, the `ancillary` section of `etmpc_gym.cache`), keyed by
the serialised RK4 map and every argument (for `design_tube`: the regions' data, the pinned knobs, the
grids and the screening's sizes as well).
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np

from etmpc_gym._validation import finite_vector
from etmpc_gym.mpc.ancillary import AncillaryFeedback, cached_ancillary, gain_function
from etmpc_gym.mpc.tube_rates import RateModel, Region, fixed_point_rate, sqrtm_pair
from etmpc_gym.mpc.tube_search import (
    ACCELERATIONS,
    FINALISTS,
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

__all__ = [
    "CERTIFY_MAX_NQ",
    "design_ancillary",
    "design_tube",
    "fit_bound",
    "input_region",
    "metric_matrix",
    "pd_error_dynamics",
    "rate_model",
]


def pd_error_dynamics(nq: int, dt: float, omega: float, zeta: float) -> np.ndarray:
    """`A* = expm(Ac dt)`, `Ac = [[0, I], [-omega^2 I, -2 zeta omega I]]`: the discretised PD error system."""
    nx = 2 * nq
    Ac = np.zeros((nx, nx))
    Ac[:nq, nq:] = np.eye(nq)
    Ac[nq:, :nq] = -(omega**2) * np.eye(nq)
    Ac[nq:, nq:] = -2.0 * zeta * omega * np.eye(nq)
    # Scaling and squaring of the Taylor series (the norm of Ac dt is small for the gains used).
    squarings = max(0, math.ceil(math.log2(max(np.linalg.norm(Ac * dt, 1), 1e-16))) + 4)
    M = Ac * dt / 2**squarings
    result, term = np.eye(nx), np.eye(nx)
    for k in range(1, 20):
        term = term @ M / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def input_region(
    u_min: np.ndarray, u_max: np.ndarray, fraction: float | np.ndarray, centre: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """`U_R`: the box of `fraction` times the size of `U = [u_min, u_max]` about `centre`, inside `U`.

    Centred on the goal's input, the feedback's torque headroom is the same on both sides of where the
    arm holds still (a shoulder holding its link against gravity has most of it on one side of U's
    centre); a box that would leave `U` is shifted back inside it, keeping its size.

    Args:
        u_min: Lower corner of `U`.
        u_max: Upper corner of `U`.
        fraction: Size of `U_R` relative to `U`, in `(0, 1]`: one number or one per joint.
        centre: Its centre, `(nu,)`; `None` for the centre of `U`.

    Returns:
        The lower and upper corners of `U_R`.

    Raises:
        ValueError: If `centre` has the wrong shape or is not finite.
    """
    u_min, u_max = np.asarray(u_min, dtype=float), np.asarray(u_max, dtype=float)
    half = np.broadcast_to(np.asarray(fraction, dtype=float), u_min.shape) * (u_max - u_min) / 2
    if centre is None:
        middle = (u_min + u_max) / 2
    else:
        middle = np.clip(finite_vector(centre, u_min.size, "centre"), u_min + half, u_max - half)
    return middle - half, middle + half


_RATE_MODELS: dict[str, RateModel] = {}


def rate_model(F: ca.Function) -> RateModel:
    """The compiled `RateModel` of `F` (kept for the process's last few maps: the search reuses it)."""
    key = F.serialize()
    if key not in _RATE_MODELS:
        if len(_RATE_MODELS) >= 4:
            _RATE_MODELS.pop(next(iter(_RATE_MODELS)))
        _RATE_MODELS[key] = RateModel(F)
    return _RATE_MODELS[key]


def metric_matrix(
    nq: int, dt: float, omega: float, zeta: float, S: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`(P, A*)`: `P = kron(P_1, S)` with `P_1 = A_1*' P_1 A_1* + diag(omega^2, 1)` (`A_1*` one joint's)."""
    from etmpc_gym.mpc.riccati import lyap_discrete

    A1 = pd_error_dynamics(1, dt, omega, zeta)
    P1 = lyap_discrete(A1, np.diag([omega**2, 1.0]))
    P = np.kron(P1, np.asarray(S, dtype=float))
    return (P + P.T) / 2, pd_error_dynamics(nq, dt, omega, zeta)


def _design(
    F: ca.Function,
    *,
    nq: int,
    dt: float,
    x_lo: np.ndarray,
    x_hi: np.ndarray,
    u_lo: np.ndarray,
    u_hi: np.ndarray,
    disturbed: np.ndarray,
    omega: float,
    zeta: float,
    S: np.ndarray,
    metric: str,
    gamma: float,
    tube_radius: float | None,
    samples: int,
    seed: int,
    safety_factor: float,
    ascent: bool,
    choice: dict | None = None,
    initial_rho: float | None = None,
    with_gain: bool = True,
) -> AncillaryFeedback:
    """One design on the checked arguments (never cached).

    `with_gain=False` builds no gain function (for a design that is only compared). With
    `tube_radius=None` the rate is the fixed point on the tube of its own radius for `gamma`
    (`etmpc_gym.mpc.tube_rates.fixed_point_rate`), else it is evaluated on the tube of that radius.
    """
    P, A_star = metric_matrix(nq, dt, omega, zeta, S)
    idx = np.asarray(disturbed, dtype=int)
    disturbance_gain = math.sqrt(float(np.linalg.eigvalsh(P[np.ix_(idx, idx)]).max()))
    model = rate_model(F)
    region = Region(np.asarray(x_lo, float), np.asarray(x_hi, float), u_lo, u_hi)
    ideal = float(np.linalg.norm(sqrtm_pair(P)[0] @ A_star @ sqrtm_pair(P)[1], 2))
    where = (
        f"over X_R x U_R (X_R = [{np.round(x_lo, 3)}, {np.round(x_hi, 3)}], U_R = [{np.round(u_lo, 3)}, "
        f"{np.round(u_hi, 3)}], omega={omega:g}, zeta={zeta:g}, metric={metric})"
    )
    if tube_radius is None:
        estimate, rho, radius, converged = fixed_point_rate(
            model,
            region,
            P,
            A_star,
            lambda r: disturbance_gain * gamma / (1.0 - r),
            samples=samples,
            seed=seed,
            safety_factor=safety_factor,
            ascent=ascent,
            initial_rho=initial_rho,
            later_samples=max(64, samples // 4),
        )
        if rho < 1 and not converged:
            raise ValueError(
                f"the ancillary feedback's rate and its tube do not reach a fixed point {where} at "
                f"disturbance {gamma:g} (rate {rho:.4g}): lower the disturbance bound"
            )
    else:
        estimate = model.estimate(
            region.with_radius(tube_radius), P, A_star, samples=samples, seed=seed, ascent=ascent
        )
        rho, radius = 1.0 - (1.0 - max(estimate.rho, ideal)) / safety_factor, float(tube_radius)
    rho_found = max(estimate.rho, ideal)
    if not (np.isfinite(rho_found) and rho_found < 1 and rho < 1):
        raise ValueError(
            f"the ancillary feedback does not contract {where}: worst rate found {rho_found:.4g} >= 1 "
            f"(sampled {estimate.rho_sampled:.4g}); lower feedback_input_fraction or change the gains"
        )
    if not np.all(np.isfinite(estimate.input_spread)):
        raise ValueError(f"the ancillary feedback's gain is not finite {where}")
    return AncillaryFeedback(
        P=P,
        A_star=A_star,
        rho=float(rho),
        rho_sampled=float(max(estimate.rho_sampled, ideal)),
        disturbance_gain=disturbance_gain,
        state_spread=np.sqrt(np.diag(np.linalg.inv(P))),
        input_spread=np.asarray(estimate.input_spread, dtype=float),
        u_lo=np.asarray(u_lo, dtype=float),
        u_hi=np.asarray(u_hi, dtype=float),
        omega=float(omega),
        zeta=float(zeta),
        _gain=gain_function(F, P, A_star) if with_gain else None,
        x_lo=np.asarray(x_lo, dtype=float),
        x_hi=np.asarray(x_hi, dtype=float),
        rho_found=float(rho_found),
        input_spread_sampled=np.asarray(estimate.input_spread_sampled, dtype=float),
        tube_radius=float(radius),
        certificate=estimate.kind,
        metric=metric,
        choice=dict(choice or {"omega": float(omega)}),
    )


def _check_gains(omega: float, zeta: float) -> None:
    if not (math.isfinite(omega) and omega > 0 and math.isfinite(zeta) and zeta > 0):
        raise ValueError(f"omega and zeta must be finite and > 0, got {omega!r}, {zeta!r}")


def design_ancillary(
    F: ca.Function,
    nq: int,
    dt: float,
    x_min: np.ndarray,
    x_max: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    disturbed: np.ndarray,
    *,
    omega: float,
    zeta: float,
    input_fraction: float | np.ndarray,
    tube_radius: float | None = 0.0,
    gamma: float = 0.0,
    samples: int = 2000,
    seed: int = 0,
    safety_factor: float = 1.1,
    centre: np.ndarray | None = None,
    metric_weight: np.ndarray | None = None,
    ascent: bool = True,
    cache: bool = False,
) -> AncillaryFeedback:
    """Design the ancillary feedback for given gains and regions, and find its contraction rate.

    The state region is `[x_min, x_max]` (pass `X_R` to keep the plan in a smaller box); the rate is
    the worst found by the samples and the worst-case ascent (`certificate="falsified"`;
    `ascent=False`: `"sampled"`), with the safety factor applied to its margin.

    Args:
        F: The RK4 map `F(x, u)`.
        nq: Number of joints (`nx = 2 nq`).
        dt: Control period (s).
        x_min: Lower corner of the state region.
        x_max: Upper corner of the state region.
        u_min: Lower corner of `U`.
        u_max: Upper corner of `U`.
        disturbed: Indices of the state components the disturbance enters (the columns of `E`).
        omega: Natural frequency of the target error dynamics (rad/s, > 0).
        zeta: Damping ratio (> 0).
        input_fraction: Size of `U_R` relative to `U`, in `(0, 1]`: one number, or one per joint.
        tube_radius: `P`-norm radius of the deviations sampled around the plan points (>= 0); `None`:
            the fixed point, the tube of the rate's own radius at disturbance `gamma`.
        gamma: The disturbance bound of the fixed point (`tube_radius=None`).
        samples: Number of samples (>= 10).
        seed: Seed of the samples.
        safety_factor: Factor (>= 1) dividing the contraction margin `1 - rho_found`.
        centre: Centre of `U_R`, `(nu,)` (the NMPC passes the goal's input, its gravity torque); `None`
            for the centre of `U`. A box that would leave `U` is shifted back inside it, keeping its size.
        metric_weight: `S` of the metric `P = kron(P_1, S)` (`etmpc_gym.mpc.tube_search`); `None`: `I`.
        ascent: Falsify the sampled maxima by the worst-case ascent.
        cache: Load the design from the disk cache, or compute and store it (`cached_ancillary`).

    Returns:
        The design.

    Raises:
        ValueError: On invalid arguments, or when the worst rate found is not below 1 (no contraction
            over the region: lower `input_fraction` or change the gains).
    """
    _check_gains(omega, zeta)
    fraction = np.broadcast_to(np.asarray(input_fraction, dtype=float), np.shape(u_min))
    if not np.all((fraction > 0) & (fraction <= 1)):
        raise ValueError(
            f"input_fraction must be in (0, 1] (one number or one per joint), got {input_fraction!r}"
        )
    if tube_radius is not None and not (math.isfinite(tube_radius) and tube_radius >= 0):
        raise ValueError(f"tube_radius must be finite and >= 0 (or None), got {tube_radius!r}")
    if not (math.isfinite(gamma) and gamma >= 0):
        raise ValueError(f"gamma must be finite and >= 0, got {gamma!r}")
    if isinstance(samples, bool) or int(samples) != samples or samples < 10:
        raise ValueError(f"samples must be an integer >= 10, got {samples!r}")
    S = np.eye(nq) if metric_weight is None else np.asarray(metric_weight, dtype=float)
    if S.shape != (nq, nq) or not np.allclose(S, S.T) or np.linalg.eigvalsh((S + S.T) / 2).min() <= 0:
        raise ValueError(f"metric_weight must be a symmetric positive definite ({nq}, {nq}) matrix")
    u_lo, u_hi = input_region(u_min, u_max, fraction, centre)
    problem = {
        "nq": int(nq),
        "dt": float(dt),
        "x_lo": np.asarray(x_min, dtype=float),
        "x_hi": np.asarray(x_max, dtype=float),
        "u_lo": u_lo,
        "u_hi": u_hi,
        "disturbed": np.asarray(disturbed, dtype=int),
        "omega": float(omega),
        "zeta": float(zeta),
        "S": S,
        "metric": "identity" if metric_weight is None else "given",
        "gamma": float(gamma),
        "tube_radius": None if tube_radius is None else float(tube_radius),
        "samples": int(samples),
        "seed": int(seed),
        "safety_factor": float(safety_factor),
        "ascent": bool(ascent),
    }
    if not cache:
        return _design(F, **problem)
    # The key holds the RK4 map itself (its serialised expression graph: the model's every mass and
    # length, dt, the integrator) and every argument of the design.
    key = {"F": F.serialize().encode(), "kind": "single", **problem}
    return cached_ancillary(key, lambda: _design(F, **problem), F)


def fit_bound(anc: AncillaryFeedback, x_goal: np.ndarray, u_goal: np.ndarray, max_tightening: float) -> float:
    """The largest disturbance whose limit tube keeps the goal within `max_tightening` of its margins.

    The margins are the goal's to `X_R` and to `U_R`; the tube's radius for every horizon is
    `c_w / (1 - rho)`, its shrink of coordinate `i` that times `state_spread_i` (inputs: `input_spread`).
    """
    state_cap = max_tightening * np.minimum(x_goal - anc.x_lo, anc.x_hi - x_goal)
    input_cap = max_tightening * np.minimum(u_goal - anc.u_lo, anc.u_hi - u_goal)
    if np.any(state_cap <= 0) or np.any(input_cap <= 0):
        return 0.0
    unit = anc.radius_limit(1.0)
    return float(
        min(
            np.min(state_cap / (unit * anc.state_spread)),
            np.min(input_cap / np.maximum(unit * anc.input_spread, 1e-300)),
        )
    )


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
) -> AncillaryFeedback:
    """The self-designed tube: search the knobs not `pinned`, keep the design with the largest fit bound.

    See `etmpc_gym.mpc.tube_search`. The screening's samples are shared by every candidate; the
    finalists are designed with the fixed-point, falsified rate. On an arm of at most `CERTIFY_MAX_NQ`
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
        cache: Load the design from the disk cache, or compute and store it.

    Raises:
        ValueError: No candidate contracts (the message lists what was tried and the rates found).
    """
    _check_gains(float(pinned.get("omega", 1.0)), zeta)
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

    def compute() -> AncillaryFeedback:
        return _search(F, data, **args)

    if not cache:
        return compute()
    key = {
        "F": F.serialize().encode(),
        "kind": "search",
        "data": {k: getattr(data, k) for k in data.__dataclass_fields__},
        "grids": {
            "metrics": METRICS,
            "omegas": OMEGAS,
            "position_margins": POSITION_MARGINS,
            "velocity_fractions": VELOCITY_FRACTIONS,
            "accelerations": ACCELERATIONS,
            "screen_samples": SCREEN_SAMPLES,
            "screen_ascent": (SCREEN_STARTS, SCREEN_STEPS),
            "finalists": FINALISTS,
            "travel_factor": TRAVEL_FACTOR,
        },
        **args,
    }
    return cached_ancillary(key, compute, F)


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
) -> AncillaryFeedback:
    """`design_tube` without the cache."""
    nq = data.nq
    model = rate_model(F)
    idx = np.asarray(disturbed, dtype=int)
    screened: dict[TubeChoice, tuple[float, float]] = {}

    def regions(choice: TubeChoice) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        x_lo, x_hi = data.state_region(choice)
        u_lo, u_hi = input_region(data.u_min, data.u_max, data.input_fraction_for(choice), data.u_goal)
        return x_lo, x_hi, u_lo, u_hi

    def screen(choice: TubeChoice) -> float:
        P, A_star = metric_matrix(nq, dt, choice.omega, zeta, data.metric_weight(choice))
        x_lo, x_hi, u_lo, u_hi = regions(choice)
        if not np.all((u_lo < data.u_goal) & (data.u_goal < u_hi)):
            screened[choice] = (math.inf, 0.0)
            return -math.inf
        region = Region(x_lo, x_hi, u_lo, u_hi)
        est = model.estimate(
            region,
            P,
            A_star,
            samples=SCREEN_SAMPLES,
            seed=seed,
            starts=SCREEN_STARTS,
            steps=SCREEN_STEPS,
            spread_ascent=False,
        )
        rho_s, spread = est.rho, est.input_spread
        if not (np.isfinite(rho_s) and rho_s < 1):
            screened[choice] = (rho_s, 0.0)
            return -min(rho_s, 1e12) if np.isfinite(rho_s) else -1e12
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
        fit = fit_bound(anc, data.x_goal, data.u_goal, max_tightening)
        screened[choice] = (rho_s, fit)
        return fit

    ranked = coordinate_search(screen, pinned)
    errors: list[str] = []

    def full(
        choice: TubeChoice, count: int, ascent: bool, initial_rho: float | None = None
    ) -> AncillaryFeedback:
        x_lo, x_hi, u_lo, u_hi = regions(choice)
        return _design(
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
            choice=_choice_record(choice, data),
            initial_rho=initial_rho,
            with_gain=ascent,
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
        reranked.append((fit_bound(anc, data.x_goal, data.u_goal, max_tightening), choice))
        first_rates[choice] = anc.rho
    best: tuple[float, AncillaryFeedback] | None = None
    order = [c for _, c in sorted(reranked, key=lambda item: -item[0])]
    order += [c for c in contenders if c not in order]
    for choice in order[: 2 * FINALISTS]:
        try:
            anc = full(choice, samples, True, first_rates.get(choice))
        except ValueError as err:
            errors.append(f"{choice.describe()}: {err}")
            continue
        best = (fit_bound(anc, data.x_goal, data.u_goal, max_tightening), anc)
        break
    if best is None:
        rates = sorted((r for r, _ in screened.values() if np.isfinite(r)), key=float)
        lowest = ", ".join(f"{r:.3g}" for r in rates[:5]) or "none finite"
        detail = "; ".join(errors[:3])
        raise ValueError(
            f"no ancillary feedback contracts: the search screened {len(screened)} of the "
            f"{grid_size(pinned)} grid points over metric {METRICS}, omega {OMEGAS}, position margin "
            f"{POSITION_MARGINS}, velocity fraction {VELOCITY_FRACTIONS}, acceleration {ACCELERATIONS} "
            f"(pinned: {pinned or 'none'}), lowest sampled rates {lowest}"
            + (f"; the finalists failed: {detail}" if detail else "")
            + ": give a smaller disturbance bound, or pin a smaller region (feedback_position_margin, "
            "feedback_velocity_fraction, feedback_acceleration)"
        )
    anc = best[1]
    if certify and nq <= CERTIFY_MAX_NQ:
        from etmpc_gym.mpc.tube_certify import certify_design

        anc = certify_design(F, anc)
    return anc


def _choice_record(choice: TubeChoice, data: TubeRegionData) -> dict:
    record = dataclasses.asdict(choice)
    record["input_fraction"] = data.input_fraction_for(choice).tolist()
    return record
