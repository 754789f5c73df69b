"""The ancillary feedback for given gains and regions (`design_ancillary`): its gain and falsified rate."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback, cached_ancillary, gain_function
from etmpc_gym.mpc.tube_geometry import Region, sqrtm_pair
from etmpc_gym.mpc.tube_rates import fixed_point_rate
from etmpc_gym.mpc.tube_region import input_region, metric_matrix, rate_model

__all__ = ["check_gains", "design_ancillary", "design_once"]


def design_once(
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
    robot_model: Any = None,
    band_half: np.ndarray | None = None,
) -> AncillaryFeedback:
    """One design on the checked arguments (never cached).

    `with_gain=False` builds no gain function (for a design that is only compared). With
    `tube_radius=None` the rate is the fixed point on the tube of its own radius for `gamma`
    (`etmpc_gym.mpc.tube_rates.fixed_point_rate`), else it is evaluated on the tube of that radius.
    `robot_model`: the Pinocchio model of `F` (its analytical Jacobians; `tube_region.rate_model`).
    `band_half`: the half widths `h` of the gravity-relative band `|v - g(z)| <= h` the plan's inputs are
    kept in (`etmpc_gym.mpc.tube_band`; needs `robot_model`): the rate and the feedback's spread are then
    taken over `X_R x` the band, `[u_lo, u_hi]` stays the box the OCP keeps the inputs in as well, and the
    input spread adds the gravity's (`tube_band.gravity_spread`); the record `choice` gets `input_band`,
    `feedback_spread` and `gravity_spread`.
    """
    P, A_star = metric_matrix(nq, dt, omega, zeta, S)
    idx = np.asarray(disturbed, dtype=int)
    disturbance_gain = math.sqrt(float(np.linalg.eigvalsh(P[np.ix_(idx, idx)]).max()))
    if band_half is None:
        model = rate_model(F, robot_model, dt)
        region = Region(np.asarray(x_lo, float), np.asarray(x_hi, float), u_lo, u_hi)
    else:
        from etmpc_gym.mpc.tube_band import gravity_function

        if robot_model is None:
            raise ValueError("a gravity-relative input band needs the robot's Pinocchio model")
        band_half = np.asarray(band_half, dtype=float)
        model = rate_model(F, robot_model, dt, gravity=gravity_function(robot_model))
        region = Region(np.asarray(x_lo, float), np.asarray(x_hi, float), -band_half, band_half)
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
    spread = np.asarray(estimate.input_spread, dtype=float)
    spread_sampled = np.asarray(estimate.input_spread_sampled, dtype=float)
    record = dict(choice or {"omega": float(omega)})
    if band_half is not None:
        from etmpc_gym.mpc.tube_band import gravity_spread

        count = max(64, samples // 4)
        gravity = gravity_spread(robot_model, x_lo[:nq], x_hi[:nq], P, samples=count, seed=seed)
        record.update(
            input_band=band_half.tolist(), feedback_spread=spread.tolist(), gravity_spread=gravity.tolist()
        )
        spread, spread_sampled = spread + gravity, spread_sampled + gravity
    return AncillaryFeedback(
        P=P,
        A_star=A_star,
        rho=float(rho),
        rho_sampled=float(max(estimate.rho_sampled, ideal)),
        disturbance_gain=disturbance_gain,
        state_spread=np.sqrt(np.diag(np.linalg.inv(P))),
        input_spread=spread,
        u_lo=np.asarray(u_lo, dtype=float),
        u_hi=np.asarray(u_hi, dtype=float),
        omega=float(omega),
        zeta=float(zeta),
        _gain=gain_function(F, P, A_star) if with_gain else None,
        x_lo=np.asarray(x_lo, dtype=float),
        x_hi=np.asarray(x_hi, dtype=float),
        rho_found=float(rho_found),
        input_spread_sampled=spread_sampled,
        tube_radius=float(radius),
        certificate=estimate.kind,
        metric=metric,
        choice=record,
    )


def check_gains(omega: float, zeta: float) -> None:
    """Raise a `ValueError` unless the target's `omega` and `zeta` are finite and > 0."""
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
    check_gains(omega, zeta)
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
        return design_once(F, **problem)
    # The key holds the RK4 map itself (its serialised expression graph: the model's every mass and
    # length, dt, the integrator) and every argument of the design.
    key = {"F": F.serialize().encode(), "kind": "single", **problem}
    return cached_ancillary(key, lambda: design_once(F, **problem), F)
