"""Proven bounds of the feedback tube's rate and input spread on one cell of the design region.

The certifier's branch and bound (`etmpc_gym.mpc.certify_rate`) needs, on each cell `c +- h` of
`X_R x U_R` and the tube `||e||_P <= r`, upper bounds of

    g(z, v, e) = ||P^1/2 J(z, v, e) P^-1/2||_2,   J = dF/dx + dF/du K(z, v) at (z + e, v + K e),
    s_i(z, v) = ||K_i(z, v) P^-1/2||                                           (joint i's input spread).

`CellEnclosure` gives them for many cells at once, with the values at the cells' centres:

- **Enclosure on a cell.** On a cell `c +- h` of `X_R x U_R` (the tube's deviations entering as the box
  around the ellipsoid, `|e_i| <= r sqrt((P^-1)_ii)`, never split) every entry of `G = P^1/2 J P^-1/2`
  and of `K P^-1/2` is enclosed by a second-order Taylor model in the cell's normalised coordinates
  (`etmpc_gym.mpc.certify_taylor`): `G(eps) = G_0 + sum_k G_k eps_k + eps' Q eps + Delta`, `|eps_k| <= 1`,
  `|Delta| <= R` entrywise, with rigorous remainders and outward rounding (with `order=3` a third-order
  model, `etmpc_gym.mpc.certify_taylor3`, whose cubic part joins `R`). The expression enclosed is the
  closed loop computed in a well-conditioned form: `K = -T (T'B'PBT)^-1 T'B'P (A - A*)` with
  `T = (B_0' P B_0)^-1/2` fixed at the region's centre, which is the design's gain
  `-(B'PB)^-1 B'P (A - A*)` exactly (the product is invariant under `B -> B T`) while its `nu x nu` system
  stays close to the identity, and the `2 x 2` inverse by its adjugate. The cells are widened by a
  relative `1e-12` over the round-off of their centres and half-widths, the tube's box by `1e-9`.
- **The norm of the enclosure.** `sup ||G|| <= max_v ||G_0' + sum_k G_k v_k|| + sum_(e) ||G_k|| +
  ||Q_abs + R||`: the affine part is convex in `eps`, so its maximum over the cell's `nx + nu` split
  coordinates is at one of its vertices `v` (64 on the 2-link arm; beyond 10 coordinates the triangle
  inequality instead); the tube's coordinates add their coefficients' norms
  (triangle inequality); the quadratic part (its diagonal `Q_kk eps_k^2` centred into `G_0'`) and the
  remainder are bounded entrywise by a nonnegative matrix, whose spectral norm bounds that of every
  matrix it dominates. The spreads are bounded the same way, row by row. The norms (LAPACK's singular
  values, backward stable) are raised by a relative `1e-12`, which also covers the round-off of `P^1/2`
  and `P^-1/2` computed from `P`.

The enclosure rests on the RK4 map `F` as the CasADi SX graph the design uses, the metric and target of
the design, the region's boxes, and IEEE float64 arithmetic with numpy's libm for `sin` and `cos`
(covered by the relative slack of the Taylor models).
"""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback
from etmpc_gym.mpc.certify_taylor import TaylorFunction
from etmpc_gym.mpc.certify_taylor3 import TaylorFunction3
from etmpc_gym.mpc.tube_geometry import sqrtm_pair

__all__ = ["ORDERS", "CellEnclosure", "closed_loop_function"]

#: Orders of the Taylor models a `CellEnclosure` can use.
ORDERS = (2, 3)

_NORM_SLACK = 1e-12
# Relative widening of every cell (and of the region) over the round-off of its centre and half-width.
_COVER = 1e-12
_MAX_VERTEX_DIMENSION = 10


def closed_loop_function(F: ca.Function, P: np.ndarray, A_star: np.ndarray, T: np.ndarray) -> ca.Function:
    """`(z, v, e) -> (vec(P^1/2 J P^-1/2), vec(K P^-1/2))` in the well-conditioned form (module docstring).

    Args:
        F: The RK4 map (an SX function, or one that can be called on SX symbols).
        P: The metric.
        A_star: The target error dynamics.
        T: The fixed `nu x nu` input scaling (any invertible matrix gives the same values).
    """
    nx, nu = F.size1_in(0), F.size1_in(1)
    P_half, P_inv_half = (ca.DM(m) for m in sqrtm_pair(P))
    z, v, e = ca.SX.sym("z", nx), ca.SX.sym("v", nu), ca.SX.sym("e", nx)
    x_next = F(z, v)
    A, B = ca.jacobian(x_next, z), ca.jacobian(x_next, v)
    T, P_dm = ca.DM(T), ca.DM(P)
    BT = ca.mtimes(B, T)
    N = ca.mtimes([BT.T, P_dm, BT])
    if nu == 1:
        N_inv = 1 / N
    elif nu == 2:
        det = N[0, 0] * N[1, 1] - N[0, 1] * N[1, 0]
        N_inv = ca.vertcat(ca.horzcat(N[1, 1], -N[0, 1]), ca.horzcat(-N[1, 0], N[0, 0])) / det
    else:
        N_inv = ca.inv(N)
    K = -ca.mtimes([T, N_inv, BT.T, P_dm, A - ca.DM(A_star)])
    J = ca.jacobian(F(z + e, v + ca.mtimes(K, e)), e)
    G = ca.mtimes([P_half, J, P_inv_half])
    return ca.Function("tube_certificate", [z, v, e], [ca.vec(G), ca.vec(ca.mtimes(K, P_inv_half))])


