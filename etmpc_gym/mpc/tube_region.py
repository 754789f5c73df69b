"""The tube's building blocks: the PD target's `A*`, the metric `P`, the input region `U_R` and rate model."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym._validation import finite_vector
from etmpc_gym.mpc.tube_jacobian import analytic_jacobians
from etmpc_gym.mpc.tube_rates import RateModel

__all__ = ["ANALYTIC_MIN_INSTRUCTIONS", "input_region", "metric_matrix", "pd_error_dynamics", "rate_model"]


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
#: Size of the CasADi closed-loop Jacobian (instructions) above which the analytical Jacobians are used:
#: CasADi's virtual machine is faster on a small arm (the 2-link arm's is 5,600 instructions, UR5's 199,000).
ANALYTIC_MIN_INSTRUCTIONS = 50_000


def rate_model(
    F: ca.Function, model: Any = None, dt: float | None = None, gravity: ca.Function | None = None
) -> RateModel:
    """The compiled `RateModel` of `F` (kept for the process's last few maps: the search reuses it).

    With the Pinocchio `model` and `dt` of which `F` is the RK4 step, the rate model of a large map
    (`ANALYTIC_MIN_INSTRUCTIONS`) evaluates its values with the analytical Jacobians
    (`etmpc_gym.mpc.tube_jacobian`), once they match `F`'s own. With `gravity` (`g(q)`) its input
    coordinate is the net torque `u - g(q)` (`RateModel`; the band of `etmpc_gym.mpc.tube_band`).
    """
    key = F.serialize() if gravity is None else F.serialize() + "|" + gravity.serialize()
    if key not in _RATE_MODELS:
        if len(_RATE_MODELS) >= 4:
            _RATE_MODELS.pop(next(iter(_RATE_MODELS)))
        _RATE_MODELS[key] = RateModel(F, gravity=gravity)
    found = _RATE_MODELS[key]
    big = found.instructions > ANALYTIC_MIN_INSTRUCTIONS
    if found.analytic is None and big and model is not None and dt is not None:
        found.analytic = analytic_jacobians(F, model, dt)
    return found


def metric_matrix(
    nq: int, dt: float, omega: float, zeta: float, S: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`(P, A*)`: `P = kron(P_1, S)` with `P_1 = A_1*' P_1 A_1* + diag(omega^2, 1)` (`A_1*` one joint's)."""
    from etmpc_gym.mpc.riccati import lyap_discrete

    A1 = pd_error_dynamics(1, dt, omega, zeta)
    P1 = lyap_discrete(A1, np.diag([omega**2, 1.0]))
    P = np.kron(P1, np.asarray(S, dtype=float))
    return (P + P.T) / 2, pd_error_dynamics(nq, dt, omega, zeta)
