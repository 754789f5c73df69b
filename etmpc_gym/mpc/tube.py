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

**The metric.** `P` solves `P = A*' P A* + diag(omega^2 I, I)` (an energy-like weight): `||A*||_P` is the
ideal rate (0.916 for `omega = 6`, `zeta = 1`, `dt = 0.05`).

**The rate (estimated).** `rho` is the sampled maximum, over `(z, v)` uniform in `X x U_R` and `e`
uniform in the tube `{||e||_P <= r_inf}`, of `||P^1/2 J P^-1/2||_2`, `J = dF/dx + dF/du K(z, v)` at
`(z + e, v + K(z, v) e)`: the mean-value theorem along the segment from the plan to the state bounds the
error's growth by the supremum of that norm (the segment lies in `X x U_R` when its ends do: boxes are
convex). The margin is shrunk by the safety factor, `rho = 1 - (1 - rho_sampled)/safety_factor`. A sampled
maximum can only underestimate the supremum; certifying it would need an upper bound of the Jacobian's
`P`-norm over the region (interval arithmetic on the second derivatives of the RK4 map).

**The input region `U_R`.** Where opposite extreme torques accelerate a light distal link within one step
the RK4 map is far from its linearisation, and no gain linearised at the step's start contracts (the
2-link arm's sampled rate is 1.15 over all of `U`, 0.98 over half of it). The contraction is therefore
estimated over `U_R`, a box of `input_fraction` times the size of `U` about the goal's input (its gravity
torque; `input_region`), and the OCP's inputs are restricted to `U_R` tightened by the feedback's largest
torque: the applied input then stays in `U_R` (inside `U`), which is the torque headroom computed torque
costs. Centred on the goal's input, that headroom is the same on both sides of where the arm holds still.

**The design.** `AncillaryFeedback` (`etmpc_gym.mpc.ancillary`) holds it. With `cache=True` it is stored on
disk (`etmpc_gym.mpc.ancillary.cached_ancillary`, the `ancillary` section of `etmpc_gym.cache`), keyed by
the serialised RK4 map and every argument.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from etmpc_gym._validation import finite_vector
from etmpc_gym.mpc.ancillary import AncillaryFeedback, cached_ancillary, gain_function

__all__ = ["design_ancillary", "input_region", "pd_error_dynamics"]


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


