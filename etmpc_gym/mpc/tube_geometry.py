"""The tube's geometry in numpy: the design region, the square roots of the metric, the design's gain.

The rate model (`etmpc_gym.mpc.tube_rates`), its worst-case ascent (`etmpc_gym.mpc.tube_ascent`) and the
certifiers (`etmpc_gym.mpc.certify_cell`, `etmpc_gym.mpc.tube_certify`) share these: the region
`X_R x U_R x {||e||_P <= r}` they search or cover (`Region`), the metric `P` they measure in
(`sqrtm_pair`), and the ancillary gain `K = -(B' P B)^-1 B' P (A - A*)`, the `P`-weighted least-squares
match of the target `A*`, at many points at once (`design_gains`, on the analytical-Jacobian paths);
and the certifiers' halving of their open cells (`bisect_cells`).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np

__all__ = ["Region", "bisect_cells", "design_gains", "sqrtm_pair"]


@dataclass(frozen=True)
class Region:
    """The design region: `X_R = [x_lo, x_hi]`, `U_R = [u_lo, u_hi]`, the tube's `P`-norm radius `r`."""

    x_lo: np.ndarray
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    radius: float = 0.0

    def with_radius(self, radius: float) -> Region:
        """The same boxes with the tube radius `radius`."""
        return Region(self.x_lo, self.x_hi, self.u_lo, self.u_hi, float(radius))


def design_gains(A: np.ndarray, B: np.ndarray, P: np.ndarray, A_star: np.ndarray) -> np.ndarray:
    """`K = -(B' P B)^-1 B' P (A - A*)` for the rows of `A (n, nx, nx)`, `B (n, nx, nu)` (NaN if singular).

    Args:
        A: `dF/dx` at `n` points, `(n, nx, nx)`.
        B: `dF/du` at the same points, `(n, nx, nu)`.
        P: The metric, `(nx, nx)`.
        A_star: The target error dynamics, `(nx, nx)`.

    Returns:
        The gains `(n, nu, nx)`; a row whose `B' P B` is singular is NaN.
    """
    BtP = np.swapaxes(B, 1, 2) @ P
    try:
        return -np.linalg.solve(BtP @ B, BtP @ (A - A_star))
    except np.linalg.LinAlgError:
        out = np.full((A.shape[0], B.shape[2], A.shape[1]), np.nan)
        for i in range(A.shape[0]):
            with contextlib.suppress(np.linalg.LinAlgError):
                out[i] = -np.linalg.solve(BtP[i] @ B[i], BtP[i] @ (A[i] - A_star))
        return out


def sqrtm_pair(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(P^1/2, P^-1/2)` of a symmetric positive definite `P` (eigendecomposition)."""
    w, V = np.linalg.eigh(P)
    return (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T


def bisect_cells(
    lo: np.ndarray, hi: np.ndarray, weights: np.ndarray | float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Halve each cell `[lo_i, hi_i]` (rows of `(cells, d)`) along its widest side, `weights` weighting them.

    Returns:
        The `2 cells` halves, `(lower corners, upper corners)`: the cells' lower halves, then their upper
        halves.
    """
    axis = np.argmax((hi - lo) * weights, axis=1)
    rows = np.arange(lo.shape[0])
    half = (lo[rows, axis] + hi[rows, axis]) / 2
    left_hi, right_lo = hi.copy(), lo.copy()
    left_hi[rows, axis] = half
    right_lo[rows, axis] = half
    return np.concatenate([lo, right_lo]), np.concatenate([left_hi, hi])
