"""The time-varying LQR and feed-forward along a reference (steps 1 and 2 of `etmpc_gym.mpc.tracking`).

- `lqr_block`: one block of indices of a `TrackingDesign`: the reference there, the backward Riccati
  recursion (`etmpc_gym.mpc.riccati.tv_riccati`) from the DARE at the look-ahead's end, the gains `K_s`,
  the terminal weights `P_s = inflation S_s` and the feed-forward inputs `ubar_s`;
- `affine_feedforward`: the feed-forward `k_s` of the optimal affine law of the linearised error with the
  reference's own gap `d_s`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from etmpc_gym.mpc.riccati import solve_dare, tv_riccati

__all__ = ["Reference", "TrackingBlocks", "affine_feedforward", "lqr_block"]

#: A reference: `times (n,) -> (x_ref (n, nx), u_ref (n, nu))`.
Reference = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class TrackingBlocks(Protocol):
    """What `lqr_block` reads of a tracking design (`etmpc_gym.mpc.tracking.TrackingDesign` has it)."""

    Q: np.ndarray
    R: np.ndarray
    block: int
    dt: float
    inflation: float
    lookahead: int
    nu: int
    nx: int

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`F(x, u)`, `dF/dx`, `dF/du` at one point."""
        ...


def lqr_block(
    d: TrackingBlocks, reference: Reference, start: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The time-varying LQR of the indices `start .. start + d.block - 1`, from their own look-ahead.

    Returns:
        Over the block: `x_ref (block, nx)`, `u_ref (block, nu)`, the feed-forward inputs `ubar_s`
        `(block, nu)`, the gains `K_s (block, nu, nx)` and the terminal weights `P_s (block, nx, nx)`.
    """
    stop = start + d.block
    times = d.dt * np.arange(start, stop + d.lookahead + 1)
    x_ref, u_ref = reference(times)
    x_ref, u_ref = np.asarray(x_ref, dtype=float), np.asarray(u_ref, dtype=float)
    count = stop + d.lookahead - start
    A = np.empty((count, d.nx, d.nx))
    B = np.empty((count, d.nx, d.nu))
    gaps = np.empty((count, d.nx))
    for i in range(count):
        x_next, A[i], B[i] = d.step(x_ref[i], u_ref[i])
        gaps[i] = x_next - x_ref[i + 1]
    # The steady solution of the linearisation at the look-ahead's end, then backwards.
    S_end, _ = solve_dare(A[-1], B[-1], d.Q, d.R)
    S, K = tv_riccati(A, B, d.Q, d.R, S_end)
    u_ff = u_ref[:count] + affine_feedforward(A, B, d.R, S, gaps)
    keep = slice(0, d.block)
    P = d.inflation * S[keep]
    return x_ref[keep], u_ref[keep], u_ff[keep], K[keep], P


def affine_feedforward(
    A: np.ndarray, B: np.ndarray, R: np.ndarray, S: np.ndarray, gaps: np.ndarray
) -> np.ndarray:
    """The feed-forward `k_l` of the optimal affine law of `e+ = A_l e + B_l du + d_l`.

    Step 2 of the construction in `etmpc_gym.mpc.tracking`'s module docstring.

    Args:
        A: `(T, n, n)`.
        B: `(T, n, m)`.
        R: The input weight.
        S: The Riccati matrices of `(A, B)`, `(T + 1, n, n)` (`tv_riccati`).
        gaps: The affine terms `d_l`, `(T, n)`.

    Returns:
        `k` `(T, m)`: `du = K_l e + k_l` minimises `sum e'Qe + du'R du + e_T' S_T e_T`.
    """
    T = A.shape[0]
    k = np.empty((T, B.shape[2]))
    g = np.zeros(A.shape[1])
    for i in range(T - 1, -1, -1):
        Sn, Bi = S[i + 1], B[i]
        pull = Sn @ gaps[i] + g
        k[i] = -np.linalg.solve(R + Bi.T @ Sn @ Bi, Bi.T @ pull)
        g = A[i].T @ (Sn @ (Bi @ k[i] + gaps[i]) + g)
    return k