def _sqrtm(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, V = np.linalg.eigh(P)
    return (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T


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
    tube_radius: float,
    samples: int = 2000,
    seed: int = 0,
    safety_factor: float = 1.1,
    centre: np.ndarray | None = None,
    cache: bool = False,
) -> AncillaryFeedback:
    """Design the ancillary feedback and estimate its contraction rate (module docstring).

    Args:
        F: The RK4 map `F(x, u)`.
        nq: Number of joints (`nx = 2 nq`).
        dt: Control period (s).
        x_min: Lower corner of `X`.
        x_max: Upper corner of `X`.
        u_min: Lower corner of `U`.
        u_max: Upper corner of `U`.
        disturbed: Indices of the state components the disturbance enters (the columns of `E`).
        omega: Natural frequency of the target error dynamics (rad/s, > 0).
        zeta: Damping ratio (> 0).
        input_fraction: Size of `U_R` relative to `U`, in `(0, 1]`: one number, or one per joint.
        tube_radius: `P`-norm radius of the deviations sampled around the plan points (>= 0).
        samples: Number of samples (>= 10).
        seed: Seed of the samples.
        safety_factor: Factor (>= 1) dividing the sampled contraction margin `1 - rho_sampled`.
        centre: Centre of `U_R`, `(nu,)` (the NMPC passes the goal's input, its gravity torque); `None`
            for the centre of `U`. A box that would leave `U` is shifted back inside it, keeping its size.
        cache: Load the design from the disk cache, or compute and store it (`cached_ancillary`).

    Returns:
        The design.

    Raises:
        ValueError: On invalid arguments, or when the sampled rate is not below 1 (no contraction over
            the region: lower `input_fraction` or change the gains).
    """
    if not (math.isfinite(omega) and omega > 0 and math.isfinite(zeta) and zeta > 0):
        raise ValueError(f"omega and zeta must be finite and > 0, got {omega!r}, {zeta!r}")
    fraction = np.broadcast_to(np.asarray(input_fraction, dtype=float), np.shape(u_min))
    if not np.all((fraction > 0) & (fraction <= 1)):
        raise ValueError(
            f"input_fraction must be in (0, 1] (one number or one per joint), got {input_fraction!r}"
        )
    if not (math.isfinite(tube_radius) and tube_radius >= 0):
        raise ValueError(f"tube_radius must be finite and >= 0, got {tube_radius!r}")
    u_lo, u_hi = input_region(u_min, u_max, fraction, centre)
    problem = {
        "nq": int(nq),
        "dt": float(dt),
        "x_min": np.asarray(x_min, dtype=float),
        "x_max": np.asarray(x_max, dtype=float),
        "u_lo": u_lo,
        "u_hi": u_hi,
        "disturbed": np.asarray(disturbed, dtype=int),
        "omega": float(omega),
        "zeta": float(zeta),
        "tube_radius": float(tube_radius),
        "samples": int(samples),
        "seed": int(seed),
        "safety_factor": float(safety_factor),
    }
    if not cache:
        return _design(F, **problem)
    # The key holds the RK4 map itself (its serialised expression graph: the model's every mass and
    # length, dt, the integrator) and every argument of the design.
    key = {"F": F.serialize().encode(), **problem}
    return cached_ancillary(key, lambda: _design(F, **problem), F)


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


def _design(
    F: ca.Function,
    *,
    nq: int,
    dt: float,
    x_min: np.ndarray,
    x_max: np.ndarray,
    u_lo: np.ndarray,
    u_hi: np.ndarray,
    disturbed: np.ndarray,
    omega: float,
    zeta: float,
    tube_radius: float,
    samples: int,
    seed: int,
    safety_factor: float,
) -> AncillaryFeedback:
    """`design_ancillary` on the checked arguments, with `U_R = [u_lo, u_hi]` (never cached)."""
    nx, nu = 2 * nq, F.size1_in(1)
    A_star = pd_error_dynamics(nq, dt, omega, zeta)
    weight = np.diag(np.r_[np.full(nq, omega**2), np.ones(nq)])
    from etmpc_gym.mpc.riccati import lyap_discrete as _lyap_discrete

    P = _lyap_discrete(A_star, weight)
    P_half, P_inv_half = _sqrtm(P)
    gain = gain_function(F, P, A_star)

    z, v, e = ca.SX.sym("z", nx), ca.SX.sym("v", nu), ca.SX.sym("e", nx)
    K = gain(z, v)
    x_next = F(z + e, v + ca.mtimes(K, e))
    closed = ca.Function("ancillary_closed_loop", [z, v, e], [ca.jacobian(x_next, e), K])
    rng = np.random.default_rng(seed)
    Z = rng.uniform(x_min, x_max, (samples, nx))
    V = rng.uniform(u_lo, u_hi, (samples, nu))
    D = rng.standard_normal((samples, nx))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    D *= rng.uniform(size=(samples, 1)) ** (1.0 / nx)
    D[: samples // 4] = 0.0  # the plan points themselves
    E_samples = tube_radius * D @ P_inv_half
    J, Ks = closed.map(samples, "thread", 2)(Z.T, V.T, E_samples.T)
    J = np.array(J).reshape(nx, samples, nx).transpose(1, 0, 2)
    Ks = np.array(Ks).reshape(nu, samples, nx).transpose(1, 0, 2)
    rates = np.linalg.norm(P_half @ J @ P_inv_half, 2, axis=(1, 2))
    rates = np.append(rates, np.linalg.norm(P_half @ A_star @ P_inv_half, 2))
    if not np.all(np.isfinite(rates)):
        raise ValueError("the ancillary closed loop's Jacobian is not finite at some samples")
    rho_sampled = float(rates.max())
    if rho_sampled >= 1:
        raise ValueError(
            f"the ancillary feedback does not contract over X x U_R (sampled rate {rho_sampled:.4g} >= 1 "
            f"over U_R = [{u_lo}, {u_hi}], omega={omega:g}, zeta={zeta:g}): lower "
            "feedback_input_fraction or change the gains"
        )
    rho = 1.0 - (1.0 - rho_sampled) / safety_factor
    idx = np.asarray(disturbed, dtype=int)
    disturbance_gain = math.sqrt(float(np.linalg.eigvalsh(P[np.ix_(idx, idx)]).max()))
    input_spread = np.linalg.norm(Ks @ P_inv_half, axis=2).max(axis=0)
    return AncillaryFeedback(
        P=P,
        A_star=A_star,
        rho=rho,
        rho_sampled=rho_sampled,
        disturbance_gain=disturbance_gain,
        state_spread=np.sqrt(np.diag(np.linalg.inv(P))),
        input_spread=input_spread,
        u_lo=u_lo,
        u_hi=u_hi,
        omega=float(omega),
        zeta=float(zeta),
        _gain=gain,
    )
