"""The worst-case ascent of the tube's rate and input spread: it falsifies a sampled maximum.

A sampled maximum of the rate `g(z, v, e) = ||P^1/2 J P^-1/2||_2` or of a joint's input spread
`||K_i(z, v) P^-1/2||` (`etmpc_gym.mpc.tube_rates.RateModel.estimate`) can only underestimate its
supremum over the design region. From the worst samples, a many-start projected-gradient ascent looks for
larger values:

- `ascend_rate`: the gradient of `||P^1/2 J P^-1/2 y||^2` for the top right singular vector `y`
  (Danskin's theorem), CasADi's exact one, or with the analytical Jacobians the forward difference of the
  same function; the iterates live in the box's unit coordinates and the tube's unit ball
  `d = P^1/2 e / r`, each step projected back onto both;
- `ascend_spread`: the gradient of `||K_i P^-1/2||^2` over `X_R x U_R` (the gain does not depend on the
  deviation), row by row for the joint each start is for.

An iterate is kept only where it raises the value; its step grows then, and shrinks otherwise. The
largest value reached is still a lower bound of the supremum, not a certificate.
"""

from __future__ import annotations

import math
from typing import Protocol

import casadi as ca
import numpy as np

from etmpc_gym.mpc.tube_geometry import Region, design_gains, sqrtm_pair
from etmpc_gym.mpc.tube_jacobian import RK4Jacobians

__all__ = ["ASCENT_STARTS", "ASCENT_STEPS", "ClosedLoopModel", "ascend_rate", "ascend_spread"]

#: Starts of the rate's ascent (the worst samples) and its iterations (the spread's runs half as many).
ASCENT_STARTS = 32
ASCENT_STEPS = 25
# Initial step (relative to the region's widths), its decay per rejection and growth per acceptance.
_ASCENT_STEP0 = 0.05
_ASCENT_SHRINK = 0.5
_ASCENT_GROW = 1.3
# Forward-difference step of the ascent's gradient with the analytical Jacobians, relative to each
# coordinate's scale (the region's width; the tube's largest deviation for the deviation).
_FD_STEP = 1e-7


