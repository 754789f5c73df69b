"""The RK4 map's Jacobians from Pinocchio's analytical ABA derivatives, checked against the CasADi map.

The feedback tube's rate (`etmpc_gym.mpc.tube_rates`) needs `A = dF/dx` and `B = dF/du` of the RK4 map
`F` at thousands of points. CasADi's virtual machine evaluates the symbolic Jacobian of a 6-DoF arm's RK4
map (about 110,000 instructions) in milliseconds per point; compiled C would be fast but takes minutes to
compile. Pinocchio's `computeABADerivatives` gives `d(ddq)/dq`, `d(ddq)/dv` and `M^-1` in microseconds,
and the chain rule through the four RK4 stages gives the same Jacobians (to rounding):

    k1 = f(x), k2 = f(x + h/2 k1), k3 = f(x + h/2 k2), k4 = f(x + h k3),
    dk_i = f_x(x_i) (I + c_i dk_(i-1)),   A = I + h/6 (dk1 + 2 dk2 + 2 dk3 + dk4)

(likewise for `B` from `f_u = [0; M^-1]`). `analytic_jacobians(F, model, dt)` returns the evaluator only
after it has matched the CasADi Jacobians of `F` itself at seeded points (relative error below
`MATCH_TOLERANCE`): a map that is not the plain RK4 step of that model's ABA (another integrator, sub-steps,
friction) gets `None`, and the rate model keeps CasADi.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["MATCH_TOLERANCE", "RK4Jacobians", "analytic_jacobians"]

#: Largest relative difference to the CasADi Jacobians at which the analytical ones are used.
MATCH_TOLERANCE = 1e-9


class RK4Jacobians:
    """`A(x, u)`, `B(x, u)` of one RK4 step of `xdot = [v, aba(q, v, u)]` over `dt`, batched.

    Args:
        model: The Pinocchio model (fixed base, `nq == nv`).
        dt: The step (s).
    """

    def __init__(self, model: Any, dt: float) -> None:
        self.model, self.data = model, model.createData()
        self.nq = int(model.nv)
        self.dt = float(dt)

    def _stage(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`f`, `d(ddq)/dq`, `d(ddq)/dv` and `M^-1` at the rows."""
        import pinocchio as pin

        n, nq = X.shape[0], self.nq
        acc = np.empty((n, nq))
        dq, dv, minv = (np.empty((n, nq, nq)) for _ in range(3))
        model, data = self.model, self.data
        with np.errstate(all="ignore"):
            for i in range(n):
                d_q, d_v, d_tau = pin.computeABADerivatives(model, data, X[i, :nq], X[i, nq:], U[i])
                acc[i], dq[i], dv[i], minv[i] = data.ddq, d_q, d_v, d_tau
        minv = np.triu(minv) + np.swapaxes(np.triu(minv, 1), 1, 2)  # only the upper triangle is sure
        return np.concatenate([X[:, nq:], acc], axis=1), dq, dv, minv

    def __call__(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`A (n, nx, nx)` and `B (n, nx, nu)` at the rows of `X (n, nx)`, `U (n, nu)`."""
        X, U = np.atleast_2d(np.asarray(X, float)), np.atleast_2d(np.asarray(U, float))
        n, nq, h = X.shape[0], self.nq, self.dt
        nx = 2 * nq
        eye = np.broadcast_to(np.eye(nx), (n, nx, nx))
        A_sum, B_sum = np.zeros((n, nx, nx)), np.zeros((n, nx, nq))
        dk_x, dk_u = np.zeros((n, nx, nx)), np.zeros((n, nx, nq))
        k = np.zeros((n, nx))
        with np.errstate(all="ignore"):
            for c, w in ((0.0, 1.0), (h / 2, 2.0), (h / 2, 2.0), (h, 1.0)):
                f, dq, dv, minv = self._stage(X + c * k, U)
                # f_x = [[0, I], [dq, dv]] applied to (I + c dk_x); f_u = [0; M^-1] plus f_x c dk_u.
                Mx, Mu = eye + c * dk_x, c * dk_u
                new_x = np.concatenate([Mx[:, nq:], dq @ Mx[:, :nq] + dv @ Mx[:, nq:]], axis=1)
                new_u = np.concatenate([Mu[:, nq:], dq @ Mu[:, :nq] + dv @ Mu[:, nq:] + minv], axis=1)
                dk_x, dk_u, k = new_x, new_u, f
                A_sum += w * dk_x
                B_sum += w * dk_u
        return eye + h / 6 * A_sum, h / 6 * B_sum


def analytic_jacobians(
    F: ca.Function, model: Any, dt: float, *, points: int = 6, seed: int = 0
) -> RK4Jacobians | None:
    """The analytical Jacobians of `F` when they match CasADi's at `points` seeded points, else `None`.

    Args:
        F: The RK4 map (`F(x, u)`).
        model: The Pinocchio model `F` is claimed to be the RK4 step of (`None`: no model, `None`).
        dt: Its step.
        points: Points of the check (positions within +-pi, velocities within +-2, inputs within +-20).
        seed: Their seed.
    """
    if model is None:
        return None
    nx, nu = F.size1_in(0), F.size1_in(1)
    if model.nq != model.nv or 2 * model.nv != nx or model.nv != nu:
        return None
    rng = np.random.default_rng(seed)
    nq = nu
    X = np.c_[rng.uniform(-np.pi, np.pi, (points, nq)), rng.uniform(-2.0, 2.0, (points, nq))]
    U = rng.uniform(-20.0, 20.0, (points, nu))
    z, v = ca.SX.sym("z", nx), ca.SX.sym("v", nu)
    x_next = F(z, v)
    reference = ca.Function("tube_ab_check", [z, v], [ca.jacobian(x_next, z), ca.jacobian(x_next, v)])
    try:
        jac = RK4Jacobians(model, dt)
        A, B = jac(X, U)
    except (RuntimeError, ValueError, TypeError):
        return None
    for i in range(points):
        A_ref, B_ref = (np.array(m) for m in reference(X[i], U[i]))
        for mine, ref in ((A[i], A_ref), (B[i], B_ref)):
            scale = max(float(np.abs(ref).max()), 1.0)
            if not np.all(np.isfinite(mine)) or float(np.abs(mine - ref).max()) > MATCH_TOLERANCE * scale:
                return None
    return jac
