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
binds the tube-fit bound is widened per joint (`tube_stage._relieve`; a relieved finalist is compared with
its origin designed in full), and a finalist that does not contract on its own tube retreats to a smaller
region (`tube_stage._retreat`). These refinements, the square-root metric, the span box and the
gravity-relative band `|v - g(z)| <= h` (`etmpc_gym.mpc.tube_band`: the OCP then keeps its plan's inputs in
the band) belong to the extended stage of the search (`etmpc_gym.mpc.tube_stage`), which runs only where
the first does not cover the disturbance. The designs are ranked by their fit bound
(`etmpc_gym.mpc.tube_fit`).

**The design.** `AncillaryFeedback` (`etmpc_gym.mpc.ancillary`) holds it; `design_ancillary`
(`etmpc_gym.mpc.tube_feedback`) designs it for given gains and regions. With `cache=True` it is stored on
disk (`etmpc_gym.mpc.ancillary.cached_ancillary`, the `ancillary` section of `etmpc_gym.cache`), keyed by
the serialised RK4 map and every argument (for `design_tube`: the regions' data, the pinned knobs, the
grids and the screening's sizes as well).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback, cached_ancillary, cached_failure
from etmpc_gym.mpc.tube_feedback import check_gains
from etmpc_gym.mpc.tube_fit import (
    data_fit,
    design_margins,
    fit_bound,
    fit_terms,
    input_band,
    margin_fit,
    margin_terms,
)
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
    TubeRegionData,
)
from etmpc_gym.mpc.tube_stage import (
    CERTIFY_MAX_NQ,
    RELIEF_CANDIDATES,
    RELIEF_FACTOR,
    RELIEF_STEPS,
    RETREATS,
    search_stage,
)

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
            return search_stage(F, data, robot_model=robot_model, extended=extended, **args)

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
