"""Terminal ingredients of the robust NMPC: terminal cost, local controller and the two level sets.

The paper (Assumption 2 ii for discrete time, Assumption 1 ii-iii for continuous time) needs

- a local controller `h(x)` and a Lyapunov function `V` (continuous time: `E`) with the decrease
  `V(F(x, h(x))) - V(x) <= -L(x, h(x))` (continuous: `dE/dx f(x, h(x)) + L(x, h(x)) <= 0`) on
  `Phi = {V <= alpha}`, where `Phi` lies in the tightened state box `X_{N-1}` and `h(Phi)` in `U`;
- a terminal set `X_f = {V <= alpha_v}`, `alpha_v <= alpha`, with `F(x, h(x)) in X_f` for all `x in Phi`.

The construction here is the usual one (see docs/theory.md):

1. Linearise at the goal `(x_g, u_g)` with CasADi Jacobians: `A = dF/dx`, `B = dF/du` (continuous time:
   of `f`).
2. Solve the DARE (continuous: CARE) of `(A, B, Q, R)` in numpy (no scipy): structured doubling for the
   DARE, the matrix-sign function for the CARE, each refined by Newton (Hewer / Kleinman) steps and checked
   by its residual. `K` is the LQR gain, `h(x) = K (x - x_g) + u_g`.
3. The LQR matrix `P_lqr` satisfies the decrease only to first order: the nonlinear remainder eats into
   it. We therefore use `P = inflation * P_lqr` (default `inflation = 1.5`), i.e. the DARE/CARE of
   `(inflation Q, inflation R)`, which has the same gain `K`. For the linearisation the decrease then holds
   with slack `(inflation - 1) L(x, h(x))`, a quadratic margin that absorbs the (cubic) nonlinear remainder
   on a neighbourhood of the goal.
4. `alpha` is the largest level with the three conditions. The two linear ones (tightened box and `h(x) in
   U`) are computed exactly from the support function of the ellipsoid, `max_{V <= a} c'(x - x_g) =
   sqrt(a c' P^{-1} c)`; the nonlinear decrease by a bisection on the (log) level, checking a fixed set of
   seeded samples `x = x_g + P^{-1/2} z sqrt(level)` with `z` on the unit sphere (half of them) and
   uniform in the unit ball (the other half). Violations can hide in narrow cones of directions, so after
   each bisection a hill climb on the unit sphere (from the 32 worst sampled directions, shrinking random
   steps) looks for a violation at the candidate level; directions it finds join the samples and the
   bisection is repeated. The decrease level found is multiplied by `backoff` (default 0.8) before taking
   the minimum, a margin for what the search still missed.
5. `alpha_v` is the sampled maximum `v_max` of `V(F(x, h(x)))` over `Phi` (fresh samples of the same kind
   at the level `alpha`) plus a share of the remaining gap, `v_max + alpha_v_gap (alpha - v_max)` (default
   `alpha_v_gap = 0.1`; a margin proportional to the gap keeps most of `alpha - alpha_v`, which the robust
   bound is proportional to), and at most `(1 - c) alpha` with `c = min_x L(x, h(x)) / V(x) =
   lambda_min(P^-1/2 (Q + K'RK) P^-1/2)`, which the decrease on `Phi` implies exactly
   (`V(F) <= V - L <= (1 - c) V`).

Continuous time: `alpha_E` as above with the derivative condition `2 (x - x_g)' P f(x, h(x)) + L(x, h(x))
<= 0`. The paper's `alpha_Ef` ("`f(x, h(x)) in E_f` for all `x in E`" is literally a discrete-time
statement) is read as one step `dt` of the closed-loop flow `xdot = f(x, h(x))`: on `Phi`, `dE/dt <= -L <=
-c E`, so by Gronwall `E(phi_dt(x)) <= alpha_E exp(-c dt)`, and `alpha_Ef = alpha_E exp(-c dt)` (exact given
the decrease; no simulation of the flow, which is stiff for the aggressive continuous LQR gains of a small
`R`).

Every number here is an estimate from samples, deterministic given `seed`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from etmpc_gym._validation import finite_vector, spd_matrix
from etmpc_gym.errors import DesignWarning

__all__ = [
    "GoalTerminalDesign",
    "TerminalIngredients",
    "care_residual",
    "continuous_terminal",
    "dare_residual",
    "discrete_terminal",
    "solve_care",
    "solve_dare",
]

_TIME_MODELS = ("discrete", "continuous")
_RESIDUAL_TOL = 1e-9
# Hill climb for violations of the decrease (see `_decrease_level`).
_CLIMB_STARTS = 32
_CLIMB_PROPOSALS = 8
_CLIMB_STEPS = 25
_CLIMB_SIGMA = (0.3, 0.005)
_CLIMB_ROUNDS = 6
# Bisection on log(level) stops when the bracket is this narrow (0.1 % of the level).
_BISECTION_LOG_WIDTH = 1e-3
# Smallest level tried by the bisection, relative to the level allowed by the linear constraints.
_MIN_RELATIVE_LEVEL = 1e-10


@dataclass(frozen=True, eq=False)
class TerminalIngredients:
    """Terminal cost, local controller and level sets of the (discrete or continuous) robust NMPC.

    Attributes:
        P: Terminal weight, symmetric positive definite `(nx, nx)`: `V(x) = (x - x_g)' P (x - x_g)`
            (continuous time: the paper's `E`).
        K: Local controller gain `(nu, nx)`: `h(x) = K (x - x_g) + u_g`.
        x_goal: Goal state `(nx,)`.
        u_goal: Goal input `(nu,)`.
        alpha: Level of `Phi = {V <= alpha}` (continuous: `alpha_E`), > 0.
        alpha_v: Level of the terminal set `X_f = {V <= alpha_v}` (continuous: `alpha_Ef`),
            `0 < alpha_v <= alpha`.
        time_model: `"discrete"` or `"continuous"`.
    """

    P: np.ndarray
    K: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray
    alpha: float
    alpha_v: float
    time_model: str

    def __post_init__(self) -> None:
        P = np.array(self.P, dtype=float)
        K = np.array(self.K, dtype=float)
        x_goal = np.array(self.x_goal, dtype=float).reshape(-1)
        u_goal = np.array(self.u_goal, dtype=float).reshape(-1)
        nx, nu = x_goal.size, u_goal.size
        if P.shape != (nx, nx):
            raise ValueError(f"P must have shape ({nx}, {nx}) to match x_goal, got {P.shape}")
        if not np.all(np.isfinite(P)) or not np.allclose(P, P.T, rtol=1e-9, atol=1e-12 * np.abs(P).max()):
            raise ValueError("P must be finite and symmetric")
        if np.linalg.eigvalsh(P).min() <= 0:
            raise ValueError("P must be positive definite (smallest eigenvalue > 0)")
        if K.shape != (nu, nx):
            raise ValueError(f"K must have shape ({nu}, {nx}) (from u_goal, x_goal), got {K.shape}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(x_goal)) and np.all(np.isfinite(u_goal))):
            raise ValueError("K, x_goal and u_goal must be finite")
        if not (math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha must be finite and > 0, got {self.alpha}")
        if not (math.isfinite(self.alpha_v) and 0 < self.alpha_v <= self.alpha):
            raise ValueError(f"alpha_v must be in (0, alpha] = (0, {self.alpha}], got {self.alpha_v}")
        if self.time_model not in _TIME_MODELS:
            raise ValueError(f"time_model must be one of {_TIME_MODELS}, got {self.time_model!r}")
        P = (P + P.T) / 2
        for name, value in (("P", P), ("K", K), ("x_goal", x_goal), ("u_goal", u_goal)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "alpha", float(self.alpha))
        object.__setattr__(self, "alpha_v", float(self.alpha_v))

    @property
    def nx(self) -> int:
        """State dimension."""
        return int(self.x_goal.size)

    @property
    def nu(self) -> int:
        """Input dimension."""
        return int(self.u_goal.size)

    @property
    def lipschitz(self) -> float:
        """Lipschitz constant of `V` on `Phi`: `max ||grad V|| = 2 sqrt(alpha lambda_max(P))` (exact)."""
        return 2.0 * math.sqrt(self.alpha * float(np.linalg.eigvalsh(self.P).max()))

    def V(self, x: np.ndarray) -> float | np.ndarray:
        """Terminal cost `(x - x_g)' P (x - x_g)`.

        Args:
            x: A state `(nx,)` or a batch `(n, nx)`.

        Returns:
            A float for one state, an array `(n,)` for a batch.
        """
        dx = np.asarray(x, dtype=float) - self.x_goal
        if dx.ndim == 1:
            return float(dx @ self.P @ dx)
        return np.einsum("ni,ij,nj->n", dx, self.P, dx)

    def h(self, x: np.ndarray) -> np.ndarray:
        """Local controller `K (x - x_g) + u_g` for a state `(nx,)` or a batch `(n, nx)`."""
        dx = np.asarray(x, dtype=float) - self.x_goal
        return dx @ self.K.T + self.u_goal

    def contains(self, x: np.ndarray, level: float | None = None) -> bool | np.ndarray:
        """Whether `V(x) <= level` (default: `alpha_v`, the terminal set), for one state or a batch."""
        value = self.V(x)
        bound = self.alpha_v if level is None else level
        return value <= bound if np.ndim(value) else bool(value <= bound)

    def to_dict(self) -> dict:
        """JSON-serialisable form (lists of floats), inverse of `from_dict`."""
        return {
            "P": self.P.tolist(),
            "K": self.K.tolist(),
            "x_goal": self.x_goal.tolist(),
            "u_goal": self.u_goal.tolist(),
            "alpha": self.alpha,
            "alpha_v": self.alpha_v,
            "time_model": self.time_model,
        }

    @classmethod
    def from_dict(cls, data: dict) -> TerminalIngredients:
        """Rebuild from `to_dict` output (validated)."""
        return cls(
            P=np.asarray(data["P"], dtype=float),
            K=np.asarray(data["K"], dtype=float),
            x_goal=np.asarray(data["x_goal"], dtype=float),
            u_goal=np.asarray(data["u_goal"], dtype=float),
            alpha=float(data["alpha"]),
            alpha_v=float(data["alpha_v"]),
            time_model=str(data["time_model"]),
        )


# ----------------------------------------------------------------------------------------------------------
# Riccati equations
# ----------------------------------------------------------------------------------------------------------


def _check_lqr_data(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, ...]:
    A, B, Q, R = (np.array(m, dtype=float) for m in (A, B, Q, R))
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    n = A.shape[0]
    if B.ndim != 2 or B.shape[0] != n:
        raise ValueError(f"B must have shape ({n}, m), got {B.shape}")
    m = B.shape[1]
    if Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(f"Q must be ({n}, {n}) and R ({m}, {m}), got {Q.shape} and {R.shape}")
    for name, mat in (("A", A), ("B", B), ("Q", Q), ("R", R)):
        if not np.all(np.isfinite(mat)):
            raise ValueError(f"{name} must be finite")
    for name, mat in (("Q", Q), ("R", R)):
        if not np.allclose(mat, mat.T):
            raise ValueError(f"{name} must be symmetric")
        if np.linalg.eigvalsh(mat).min() <= 0:
            raise ValueError(f"{name} must be positive definite (smallest eigenvalue > 0)")
    return A, B, (Q + Q.T) / 2, (R + R.T) / 2


def _check_stabilisable(A: np.ndarray, B: np.ndarray, discrete: bool) -> None:
    """PBH test on the unstable (discrete: |lambda| >= 1, continuous: Re lambda >= 0) eigenvalues."""
    n = A.shape[0]
    scale = max(1.0, np.abs(A).max(), np.abs(B).max())
    for lam in np.linalg.eigvals(A):
        unstable = abs(lam) >= 1 - 1e-10 if discrete else lam.real >= -1e-10 * scale
        if not unstable:
            continue
        pbh = np.hstack([A - lam * np.eye(n), B])
        sv = np.linalg.svd(pbh, compute_uv=False)
        if sv[-1] <= 1e-10 * scale * n:
            kind = "|lambda| >= 1" if discrete else "Re(lambda) >= 0"
            raise ValueError(
                f"(A, B) is not stabilisable: the mode lambda = {lam:.6g} ({kind}) is uncontrollable "
                "(PBH rank test); no stabilising LQR gain exists"
            )


def dare_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> float:
    """Relative residual `||A'PA - P - A'PB (R + B'PB)^-1 B'PA + Q||_F / max(1, ||P||_F)` of the DARE."""
    bp = B.T @ P
    res = A.T @ P @ A - P - (bp @ A).T @ np.linalg.solve(R + bp @ B, bp @ A) + Q
    return float(np.linalg.norm(res) / max(1.0, np.linalg.norm(P)))


def care_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> float:
    """Relative residual `||A'P + PA - PB R^-1 B'P + Q||_F / max(1, ||P||_F)` of the CARE."""
    bp = B.T @ P
    res = A.T @ P + P @ A - bp.T @ np.linalg.solve(R, bp) + Q
    return float(np.linalg.norm(res) / max(1.0, np.linalg.norm(P)))


def _lyap_discrete(Ac: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Solve `X = Ac' X Ac + W` (Kronecker form; fine for the state sizes of a manipulator)."""
    n = Ac.shape[0]
    lhs = np.eye(n * n) - np.kron(Ac.T, Ac.T)
    X = np.linalg.solve(lhs, W.reshape(-1)).reshape(n, n)
    return (X + X.T) / 2


def _lyap_continuous(Ac: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Solve `Ac' X + X Ac + W = 0` (Kronecker form)."""
    n = Ac.shape[0]
    eye = np.eye(n)
    lhs = np.kron(eye, Ac.T) + np.kron(Ac.T, eye)
    X = np.linalg.solve(lhs, -W.reshape(-1)).reshape(n, n)
    return (X + X.T) / 2


def solve_dare(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *, max_iter: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Solve the discrete algebraic Riccati equation and return the LQR gain.

    Structured doubling (Chu, Fan, Lin 2005) from `A_0 = A`, `G_0 = B R^-1 B'`, `H_0 = Q`, then up to
    five Hewer (Newton) refinement steps, until the relative residual (`dare_residual`) is below 1e-12 or
    stops improving.

    Args:
        A: State matrix `(n, n)`.
        B: Input matrix `(n, m)`.
        Q: State weight, symmetric positive definite.
        R: Input weight, symmetric positive definite.
        max_iter: Doubling iterations at most.

    Returns:
        `(P, K)`: the stabilising solution and the gain `K = -(R + B'PB)^-1 B'PA`, so that `u = K x` and
        `A + B K` is Schur stable.

    Raises:
        ValueError: If the data are invalid, `(A, B)` is not stabilisable, or the iteration does not reach
            a residual below 1e-9 with a stabilising gain.
    """
    A, B, Q, R = _check_lqr_data(A, B, Q, R)
    _check_stabilisable(A, B, discrete=True)
    n = A.shape[0]
    Ak, Gk, Hk = A.copy(), B @ np.linalg.solve(R, B.T), Q.copy()
    eye = np.eye(n)
    for _ in range(max_iter):
        W = eye + Gk @ Hk
        WinvA = np.linalg.solve(W, Ak)
        WinvG = np.linalg.solve(W, Gk)
        H_next = Hk + Ak.T @ Hk @ WinvA
        Gk = Gk + Ak @ WinvG @ Ak.T
        Ak = Ak @ WinvA
        Gk = (Gk + Gk.T) / 2
        H_next = (H_next + H_next.T) / 2
        if not np.all(np.isfinite(H_next)):
            break
        done = np.linalg.norm(H_next - Hk) <= 1e-14 * max(1.0, np.linalg.norm(H_next))
        Hk = H_next
        if done:
            break
    P = Hk

    def gain(P: np.ndarray) -> np.ndarray:
        return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)

    P = _refine(P, lambda P: dare_residual(A, B, Q, R, P), lambda P: _hewer_step(A, B, Q, R, gain(P)))
    return _finish(P, gain(P), A, B, dare_residual(A, B, Q, R, P), discrete=True, equation="DARE")


def _hewer_step(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, K: np.ndarray) -> np.ndarray:
    Ac = A + B @ K
    return _lyap_discrete(Ac, Q + K.T @ R @ K)


def _kleinman_step(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, K: np.ndarray) -> np.ndarray:
    Ac = A + B @ K
    return _lyap_continuous(Ac, Q + K.T @ R @ K)


def _refine(P: np.ndarray, residual, step, steps: int = 5) -> np.ndarray:
    """Newton refinement: keep a step while it lowers the residual."""
    best, best_res = P, residual(P) if np.all(np.isfinite(P)) else math.inf
    for _ in range(steps):
        if best_res < 1e-13:
            break
        try:
            cand = step(best)
        except np.linalg.LinAlgError:
            break
        res = residual(cand) if np.all(np.isfinite(cand)) else math.inf
        if not res < best_res:
            break
        best, best_res = cand, res
    return best


def _finish(
    P: np.ndarray, K: np.ndarray, A: np.ndarray, B: np.ndarray, res: float, *, discrete: bool, equation: str
) -> tuple[np.ndarray, np.ndarray]:
    if not (np.all(np.isfinite(P)) and res < _RESIDUAL_TOL):
        raise ValueError(
            f"{equation} solver did not converge: relative residual {res:.3g} >= {_RESIDUAL_TOL:g}"
        )
    eig = np.linalg.eigvals(A + B @ K)
    stable = np.abs(eig).max() < 1 if discrete else eig.real.max() < 0
    if not stable or np.linalg.eigvalsh(P).min() <= 0:
        raise ValueError(f"{equation} solution is not the stabilising one (closed-loop eigenvalues {eig})")
    return (P + P.T) / 2, K


def solve_care(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *, max_iter: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Solve the continuous algebraic Riccati equation and return the LQR gain.

    Matrix-sign-function iteration (Newton with determinant scaling) on the Hamiltonian
    `[[A, -G], [-Q, -A']]`, `G = B R^-1 B'`, then up to five Kleinman (Newton) refinement steps.

    Args:
        A: State matrix `(n, n)`.
        B: Input matrix `(n, m)`.
        Q: State weight, symmetric positive definite.
        R: Input weight, symmetric positive definite.
        max_iter: Sign-function iterations at most.

    Returns:
        `(P, K)`: the stabilising solution and `K = -R^-1 B'P` (`A + B K` Hurwitz).

    Raises:
        ValueError: If the data are invalid, `(A, B)` is not stabilisable, or the iteration does not reach
            a residual below 1e-9 with a stabilising gain.
    """
    A, B, Q, R = _check_lqr_data(A, B, Q, R)
    _check_stabilisable(A, B, discrete=False)
    n = A.shape[0]
    G = B @ np.linalg.solve(R, B.T)
    Z = np.block([[A, -G], [-Q, -A.T]])
    for _ in range(max_iter):
        try:
            Zinv = np.linalg.inv(Z)
        except np.linalg.LinAlgError as err:
            raise ValueError(
                "CARE solver failed: the Hamiltonian has eigenvalues on the imaginary axis"
            ) from err
        logdet = float(np.linalg.slogdet(Z)[1])
        c = math.exp(-logdet / (2 * n)) if math.isfinite(logdet) else 1.0
        Z_next = (c * Z + Zinv / c) / 2
        done = np.linalg.norm(Z_next - Z, 1) <= 1e-13 * np.linalg.norm(Z_next, 1)
        Z = Z_next
        if done:
            break
    W11, W12, W21, W22 = Z[:n, :n], Z[:n, n:], Z[n:, :n], Z[n:, n:]
    # sign(H) = -I on the stable invariant subspace, spanned by [I; P]:
    # (W + I) [I; P] = 0  ->  [W12; W22 + I] P = -[W11 + I; W21]
    lhs = np.vstack([W12, W22 + np.eye(n)])
    rhs = -np.vstack([W11 + np.eye(n), W21])
    P = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    P = (P + P.T) / 2

    def gain(P: np.ndarray) -> np.ndarray:
        return -np.linalg.solve(R, B.T @ P)

    P = _refine(P, lambda P: care_residual(A, B, Q, R, P), lambda P: _kleinman_step(A, B, Q, R, gain(P)))
    return _finish(P, gain(P), A, B, care_residual(A, B, Q, R, P), discrete=False, equation="CARE")


# ----------------------------------------------------------------------------------------------------------
# Level sets
# ----------------------------------------------------------------------------------------------------------


def _function_dims(fun: ca.Function, name: str) -> tuple[int, int]:
    if not isinstance(fun, ca.Function) or fun.n_in() != 2 or fun.n_out() < 1:
        raise ValueError(f"{name} must be a casadi.Function (x, u) -> x_next/xdot")
    nx, nu = fun.numel_in(0), fun.numel_in(1)
    if fun.numel_out(0) != nx:
        raise ValueError(
            f"{name} must map (x, u) to a vector of the size of x ({nx}), not {fun.numel_out(0)}"
        )
    return nx, nu


def _linearise(fun: ca.Function, x_goal: np.ndarray, u_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = ca.SX.sym("x", x_goal.size) if fun.is_a("SXFunction") else ca.MX.sym("x", x_goal.size)
    u = (ca.SX if fun.is_a("SXFunction") else ca.MX).sym("u", u_goal.size)
    out = fun(x, u)
    jac = ca.Function("linearisation", [x, u], [ca.jacobian(out, x), ca.jacobian(out, u)])
    A, B = (np.array(m, dtype=float) for m in jac(x_goal, u_goal))
    return A, B


@dataclass(frozen=True)
class _Problem:
    """The data common to the discrete and continuous constructions (validated)."""

    Q: np.ndarray
    R: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray
    x_lo: np.ndarray  # tightened box
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray

    def K_R(self, K: np.ndarray) -> np.ndarray:
        """`K' R K`."""
        return K.T @ self.R @ K


def _problem(
    nx, nu, Q, R, x_goal, u_goal, x_min, x_max, u_min, u_max, tightening, input_tightening=0.0
) -> _Problem:
    Q = spd_matrix(Q, "Q", nx)
    R = spd_matrix(R, "R", nu)
    x_goal = finite_vector(x_goal, nx, "x_goal")
    u_goal = finite_vector(u_goal, nu, "u_goal")
    x_min, x_max = finite_vector(x_min, nx, "x_min"), finite_vector(x_max, nx, "x_max")
    u_min, u_max = finite_vector(u_min, nu, "u_min"), finite_vector(u_max, nu, "u_max")
    tightening = np.asarray(tightening, dtype=float)
    input_tightening = np.asarray(input_tightening, dtype=float)
    if tightening.shape not in ((), (nx,)) or not np.all(np.isfinite(tightening) & (tightening >= 0)):
        raise ValueError(f"tightening must be finite and >= 0 (a number or one per state), got {tightening}")
    if input_tightening.shape not in ((), (nu,)) or not np.all(
        np.isfinite(input_tightening) & (input_tightening >= 0)
    ):
        raise ValueError(
            f"input_tightening must be finite and >= 0 (a number or one per input), got {input_tightening}"
        )
    if np.any(x_min >= x_max) or np.any(u_min >= u_max):
        raise ValueError("the boxes need x_min < x_max and u_min < u_max componentwise")
    x_lo, x_hi = x_min + tightening, x_max - tightening
    if not np.all((x_lo < x_goal) & (x_goal < x_hi)):
        raise ValueError(
            f"x_goal must lie strictly inside the state box shrunk by tightening={tightening}: "
            f"[{x_lo}, {x_hi}] does not contain {x_goal}"
        )
    u_lo, u_hi = u_min + input_tightening, u_max - input_tightening
    if not np.all((u_lo < u_goal) & (u_goal < u_hi)):
        raise ValueError(
            f"u_goal must lie strictly inside the (tightened) input box [{u_lo}, {u_hi}], got {u_goal}"
        )
    return _Problem(Q, R, x_goal, u_goal, x_lo, x_hi, u_lo, u_hi)


def _linear_level(prob: _Problem, P: np.ndarray, K: np.ndarray) -> float:
    """Largest level with the ellipsoid inside the tightened box and `K dx + u_g` inside U (exact)."""
    P_inv = np.linalg.inv(P)
    spread_x = np.sqrt(np.diag(P_inv))  # max e_i' dx over {dx' P dx <= 1}
    room_x = np.minimum(prob.x_hi - prob.x_goal, prob.x_goal - prob.x_lo)
    spread_u = np.sqrt(np.einsum("ij,jk,ik->i", K, P_inv, K))
    room_u = np.minimum(prob.u_hi - prob.u_goal, prob.u_goal - prob.u_lo)
    levels = [np.min((room_x / spread_x) ** 2)]
    nz = spread_u > 0
    if np.any(nz):
        levels.append(np.min((room_u[nz] / spread_u[nz]) ** 2))
    return float(min(levels))


def _unit_samples(rng: np.random.Generator, n: int, samples: int) -> np.ndarray:
    """`samples` points `(n, samples)`: the first half on the unit sphere, the rest uniform in the ball."""
    g = rng.standard_normal((n, samples))
    g /= np.linalg.norm(g, axis=0, keepdims=True)
    half = samples // 2
    radii = np.ones(samples)
    radii[half:] = rng.uniform(size=samples - half) ** (1.0 / n)
    return g * radii


def _inv_sqrt(P: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(P)
    return (v / np.sqrt(w)) @ v.T


def _largest_level(feasible, upper: float) -> float:
    """Largest level in `(0, upper]` with `feasible(level)`, by bisection on `log(level)`.

    Raises:
        ValueError: If even `upper * 1e-10` is infeasible.
    """
    if feasible(upper):
        return upper
    lo = upper * _MIN_RELATIVE_LEVEL
    if not feasible(lo):
        raise ValueError(
            f"the decrease condition fails even at level {lo:.3g}: increase `inflation` (the terminal "
            "weight is too close to the LQR one) or check the dynamics/goal"
        )
    log_lo, log_hi = math.log(lo), math.log(upper)
    while log_hi - log_lo > _BISECTION_LOG_WIDTH:
        mid = (log_lo + log_hi) / 2
        if feasible(math.exp(mid)):
            log_lo = mid
        else:
            log_hi = mid
    return math.exp(log_lo)


def _check_options(samples: int, seed: int, inflation: float, backoff: float, alpha_v_gap: float) -> None:
    if isinstance(samples, bool) or int(samples) != samples or samples < 2:
        raise ValueError(f"samples must be an integer >= 2, got {samples}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed}")
    if not (math.isfinite(inflation) and inflation > 1):
        raise ValueError(f"inflation must be finite and > 1 (P = inflation * P_lqr), got {inflation}")
    if not (0 < backoff <= 1):
        raise ValueError(f"backoff must be in (0, 1], got {backoff}")
    if not (0 <= alpha_v_gap < 1):
        raise ValueError(f"alpha_v_gap must be in [0, 1), got {alpha_v_gap}")


def _alpha_v(v_max: float, alpha: float, gap: float) -> float:
    """`v_max + gap (alpha - v_max)`, in `(0, alpha]` (`alpha` if the samples do not decrease)."""
    if not (math.isfinite(v_max) and 0 < v_max < alpha):
        if math.isfinite(v_max) and v_max > alpha:
            warnings.warn(
                f"sampled max of V after one step ({v_max:.4g}) exceeds alpha ({alpha:.4g}): "
                "alpha_v set to alpha; the decrease check missed a direction",
                DesignWarning,
                stacklevel=3,
            )
        return alpha
    return v_max + gap * (alpha - v_max)


def _decay_rate(prob: _Problem, P: np.ndarray, K: np.ndarray) -> float:
    """`c = min L(x, h(x)) / V(x) = lambda_min(P^-1/2 (Q + K'RK) P^-1/2)` (exact, > 0)."""
    S = _inv_sqrt(P)
    return float(np.linalg.eigvalsh(S @ (prob.Q + prob.K_R(K)) @ S).min())


def _stage(prob: _Problem, dX: np.ndarray, dU: np.ndarray) -> np.ndarray:
    return np.einsum("in,ij,jn->n", dX, prob.Q, dX) + np.einsum("in,ij,jn->n", dU, prob.R, dU)


def _quad(P: np.ndarray, dX: np.ndarray) -> np.ndarray:
    return np.einsum("in,ij,jn->n", dX, P, dX)


class _Batched:
    """Evaluate `fun(X, U)` on the columns of `X`, `U` with one `fun.map(n)` per batch size `n`."""

    def __init__(self, fun: ca.Function) -> None:
        self._fun = fun
        self._maps: dict[int, ca.Function] = {}

    def __call__(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        n = X.shape[1]
        if n not in self._maps:
            self._maps[n] = self._fun.map(n)
        return np.array(self._maps[n](X, U))


def _violations(decrease, P_is: np.ndarray, Z: np.ndarray, level: float) -> np.ndarray:
    """Relative violation `(decrease - tol) / stage` at `x_g + P^-1/2 z sqrt(level)`, `> 0` means violated."""
    value, stage = decrease(P_is @ Z * math.sqrt(level))
    ratio = (value - 1e-12 * level) / np.maximum(stage, 1e-300)
    return np.where(np.isfinite(ratio), ratio, np.inf)


def _hill_climb(
    decrease, P_is: np.ndarray, Z: np.ndarray, level: float, rng: np.random.Generator
) -> np.ndarray:
    """Search the unit sphere near the worst sampled directions for a violation of the decrease at `level`.

    Returns:
        The violating unit directions found `(nx, k)`, `k >= 0`.
    """
    nx = Z.shape[0]
    dirs = Z / np.linalg.norm(Z, axis=0, keepdims=True)
    score = _violations(decrease, P_is, dirs, level)
    order = np.argsort(score)[::-1][:_CLIMB_STARTS]
    best, best_score = dirs[:, order], score[order]
    for it in range(_CLIMB_STEPS):
        sigma = _CLIMB_SIGMA[0] * (_CLIMB_SIGMA[1] / _CLIMB_SIGMA[0]) ** (it / (_CLIMB_STEPS - 1))
        k = best.shape[1]
        cand = np.repeat(best, _CLIMB_PROPOSALS, axis=1) + sigma * rng.standard_normal(
            (nx, k * _CLIMB_PROPOSALS)
        )
        cand /= np.linalg.norm(cand, axis=0, keepdims=True)
        cand_score = _violations(decrease, P_is, cand, level).reshape(k, _CLIMB_PROPOSALS)
        pick = np.argmax(cand_score, axis=1)
        better = cand_score[np.arange(k), pick] > best_score
        cols = np.arange(k) * _CLIMB_PROPOSALS + pick
        best[:, better] = cand[:, cols[better]]
        best_score[better] = cand_score[np.arange(k), pick][better]
    found = np.concatenate([best[:, best_score > 0], dirs[:, score > 0]], axis=1)
    return found


def _decrease_level(decrease, P: np.ndarray, upper: float, backoff: float, Z: np.ndarray, rng) -> float:
    """`min(upper, backoff * a)` with `a` the largest level where the decrease holds on the samples.

    `decrease(dX)` returns `(value, stage)` for the offsets `dX (nx, n)`, the condition being `value <= 0`.
    After each bisection a hill climb on the sphere searches for a violating direction near the worst
    samples at the candidate level; violating directions found are added to the samples and the bisection
    is repeated (at most `_CLIMB_ROUNDS` times).
    """
    P_is = _inv_sqrt(P)
    alpha = upper
    for _ in range(_CLIMB_ROUNDS):

        def feasible(level: float, Z: np.ndarray = Z) -> bool:
            return bool(np.all(_violations(decrease, P_is, Z, level) <= 0))

        alpha = min(upper, backoff * _largest_level(feasible, upper / backoff))
        found = _hill_climb(decrease, P_is, Z[:, : Z.shape[1] // 2 + 1], alpha, rng)
        if found.shape[1] == 0:
            return alpha
        Z = np.concatenate([Z, found], axis=1)
    warnings.warn(
        f"the decrease check still finds violations after {_CLIMB_ROUNDS} rounds; alpha={alpha:.4g} may be "
        "too large (raise `samples` or lower `backoff`)",
        DesignWarning,
        stacklevel=3,
    )
    return alpha


def discrete_terminal(
    F: ca.Function,
    Q: np.ndarray,
    R: np.ndarray,
    x_goal: np.ndarray,
    u_goal: np.ndarray,
    x_min: np.ndarray,
    x_max: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    tightening: float | np.ndarray = 0.0,
    input_tightening: float | np.ndarray = 0.0,
    samples: int = 2000,
    seed: int = 0,
    cost_scale: float = 1.0,
    inflation: float = 1.5,
    backoff: float = 0.8,
    alpha_v_gap: float = 0.1,
) -> TerminalIngredients:
    """Terminal ingredients of the discrete-time robust NMPC (Assumption 2 ii; module docstring).

    Args:
        F: Discrete nominal map `F(x, u) -> x_next` (e.g. `rk4_step(f, dt)`).
        Q: State weight `(nx, nx)` (or its diagonal), SPD.
        R: Input weight `(nu, nu)` (or its diagonal), SPD.
        x_goal: Goal state; `F(x_goal, u_goal) = x_goal` is expected (not checked).
        u_goal: Goal input.
        x_min: Lower corner of the state box `X`.
        x_max: Upper corner of `X`.
        u_min: Lower corner of the input box `U`.
        u_max: Upper corner of `U`.
        tightening: Radius `r_{N-1}` of the tightening ball: `Phi` must lie in `X` shrunk by it (>= 0); or
            one shrink per state coordinate.
        input_tightening: Shrink of `U` (a number or one per input) that `h(Phi)` must lie in (>= 0).
        samples: Number of seeded samples of the level sets (>= 2).
        seed: Seed of the samples.
        cost_scale: Factor `c > 0` of the stage cost in the OCP (e.g. `dt` if the OCP sums `L dt`): the
            Riccati equation uses `c Q, c R` and the decrease is `V(F) - V <= -c L`.
        inflation: `P = inflation * P_lqr` (> 1), see the module docstring.
        backoff: Factor in `(0, 1]` applied to the level found by the sampled decrease check.
        alpha_v_gap: Share in `[0, 1)` of the gap added to the sampled maximum: `alpha_v = v_max +
            alpha_v_gap (alpha - v_max)`, `v_max = max_{samples of Phi} V(F(x, h(x)))`.

    Returns:
        The ingredients with `time_model = "discrete"`.

    Raises:
        ValueError: On invalid input, a non-stabilisable linearisation, a Riccati failure, or when the
            decrease fails at every level tried.
    """
    nx, nu = _function_dims(F, "F")
    prob = _problem(nx, nu, Q, R, x_goal, u_goal, x_min, x_max, u_min, u_max, tightening, input_tightening)
    _check_options(samples, seed, inflation, backoff, alpha_v_gap)
    if not (math.isfinite(cost_scale) and cost_scale > 0):
        raise ValueError(f"cost_scale must be finite and > 0, got {cost_scale}")
    A, B = _linearise(F, prob.x_goal, prob.u_goal)
    P_lqr, K = solve_dare(A, B, cost_scale * prob.Q, cost_scale * prob.R)
    P = inflation * P_lqr
    Fm = _Batched(F)
    rng = np.random.default_rng(seed)
    xg, ug = prob.x_goal[:, None], prob.u_goal[:, None]

    def decrease(dX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dU = K @ dX
        dX_next = Fm(xg + dX, ug + dU) - xg
        stage = cost_scale * _stage(prob, dX, dU)
        return _quad(P, dX_next) - _quad(P, dX) + stage, stage

    upper = _linear_level(prob, P, K)
    alpha = _decrease_level(decrease, P, upper, backoff, _unit_samples(rng, nx, int(samples)), rng)
    # alpha_v from fresh samples of Phi (same generator, next draw).
    S_v = _inv_sqrt(P) @ _unit_samples(rng, nx, int(samples))
    dX = S_v * math.sqrt(alpha)
    X_next = Fm(xg + dX, ug + K @ dX)
    v_next = float(np.max(_quad(P, X_next - xg)))
    # The decrease on Phi also gives V(F) <= V - c V <= (1 - c) alpha, c as in `_decay_rate`.
    alpha_v = min(_alpha_v(v_next, alpha, alpha_v_gap), (1 - min(_decay_rate(prob, P, K), 1.0)) * alpha)
    alpha_v = alpha_v if alpha_v > 0 else alpha
    return TerminalIngredients(P, K, prob.x_goal, prob.u_goal, alpha, alpha_v, "discrete")


def continuous_terminal(
    f: ca.Function,
    Q: np.ndarray,
    R: np.ndarray,
    x_goal: np.ndarray,
    u_goal: np.ndarray,
    x_min: np.ndarray,
    x_max: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    tightening: float = 0.0,
    samples: int = 2000,
    seed: int = 0,
    dt: float = 0.05,
    inflation: float = 1.5,
    backoff: float = 0.8,
) -> TerminalIngredients:
    """Terminal ingredients of the continuous-time robust NMPC (Assumption 1 ii-iii; module docstring).

    `E(x) = (x - x_g)' P (x - x_g)` with `P = inflation * P_care`; `alpha` (the paper's `alpha_E`) is the
    largest level with the tightened box, `h(x) in U` and `2 (x - x_g)' P f(x, h(x)) + L(x, h(x)) <= 0` on
    the samples; `alpha_v` (`alpha_Ef`) `= alpha_E exp(-c dt)` bounds `E` after the closed-loop flow over `dt`
    (module docstring).

    Args:
        f: Continuous dynamics `f(x, u) -> xdot`.
        Q: State weight, SPD.
        R: Input weight, SPD.
        x_goal: Goal state (`f(x_goal, u_goal) = 0` expected, not checked).
        u_goal: Goal input.
        x_min: Lower corner of `X`.
        x_max: Upper corner of `X`.
        u_min: Lower corner of `U`.
        u_max: Upper corner of `U`.
        tightening: Radius by which `X` is shrunk (the paper's `X_{T_p}`: `gamma(T_p)`), >= 0.
        samples: Number of seeded samples (>= 2).
        seed: Seed of the samples.
        dt: Time (> 0) of closed-loop flow that defines `alpha_v` (the sampling time of the plant).
        inflation: `P = inflation * P_care` (> 1).
        backoff: Factor in `(0, 1]` applied to the level found by the sampled decrease check.

    Returns:
        The ingredients with `time_model = "continuous"`.

    Raises:
        ValueError: As `discrete_terminal`.
    """
    nx, nu = _function_dims(f, "f")
    prob = _problem(nx, nu, Q, R, x_goal, u_goal, x_min, x_max, u_min, u_max, tightening)
    _check_options(samples, seed, inflation, backoff, 0.0)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    A, B = _linearise(f, prob.x_goal, prob.u_goal)
    P_lqr, K = solve_care(A, B, prob.Q, prob.R)
    P = inflation * P_lqr
    fm = _Batched(f)
    rng = np.random.default_rng(seed)
    xg, ug = prob.x_goal[:, None], prob.u_goal[:, None]

    def decrease(dX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dU = K @ dX
        stage = _stage(prob, dX, dU)
        return 2 * np.einsum("in,ij,jn->n", dX, P, fm(xg + dX, ug + dU)) + stage, stage

    upper = _linear_level(prob, P, K)
    alpha = _decrease_level(decrease, P, upper, backoff, _unit_samples(rng, nx, int(samples)), rng)
    # On Phi, dE/dt <= -L(x, h(x)) <= -c E with c = lambda_min(P^-1/2 (Q + K'RK) P^-1/2), so by Gronwall
    # E(phi_dt(x)) <= alpha exp(-c dt) for every x in Phi.
    alpha_v = alpha * math.exp(-_decay_rate(prob, P, K) * dt)
    return TerminalIngredients(P, K, prob.x_goal, prob.u_goal, alpha, alpha_v, "continuous")


# ----------------------------------------------------------------------------------------------------------
# Per-goal design (goal-conditioned tasks)
# ----------------------------------------------------------------------------------------------------------

#: Shells of the per-goal decrease check: a coarse grid of levels `upper * COARSE_RATIO^-i`, then a fine one
#: between the last coarse level that passed and the first that failed.
_COARSE_LEVELS = 10
_COARSE_RATIO = 4.0
_FINE_LEVELS = 6


class GoalTerminalDesign:
    """Terminal ingredients of the discrete-time NMPC at any goal, in a few milliseconds per goal.

    `discrete_terminal` spends about a second on a 6-DoF arm (2000 samples, bisection and hill climbs),
    fine for one fixed goal, far too slow for a new goal every episode. This class compiles, once per
    robot, the Jacobian of `F` and one batched call of `F` on `samples x levels` points, and then designs
    the ingredients at a goal `(x_g, u_g)` the same way with a fixed budget:

    1. `A, B` of `F` at `(x_g, u_g)` (one compiled call), `(P_lqr, K)` from `solve_dare` of
       `(A, B, cost_scale Q, cost_scale R)`, `P = inflation P_lqr` (as `discrete_terminal`);
    2. the linear level `upper` (tightened box and `h(x) in U`: exact, closed form);
    3. the decrease `V(F(x, h(x))) - V(x) <= -cost_scale L(x, h(x))` checked on `samples` seeded unit
       directions `z` (fixed for the object) at the points `x_g + P^-1/2 z sqrt(level)` of
       `_COARSE_LEVELS` shells `upper 4^-i` in one batched call, then `_FINE_LEVELS` shells
       between the largest coarse level whose shells all pass and the next one up in a second call;
       `alpha = backoff` times the largest level whose shells, and all smaller ones, pass;
    4. `alpha_v = min(v_max + alpha_v_gap (alpha - v_max), (1 - c) alpha)`, `v_max` the largest
       `V(F(x, h(x)))` on the samples of the shell at `alpha` (evaluated in the same batch) and `c`
       the exact decay rate of `discrete_terminal`.

    Fewer samples and no hill climb make `alpha` a coarser estimate than `discrete_terminal`'s (the tests
    compare both at the robots' fixed goals and check the decrease on fresh samples of `Phi`); the
    shells make it check the decrease inside `Phi` as well as on its boundary.

    Args:
        F: Discrete nominal map `F(x, u)`; an MX function through the small Jacobian of `f` (as the
            NMPC's `_chained_rk4`) keeps the compiled code small on a 6-7 DoF arm.
        Q: State weight `(nx, nx)`, SPD.
        R: Input weight `(nu, nu)`, SPD.
        x_min: Lower corner of `X`.
        x_max: Upper corner of `X`.
        u_min: Lower corner of `U`.
        u_max: Upper corner of `U`.
        tightening: Radius `r_{N-1}`: `Phi` must lie in `X` shrunk by it (>= 0).
        samples: Unit directions per shell (>= 2).
        seed: Seed of the directions.
        cost_scale: As in `discrete_terminal`.
        inflation: As in `discrete_terminal`.
        backoff: As in `discrete_terminal`.
        alpha_v_gap: As in `discrete_terminal`.
        compile: Compile the two CasADi functions to C (cached on disk) when a compiler is available.
    """

    def __init__(
        self,
        F: ca.Function,
        Q: np.ndarray,
        R: np.ndarray,
        x_min: np.ndarray,
        x_max: np.ndarray,
        u_min: np.ndarray,
        u_max: np.ndarray,
        *,
        tightening: float = 0.0,
        samples: int = 48,
        seed: int = 0,
        cost_scale: float = 1.0,
        inflation: float = 1.5,
        backoff: float = 0.8,
        alpha_v_gap: float = 0.1,
        compile: bool = True,
    ) -> None:
        from etmpc_gym.mpc.compiled import BufferedFunction, compiled_function

        nx, nu = _function_dims(F, "F")
        _check_options(samples, seed, inflation, backoff, alpha_v_gap)
        if not (math.isfinite(cost_scale) and cost_scale > 0):
            raise ValueError(f"cost_scale must be finite and > 0, got {cost_scale}")
        # The goal only has to lie in the box here; `__call__` checks each goal.
        centre = (np.asarray(x_max, dtype=float) + np.asarray(x_min, dtype=float)) / 2
        u_centre = (np.asarray(u_max, dtype=float) + np.asarray(u_min, dtype=float)) / 2
        self._prob = _problem(nx, nu, Q, R, centre, u_centre, x_min, x_max, u_min, u_max, tightening)
        self.nx, self.nu = nx, nu
        self.samples = int(samples)
        self.cost_scale, self.inflation = float(cost_scale), float(inflation)
        self.backoff, self.alpha_v_gap = float(backoff), float(alpha_v_gap)
        rng = np.random.default_rng(seed)
        Z = rng.standard_normal((nx, self.samples))
        self._Z = Z / np.linalg.norm(Z, axis=0, keepdims=True)
        x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
        out = F(x, u)
        jac = ca.Function(
            "etmpc_goal_linearise",
            [x, u],
            [ca.densify(ca.jacobian(out, x)), ca.densify(ca.jacobian(out, u))],
            ["x", "u"],
            ["A", "B"],
        )
        batch = self.samples * max(_COARSE_LEVELS, _FINE_LEVELS)
        X, U = ca.MX.sym("X", nx, batch), ca.MX.sym("U", nu, batch)
        rollout = ca.Function("etmpc_goal_batch", [X, U], [F.map(batch)(X, U)], ["X", "U"], ["X_next"])
        self._jac = BufferedFunction(compiled_function(jac) if compile else jac)
        self._batch = BufferedFunction(compiled_function(rollout) if compile else rollout)
        self._batch_size = batch
        #: Factor in `(0, 1]` on every `alpha` (a calibration against `discrete_terminal`, see `RobustNMPC`).
        self.level_scale = 1.0

    def _step_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """`F` on the columns of `X (nx, n)`, `U (nu, n)`, `n <= batch` (padded with the first column)."""
        n = X.shape[1]
        fun, size = self._batch, self._batch_size
        Xp = np.empty((self.nx, size))
        Up = np.empty((self.nu, size))
        Xp[:, :n], Up[:, :n] = X, U
        Xp[:, n:], Up[:, n:] = X[:, :1], U[:, :1]
        fun.inputs["X"][:] = Xp.ravel(order="F")
        fun.inputs["U"][:] = Up.ravel(order="F")
        fun()
        return fun.outputs["X_next"].reshape(size, self.nx).T[:, :n]

    def linearise(self, x_goal: np.ndarray, u_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`A = dF/dx`, `B = dF/du` at `(x_goal, u_goal)`."""
        fun = self._jac
        fun.inputs["x"][:] = x_goal
        fun.inputs["u"][:] = u_goal
        fun()
        A = fun.outputs["A"].reshape(self.nx, self.nx, order="F").copy()
        B = fun.outputs["B"].reshape(self.nx, self.nu, order="F").copy()
        return A, B

    def __call__(self, x_goal: np.ndarray, u_goal: np.ndarray) -> TerminalIngredients:
        """The ingredients at the goal `(x_goal, u_goal)` (an equilibrium of `F`, not checked).

        Raises:
            ValueError: If the goal is not strictly inside the tightened box (or `u_goal` inside U), the
                linearisation is not stabilisable, or the decrease fails on every shell.
        """
        base = self._prob
        prob = _problem(
            self.nx,
            self.nu,
            base.Q,
            base.R,
            x_goal,
            u_goal,
            base.x_lo,
            base.x_hi,
            base.u_lo,
            base.u_hi,
            0.0,
        )
        A, B = self.linearise(prob.x_goal, prob.u_goal)
        P_lqr, K = solve_dare(A, B, self.cost_scale * prob.Q, self.cost_scale * prob.R)
        P = self.inflation * P_lqr
        upper = _linear_level(prob, P, K)
        S = _inv_sqrt(P) @ self._Z
        xg, ug = prob.x_goal[:, None], prob.u_goal[:, None]
        n = self.samples

        def shells(levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """Per level: whether every sample passes, and the largest `V(F(x, h(x)))`."""
            dX = np.concatenate([S * math.sqrt(level) for level in levels], axis=1)
            dU = K @ dX
            dX_next = self._step_batch(xg + dX, ug + dU) - xg
            stage = self.cost_scale * _stage(prob, dX, dU)
            v_next = _quad(P, dX_next)
            value = v_next - _quad(P, dX) + stage - 1e-12 * np.repeat(levels, n)
            ok = np.isfinite(value) & (value <= 0)
            return ok.reshape(len(levels), n).all(axis=1), np.where(
                np.isfinite(v_next), v_next, np.inf
            ).reshape(len(levels), n).max(axis=1)

        def first_passing(ok: np.ndarray) -> int:
            """Index from which every shell of a decreasing grid passes (`len(ok)`: none does)."""
            failing = np.flatnonzero(~ok)
            return int(failing[-1]) + 1 if failing.size else 0

        top = upper / self.backoff
        coarse = top * _COARSE_RATIO ** -np.arange(_COARSE_LEVELS, dtype=float)
        start = first_passing(shells(coarse)[0])
        if start == _COARSE_LEVELS:
            raise ValueError(
                f"the decrease condition fails even at level {coarse[-1]:.3g}: increase `inflation` or "
                "check the dynamics/goal"
            )
        level = coarse[start]
        if start > 0:  # refine between the passing level and the failing one above it
            fine = level * _COARSE_RATIO ** (np.arange(_FINE_LEVELS, 0, -1) / (_FINE_LEVELS + 1))
            cut = first_passing(shells(fine)[0])
            if cut < _FINE_LEVELS:
                level = fine[cut]
        alpha = min(upper, self.backoff * level) * self.level_scale
        v_level = float(shells(np.array([alpha]))[1][0])
        decay = min(_decay_rate(prob, P, K), 1.0)
        alpha_v = min(_alpha_v(v_level, alpha, self.alpha_v_gap), (1 - decay) * alpha)
        alpha_v = alpha_v if alpha_v > 0 else alpha
        return TerminalIngredients(P, K, prob.x_goal, prob.u_goal, alpha, alpha_v, "discrete")