def _input_scaling(F: ca.Function, P: np.ndarray, z: np.ndarray, v: np.ndarray) -> np.ndarray:
    """`T = (B' P B)^-1/2` at `(z, v)`: the input scaling that makes `P^1/2 B T` orthonormal there."""
    x, u = ca.SX.sym("x", F.size1_in(0)), ca.SX.sym("u", F.size1_in(1))
    B = np.array(ca.Function("B", [x, u], [ca.jacobian(F(x, u), u)])(z, v))
    w, V = np.linalg.eigh(B.T @ P @ B)
    if not np.all(w > 0):
        raise ValueError("dF/du has no full column rank at the region's centre: the gain is not defined")
    return (V / np.sqrt(w)) @ V.T


def _vertices(d: int) -> np.ndarray:
    return np.array(list(itertools.product((-1.0, 1.0), repeat=d)))


def _matrix_bounds(forms, rows: int, cols: int, split: int, vertices: np.ndarray) -> np.ndarray:
    """Upper bounds of `||M||_2` over each cell for the forms of `vec(M)` (column-major), `(cells,)`."""
    c, a, Q, r = forms
    n, _, m = a.shape
    diag = np.diagonal(Q, axis1=-2, axis2=-1)
    centre = c + diag.sum(axis=-1) / 2
    quad = np.abs(Q).sum(axis=(-2, -1)) - np.abs(diag).sum(axis=-1) / 2
    with np.errstate(invalid="ignore", over="ignore"):
        rest = (quad + r).reshape(n, cols, rows).transpose(0, 2, 1)
        M0 = centre.reshape(n, cols, rows).transpose(0, 2, 1)
        coef = a.reshape(n, cols, rows, m).transpose(0, 2, 1, 3)
        finite = np.isfinite(rest).all(axis=(1, 2)) & np.isfinite(M0).all(axis=(1, 2))
        finite &= np.isfinite(coef).all(axis=(1, 2, 3))
        rest, M0 = np.where(finite[:, None, None], rest, 0.0), np.where(finite[:, None, None], M0, 0.0)
        coef = np.where(finite[:, None, None, None], coef, 0.0)
        rest = rest + _NORM_SLACK * (np.abs(M0) + np.abs(coef).sum(axis=-1))  # the corner sums' round-off
        corner = M0[:, None] + np.einsum("nijk,vk->nvij", coef[..., :split], vertices)
        affine = np.linalg.norm(corner, 2, axis=(-2, -1)).max(axis=1)
        if m > split:
            affine = affine + np.linalg.norm(coef[..., split:].transpose(0, 3, 1, 2), 2, axis=(-2, -1)).sum(
                axis=1
            )
        bound = (affine + np.linalg.norm(rest, 2, axis=(-2, -1))) * (1 + _NORM_SLACK) + 1e-300
    return np.where(finite, bound, np.inf)


def _spread_bounds(forms, nu: int, nx: int, split: int, vertices: np.ndarray) -> np.ndarray:
    """Upper bounds of each row's norm of `K P^-1/2` over each cell, `(cells, nu)`."""
    c, a, Q, r = forms
    n = c.shape[0]
    diag = np.diagonal(Q, axis1=-2, axis2=-1)
    centre = (c + diag.sum(axis=-1) / 2).reshape(n, nx, nu).transpose(0, 2, 1)
    rest = (
        (np.abs(Q).sum(axis=(-2, -1)) - np.abs(diag).sum(axis=-1) / 2 + r)
        .reshape(n, nx, nu)
        .transpose(0, 2, 1)
    )
    m = a.shape[-1]
    coef = a.reshape(n, nx, nu, m).transpose(0, 2, 1, 3)
    with np.errstate(invalid="ignore", over="ignore"):
        rest = rest + _NORM_SLACK * (np.abs(centre) + np.abs(coef).sum(axis=-1))  # the corner sums' round-off
        corner = centre[:, None] + np.einsum("nijk,vk->nvij", coef[..., :split], vertices)
        affine = np.linalg.norm(corner, axis=-1).max(axis=1)
        if m > split:  # the tube's coordinates (the gain does not depend on them: zero coefficients)
            affine = affine + np.linalg.norm(coef[..., split:], axis=-2).sum(axis=-1)
        bound = (affine + np.linalg.norm(rest, axis=-1)) * (1 + _NORM_SLACK) + 1e-300
    return np.where(np.isfinite(bound), bound, np.inf)