class ClosedLoopModel(Protocol):
    """What the ascent evaluates: `etmpc_gym.mpc.tube_rates.RateModel` is one.

    Attributes:
        nx: State dimension.
        nu: Input dimension.
        analytic: The analytical Jacobians of the RK4 map, `(Z, V) -> (A, B)`, or `None` (CasADi's).
    """

    nx: int
    nu: int
    analytic: RK4Jacobians | None

    def jacobians(
        self,
        Z: np.ndarray,
        V: np.ndarray,
        E: np.ndarray,
        P: np.ndarray,
        A_star: np.ndarray,
        keep: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The closed-loop Jacobians `J (n, nx, nx)` and gains `K (n, nu, nx)` at the rows."""
        ...

    def mapped(self, name: str, n: int) -> ca.Function:
        """The CasADi function `"closed"`, `"rate"` or `"spread"` mapped over `n` points."""
        ...


def ascend_rate(
    model: ClosedLoopModel,
    region: Region,
    P: np.ndarray,
    A_star: np.ndarray,
    Z: np.ndarray,
    V: np.ndarray,
    E: np.ndarray,
    steps: int = ASCENT_STEPS,
) -> float:
    """Projected-gradient ascent of `g` from the rows of `Z, V, E`; the largest value reached.

    The gradient is of `||P^1/2 J P^-1/2 y||^2` at the current top right singular vector `y`:
    CasADi's exact one, or with the analytical Jacobians the forward difference of the same function
    (`_rate_gradient_fd`, steps of `_FD_STEP` of each coordinate's scale).

    Args:
        model: The compiled rate model (its Jacobians and CasADi gradients).
        region: The boxes and the tube's radius.
        P: The metric.
        A_star: The target error dynamics.
        Z: The starts' plan states, `(n, nx)`.
        V: Their plan inputs, `(n, nu)`.
        E: Their deviations in the tube, `(n, nx)`.
        steps: Iterations.

    Returns:
        The largest rate reached (`inf` when an iterate's Jacobian is not finite).
    """
    P_half, P_inv_half = sqrtm_pair(P)
    n, nx = Z.shape
    lo = np.r_[region.x_lo, region.u_lo]
    width = np.r_[region.x_hi - region.x_lo, region.u_hi - region.u_lo]
    # Work in the box's unit coordinates and the tube's unit ball: d = P^1/2 e / r.
    p = (np.c_[Z, V] - lo) / width
    d = E @ P_half / region.radius if region.radius > 0 else np.zeros((n, nx))
    step = np.full(n, _ASCENT_STEP0)
    args = (ca.DM(P_half), ca.DM(P_inv_half), ca.DM(P), ca.DM(A_star))

    def evaluate(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        zv = lo + p * width
        z, v, e = zv[:, :nx], zv[:, nx:], region.radius * d @ P_inv_half
        J, _ = model.jacobians(z, v, e, P, A_star)
        with np.errstate(invalid="ignore", over="ignore"):
            ok = np.all(np.isfinite(J), axis=(1, 2))
            _, s, Vt = np.linalg.svd(P_half @ np.where(ok[:, None, None], J, 0.0) @ P_inv_half)
        value = np.where(ok, s[:, 0], np.inf)
        return value, (z, v, e, Vt[:, 0, :]), ok

    def gradient(point: tuple, rows: np.ndarray) -> np.ndarray:
        """CasADi's gradient at the `rows` only (the iterates that are kept)."""
        z, v, e, y = (a[rows] for a in point)
        out = np.zeros((int(np.count_nonzero(rows)), 2 * nx + model.nu))
        if not out.shape[0]:
            return out
        if model.analytic is not None:
            return _rate_gradient_fd(model, z, v, e, y, P_half, P_inv_half, P, A_star, width)
        _, g = model.mapped("rate", out.shape[0])(z.T, v.T, e.T, y.T, *args)
        out[:] = np.array(g).T
        return out

    best, point, ok = evaluate(p, d)
    grad = gradient(point, np.ones(n, dtype=bool))
    top = float(np.max(best))
    for _ in range(steps):
        if not np.isfinite(top):
            return top
        g_zv = grad[:, : nx + model.nu] * width  # chain rule into unit coordinates
        g_d = grad[:, nx + model.nu :] @ P_inv_half.T * region.radius
        g_all = np.c_[g_zv, g_d if region.radius > 0 else np.zeros_like(g_d)]
        norm = np.linalg.norm(g_all, axis=1, keepdims=True)
        direction = g_all / np.maximum(norm, 1e-300)
        trial_p = np.clip(p + step[:, None] * direction[:, : nx + model.nu], 0.0, 1.0)
        trial_d = d + step[:, None] * direction[:, nx + model.nu :]
        trial_d /= np.maximum(1.0, np.linalg.norm(trial_d, axis=1, keepdims=True))
        value, point, ok = evaluate(trial_p, trial_d)
        better = ok & (value > best)
        p[better], d[better], grad[better] = trial_p[better], trial_d[better], gradient(point, better)
        best[better] = value[better]
        top = max(top, float(np.max(np.where(ok, value, -np.inf))), float(np.max(best)))
        if np.any(~ok):
            return math.inf
        step = np.where(better, step * _ASCENT_GROW, step * _ASCENT_SHRINK)
        if np.all(step < 1e-4):
            break
    return top


def _rate_gradient_fd(
    model: ClosedLoopModel,
    z: np.ndarray,
    v: np.ndarray,
    e: np.ndarray,
    y: np.ndarray,
    P_half: np.ndarray,
    P_inv_half: np.ndarray,
    P: np.ndarray,
    A_star: np.ndarray,
    width: np.ndarray,
) -> np.ndarray:
    """Forward differences of `||P^1/2 J(z, v, e) P^-1/2 y||^2` in `(z, v, e)`, `(n, 2 nx + nu)`.

    The plan point's `A`, `B` (hence `K`) change with `z` and `v` only; the state's with all three.
    `model` carries the analytical Jacobians; `width` is the region's widths (the steps' scale).
    """
    n, nx, nu = z.shape[0], model.nx, model.nu
    m = 2 * nx + nu
    scale = np.r_[width, np.full(nx, max(float(np.max(np.abs(e))), 1e-3))]
    h = _FD_STEP * scale
    steps = np.eye(m) * h  # row k: the step of coordinate k
    W = np.c_[z, v, e]
    points = np.concatenate([W[:, None, :], W[:, None, :] + steps[None]], axis=1).reshape(-1, m)
    Zp, Vp, Ep = points[:, :nx], points[:, nx : nx + nu], points[:, nx + nu :]
    plan = np.arange(n * (m + 1)).reshape(n, m + 1)[:, : nx + nu + 1].ravel()  # base, z and v steps
    A0, B0 = model.analytic(Zp[plan], Vp[plan])
    with np.errstate(all="ignore"):
        K_plan = design_gains(A0, B0, P, A_star).reshape(n, nx + nu + 1, nu, nx)
        K = np.concatenate([K_plan, np.repeat(K_plan[:, :1], nx, axis=1)], axis=1).reshape(-1, nu, nx)
        A1, B1 = model.analytic(Zp + Ep, Vp + np.einsum("nij,nj->ni", K, Ep))
        J = (A1 + B1 @ K).reshape(n, m + 1, nx, nx)
        f = np.sum((P_half @ J @ P_inv_half @ y[:, None, :, None])[..., 0] ** 2, axis=2)
        return (f[:, 1:] - f[:, :1]) / h


def ascend_spread(
    model: ClosedLoopModel,
    region: Region,
    P: np.ndarray,
    A_star: np.ndarray,
    Z: np.ndarray,
    V: np.ndarray,
    joints: np.ndarray,
) -> np.ndarray:
    """Projected-gradient ascent of `||K_i P^-1/2||` over `X_R x U_R`, row `k` for joint `joints[k]`.

    Args:
        model: The compiled rate model (its gains and CasADi gradients).
        region: The boxes (the tube's radius does not enter: the gain is the plan's).
        P: The metric.
        A_star: The target error dynamics.
        Z: The starts' plan states, `(n, nx)`.
        V: Their plan inputs, `(n, nu)`.
        joints: The joint each start is for, `(n,)`.

    Returns:
        The largest value reached per joint, `(nu,)`.
    """
    _, P_inv_half = sqrtm_pair(P)
    n, nx = Z.shape
    lo = np.r_[region.x_lo, region.u_lo]
    width = np.r_[region.x_hi - region.x_lo, region.u_hi - region.u_lo]
    p = (np.c_[Z, V] - lo) / width
    c = np.zeros((model.nu, n))
    c[joints, np.arange(n)] = 1.0
    args = (ca.DM(P_inv_half), ca.DM(P), ca.DM(A_star))

    def evaluate(p: np.ndarray) -> np.ndarray:
        zv = lo + p * width
        if model.analytic is None:
            value = np.array(model.mapped("spread", n)(zv[:, :nx].T, zv[:, nx:].T, c, *args)[0]).ravel()
        else:
            _, K = model.jacobians(zv[:, :nx], zv[:, nx:], np.zeros((n, nx)), P, A_star)
            with np.errstate(all="ignore"):
                value = np.sum((K @ P_inv_half) ** 2, axis=2)[np.arange(n), joints]
        value = np.sqrt(np.maximum(value, 0.0))
        return np.where(np.isfinite(value), value, np.inf)

    def gradient(p: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """The gradient at the `rows` only (the iterates that are kept).

        CasADi's, or with the analytical Jacobians forward differences (`_FD_STEP` of the widths).
        """
        zv = (lo + p * width)[rows]
        k = zv.shape[0]
        if not k:
            return np.zeros((0, nx + model.nu))
        if model.analytic is not None:
            m = nx + model.nu
            h = _FD_STEP * width
            pts = (zv[:, None, :] + np.concatenate([np.zeros((1, m)), np.diag(h)])[None]).reshape(-1, m)
            A, B = model.analytic(pts[:, :nx], pts[:, nx:])
            with np.errstate(all="ignore"):
                K = design_gains(A, B, P, A_star).reshape(k, m + 1, model.nu, nx)
                rows_K = K[np.arange(k), :, joints[rows], :]  # (k, m + 1, nx)
                f = np.sum((rows_K @ P_inv_half) ** 2, axis=2)
                return (f[:, 1:] - f[:, :1]) / h * width
        _, g = model.mapped("spread", k)(zv[:, :nx].T, zv[:, nx:].T, c[:, rows], *args)
        return np.array(g).T * width

    best = evaluate(p)
    grad = gradient(p, np.ones(n, dtype=bool))
    step = np.full(n, _ASCENT_STEP0)
    for _ in range(ASCENT_STEPS // 2):
        direction = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-300)
        trial = np.clip(p + step[:, None] * direction, 0.0, 1.0)
        value = evaluate(trial)
        better = value > best
        grad[better] = gradient(trial, better)
        p[better], best[better] = trial[better], value[better]
        step = np.where(better, step * _ASCENT_GROW, step * _ASCENT_SHRINK)
        if np.all(step < 1e-4):
            break
    out = np.zeros(model.nu)
    np.maximum.at(out, joints, best)
    return out
