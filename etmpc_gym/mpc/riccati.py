"""Riccati and Lyapunov equations in numpy (no scipy): the LQR behind the terminal ingredients.

- `solve_dare`: the discrete algebraic Riccati equation by structured doubling, refined by Hewer (Newton)
  steps; `solve_care`: the continuous one by the matrix-sign function, refined by Kleinman steps. Each
  checks the stabilisability of `(A, B)` first (PBH test), and its answer by the relative residual
  (`dare_residual`, `care_residual`) and the closed-loop eigenvalues.
- `lyap_discrete`, `lyap_continuous`: the Lyapunov equations in Kronecker form (the state sizes of a
  manipulator), the Newton steps of the two solvers; the feedback tube's metric uses the discrete one.
- `tv_riccati`: the backward Riccati recursion of a time-varying linear system (the LQR along a moving
  reference, `etmpc_gym.mpc.tracking`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "care_residual",
    "dare_residual",
    "lyap_continuous",
    "lyap_discrete",
    "solve_care",
    "solve_dare",
    "tv_riccati",
]

# A Riccati solution is accepted when its relative residual is below this.
_RESIDUAL_TOL = 1e-9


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


def lyap_discrete(Ac: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Solve `X = Ac' X Ac + W` (Kronecker form; fine for the state sizes of a manipulator)."""
    n = Ac.shape[0]
    lhs = np.eye(n * n) - np.kron(Ac.T, Ac.T)
    X = np.linalg.solve(lhs, W.reshape(-1)).reshape(n, n)
    return (X + X.T) / 2


def lyap_continuous(Ac: np.ndarray, W: np.ndarray) -> np.ndarray:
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
    return lyap_discrete(Ac, Q + K.T @ R @ K)


def _kleinman_step(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, K: np.ndarray) -> np.ndarray:
    Ac = A + B @ K
    return lyap_continuous(Ac, Q + K.T @ R @ K)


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


def tv_riccati(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S_end: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The backward Riccati recursion of `x_{l+1} = A_l x_l + B_l u_l` with the cost `x'Qx + u'Ru`.

    `S_T = S_end`, `K_l = -(R + B_l' S_{l+1} B_l)^-1 B_l' S_{l+1} A_l`, `S_l = Q + K_l' R K_l + (A_l + B_l
    K_l)' S_{l+1} (A_l + B_l K_l)` (the Joseph form: symmetric positive definite whenever `S_{l+1}` is),
    for `l = T-1, ..., 0`. It gives `x' S_l x = x' Q x + u' R u + x+' S_{l+1} x+` exactly under `u = K_l x`.

    Args:
        A: State matrices `(T, n, n)`.
        B: Input matrices `(T, n, m)`.
        Q: State weight, symmetric positive definite.
        R: Input weight, symmetric positive definite.
        S_end: The terminal weight `S_T`, symmetric positive definite `(n, n)`.

    Returns:
        `(S, K)`: `S` `(T + 1, n, n)` (`S[T] = S_end`) and the gains `K` `(T, m, n)`.

    Raises:
        ValueError: On shapes that do not match, non-finite data, or weights that are not symmetric
            positive definite.
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or B.ndim != 3 or B.shape[:2] != A.shape[:2]:
        raise ValueError(f"A must be (T, n, n) and B (T, n, m), got {A.shape} and {B.shape}")
    T, n, m = A.shape[0], A.shape[1], B.shape[2]
    _check_lqr_data(A[0] if T else np.eye(n), B[0] if T else np.zeros((n, m)), Q, R)
    Q, R = (np.asarray(w, dtype=float) for w in (Q, R))
    Q, R = (Q + Q.T) / 2, (R + R.T) / 2
    S_end = np.asarray(S_end, dtype=float)
    if S_end.shape != (n, n) or not np.all(np.isfinite(S_end)) or not np.allclose(S_end, S_end.T):
        raise ValueError(f"S_end must be a finite symmetric ({n}, {n}) matrix, got shape {S_end.shape}")
    if np.linalg.eigvalsh(S_end).min() <= 0:
        raise ValueError("S_end must be positive definite (smallest eigenvalue > 0)")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("A and B must be finite")
    S = np.empty((T + 1, n, n))
    K = np.empty((T, m, n))
    S[T] = (S_end + S_end.T) / 2
    for i in range(T - 1, -1, -1):
        Sn, Al, Bl = S[i + 1], A[i], B[i]
        bs = Bl.T @ Sn
        K[i] = gain = -np.linalg.solve(R + bs @ Bl, bs @ Al)
        closed = Al + Bl @ gain
        Sl = Q + gain.T @ R @ gain + closed.T @ Sn @ closed
        S[i] = (Sl + Sl.T) / 2
    return S, K