class CellEnclosure:
    """Proven bounds of the rate and the spreads on cells of the design's region (module docstring).

    Args:
        F: The RK4 map of the design.
        anc: The design (metric, target, regions).
        tube_radius: The tube's `P`-norm radius (its bounding box enters every cell).
        order: The Taylor models' order: 2 (`etmpc_gym.mpc.certify_taylor`) or 3
            (`etmpc_gym.mpc.certify_taylor3`, the cubic terms of the split coordinates kept; about twice
            the cost of a cell, and a remainder of fourth order instead of third). The cubic part enters
            the norm's bound entrywise, with the remainder.

    Calling it on cells given by their corners in the region's unit coordinates, `(n, d)` each with
    `d = nx + nu` (`z`, then `v`), returns the bounds of the rate `(n,)` and of the spreads `(n, nu)` over
    the cells (`inf` where an enclosure is not finite), and the values at the cells' centres (at `e = 0`,
    in float64: attained values, not bounds).
    """

    def __init__(self, F: ca.Function, anc: AncillaryFeedback, tube_radius: float, order: int = 2) -> None:
        if isinstance(order, bool) or order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
        self.order = order
        self.nx, self.nu = F.size1_in(0), F.size1_in(1)
        self.lo = np.r_[anc.x_lo, anc.u_lo].astype(float)
        self.width = np.r_[anc.x_hi - anc.x_lo, anc.u_hi - anc.u_lo].astype(float)
        self.dimension = self.width.size
        centre = self.lo + self.width / 2
        T = _input_scaling(F, anc.P, centre[: self.nx], centre[self.nx :])
        self.function = closed_loop_function(F, anc.P, anc.A_star, T)
        split = self.nx + self.nu
        self.taylor = TaylorFunction(self.function) if order == 2 else TaylorFunction3(self.function, split)
        self._maps: dict[int, ca.Function] = {}
        # The box around the tube's ellipsoid (raised over the round-off of the inverse of P).
        self.e_half = float(tube_radius) * np.sqrt(np.diag(np.linalg.inv(anc.P))) * (1 + 1e-9)
        # The affine part's maximum at the vertices of the split coordinates (up to 2^10 of them);
        # beyond that every coefficient enters by the triangle inequality.
        self.split = self.dimension if self.dimension <= _MAX_VERTEX_DIMENSION else 0
        self.vertices = _vertices(self.split)

    def __call__(
        self, cell_lo: np.ndarray, cell_hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`(rate bounds, spread bounds, rates at the centres, spreads at the centres)` (class docstring)."""
        nx, nu = self.nx, self.nu
        n = cell_lo.shape[0]
        mid = self.lo + (cell_lo + cell_hi) / 2 * self.width
        half = (cell_hi - cell_lo) / 2 * self.width
        # Cover the cell's exact corners despite the rounding of the centre and half-width.
        half = half + _COVER * (np.abs(mid) + half) + 1e-300
        centres = [mid[:, :nx], mid[:, nx:], np.zeros((n, nx))]
        halves = [half[:, :nx], half[:, nx:], np.tile(self.e_half, (n, 1))]
        g_forms, k_forms = (self._quadratic(forms) for forms in self.taylor(centres, halves))
        g_up = _matrix_bounds(g_forms, nx, nx, self.split, self.vertices)
        s_up = _spread_bounds(k_forms, nu, nx, self.split, self.vertices)
        g_mid, s_mid = self.values(mid)
        return g_up, s_up, g_mid, s_mid

    @staticmethod
    def _quadratic(forms):
        """A third-order form as a second-order one: the cubic part's absolute sum into the remainder."""
        if len(forms) == 4:
            return forms
        c, a, Q, C, r = forms
        with np.errstate(invalid="ignore", over="ignore"):
            return c, a, Q, r + np.abs(C).sum(axis=(-3, -2, -1))

    def values(self, zv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rate `(n,)` and spreads `(n, nu)` at the points `zv` `(n, d)` with `e = 0`, in float64."""
        nx, nu = self.nx, self.nu
        n = zv.shape[0]
        if n not in self._maps:
            self._maps[n] = self.function.map(n)
        G, KP = self._maps[n](zv[:, :nx].T, zv[:, nx:].T, np.zeros((nx, n)))
        G = np.array(G).reshape(nx, nx, n).transpose(2, 1, 0)
        KP = np.array(KP).reshape(nx, nu, n).transpose(2, 1, 0)
        with np.errstate(invalid="ignore", over="ignore"):
            ok = np.isfinite(G).all(axis=(1, 2))
            g = np.linalg.norm(np.where(ok[:, None, None], G, 0.0), 2, axis=(1, 2))
        return np.where(ok, g, np.inf), np.linalg.norm(KP, axis=2)
