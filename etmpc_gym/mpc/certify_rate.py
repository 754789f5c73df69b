"""A proven upper bound of the feedback tube's contraction rate and input spread (branch and bound).

The tube (`etmpc_gym.mpc.tube`) needs, over the design region `X_R x U_R` and the tube `||e||_P <= r`,

    rho  >=  g(z, v, e) = ||P^1/2 J(z, v, e) P^-1/2||_2,   J = dF/dx + dF/du K(z, v) at (z + e, v + K e),
    s_i  >=  ||K_i(z, v) P^-1/2||                                              (joint i's input spread).

`certify_rate` proves both over the whole region:

- **Enclosure on a cell.** On a cell `c +- h` of `X_R x U_R` (the tube's deviations entering as the box
  around the ellipsoid, `|e_i| <= r sqrt((P^-1)_ii)`, never split) every entry of `G = P^1/2 J P^-1/2`
  and of `K P^-1/2` is enclosed by a second-order Taylor model in the cell's normalised coordinates
  (`etmpc_gym.mpc.certify_taylor`): `G(eps) = G_0 + sum_k G_k eps_k + eps' Q eps + Delta`, `|eps_k| <= 1`,
  `|Delta| <= R` entrywise, with rigorous remainders and outward rounding. The expression enclosed is the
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
- **Branch and bound.** A cell whose bounds are at most the targets is closed; a cell whose centre
  already exceeds a target disproves it; any other is halved along the coordinate of the largest
  weighted width (the weights measured once on the root cell: the cube root of each coordinate's own
  excess, the remainder being of third order). The closed cells tile the region (each split replaces a
  cell by its two halves), so when the queue empties the largest closed bound is a bound of the
  supremum over the whole region.

What the certificate rests on: the RK4 map `F` as the CasADi SX graph the design uses (the same
arithmetic the controller predicts with), the metric and target of the design, the region's boxes, and
IEEE float64 arithmetic with numpy's libm for `sin` and `cos` (covered by the relative slack of the Taylor
models).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback
from etmpc_gym.mpc.certify_taylor import TaylorFunction
from etmpc_gym.mpc.tube_rates import sqrtm_pair

__all__ = [
    "CERTIFICATE_FORMAT",
    "MARGIN_STEPS",
    "CellEnclosure",
    "RateCertificate",
    "cached_certificate",
    "certified_ancillary",
    "certify_rate",
    "closed_loop_function",
]

_log = logging.getLogger(__name__)
#: Version of the method and of the cached record; part of the cache key.
CERTIFICATE_FORMAT = "etmpc_gym.certificate/1"
_NORM_SLACK = 1e-12
# Relative widening of every cell (and of the region) over the round-off of its centre and half-width.
_COVER = 1e-12
_MAX_VERTEX_DIMENSION = 10


@dataclass(frozen=True, eq=False)
class RateCertificate:
    """The outcome of `certify_rate`.

    Attributes:
        certified: Every cell closed below both targets.
        upper: The proven bound of the rate over the region (the largest closed cell's bound; `inf`
            when not certified).
        lower_found: The largest rate evaluated at a cell's centre (every value is attained: a lower
            bound of the supremum).
        spread_upper: The proven bound of each joint's input spread (`inf` when not certified).
        spread_lower_found: The largest spread evaluated at a cell's centre, per joint.
        cells: Closed cells (they tile the region).
        evaluated: Cells evaluated.
        seconds: Time taken.
        target: The rate the branch and bound tried to prove.
        spread_target: The spreads it tried to prove.
        tube_radius: The `P`-norm radius of the tube the rate is proven on.
        reason: Why it failed (`""` when certified).
        cell_lo: Closed cells' lower corners in the region's unit coordinates `(cells, d)` (`z`, then
            `v`), or `None`.
        cell_hi: Their upper corners.
    """

    certified: bool
    upper: float
    lower_found: float
    spread_upper: np.ndarray
    spread_lower_found: np.ndarray
    cells: int
    evaluated: int
    seconds: float
    target: float
    spread_target: np.ndarray
    tube_radius: float
    reason: str = ""
    cell_lo: np.ndarray | None = None
    cell_hi: np.ndarray | None = None

    @property
    def gap(self) -> float:
        """`upper - lower_found`: how far the proven bound may lie above the true supremum."""
        return self.upper - self.lower_found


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

    Calling it on cells given by their corners in the region's unit coordinates, `(n, d)` each with
    `d = nx + nu` (`z`, then `v`), returns the bounds of the rate `(n,)` and of the spreads `(n, nu)` over
    the cells (`inf` where an enclosure is not finite), and the values at the cells' centres (at `e = 0`,
    in float64: attained values, not bounds).
    """

    def __init__(self, F: ca.Function, anc: AncillaryFeedback, tube_radius: float) -> None:
        self.nx, self.nu = F.size1_in(0), F.size1_in(1)
        self.lo = np.r_[anc.x_lo, anc.u_lo].astype(float)
        self.width = np.r_[anc.x_hi - anc.x_lo, anc.u_hi - anc.u_lo].astype(float)
        self.dimension = self.width.size
        centre = self.lo + self.width / 2
        T = _input_scaling(F, anc.P, centre[: self.nx], centre[self.nx :])
        self.function = closed_loop_function(F, anc.P, anc.A_star, T)
        self.taylor = TaylorFunction(self.function)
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
        g_forms, k_forms = self.taylor(centres, halves)
        g_up = _matrix_bounds(g_forms, nx, nx, self.split, self.vertices)
        s_up = _spread_bounds(k_forms, nu, nx, self.split, self.vertices)
        g_mid, s_mid = self.values(mid)
        return g_up, s_up, g_mid, s_mid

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


def certify_rate(
    F: ca.Function,
    anc: AncillaryFeedback,
    *,
    target: float | None = None,
    spread_target: np.ndarray | None = None,
    tube_radius: float | None = None,
    max_cells: int = 400_000,
    max_seconds: float = 900.0,
    batch: int = 256,
) -> RateCertificate:
    """Prove `sup g <= target` and `sup ||K_i P^-1/2|| <= spread_target_i` over the design's region.

    Args:
        F: The RK4 map of the design.
        anc: The design: its metric `P`, target `A*` and regions `X_R`, `U_R`.
        target: The rate to prove (default `anc.rho`), in `(0, inf)`.
        spread_target: The spreads to prove (default `anc.input_spread` raised by 5 %).
        tube_radius: The tube's `P`-norm radius (default `anc.tube_radius`).
        max_cells: Budget of cells evaluated.
        max_seconds: Budget of time (checked between batches).
        batch: Cells evaluated at once.

    Returns:
        The `RateCertificate` (`certified=False` with the reason when a centre exceeds a target or a
        budget runs out).

    Raises:
        ValueError: On a design without a state region, or invalid targets or budgets.
    """
    start = time.perf_counter()
    if anc.x_lo is None or anc.x_hi is None:
        raise ValueError("anc must carry its state region X_R (x_lo, x_hi)")
    nu = F.size1_in(1)
    target = float(anc.rho if target is None else target)
    if not (math.isfinite(target) and target > 0):
        raise ValueError(f"target must be finite and > 0, got {target!r}")
    spread_t = anc.input_spread * 1.05 if spread_target is None else np.asarray(spread_target, dtype=float)
    spread_t = np.broadcast_to(spread_t, (nu,)).astype(float)
    if not np.all(np.isfinite(spread_t) & (spread_t > 0)):
        raise ValueError(f"spread_target must be finite and > 0 per joint, got {spread_target!r}")
    radius = float(anc.tube_radius if tube_radius is None else tube_radius)
    if not (math.isfinite(radius) and radius >= 0):
        raise ValueError(f"tube_radius must be finite and >= 0, got {tube_radius!r}")
    for name, value in (("max_cells", max_cells), ("batch", batch)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    evaluate = CellEnclosure(F, anc, radius)
    d = evaluate.dimension

    # Weights of the split: each coordinate's own excess on the root cell, to the power 1/3.
    probe_lo, probe_hi = np.full((d, d), 0.5), np.full((d, d), 0.5)
    for k in range(d):
        probe_lo[k, k], probe_hi[k, k] = 0.375, 0.625
    g_probe, _, g_centre, _ = evaluate(probe_lo, probe_hi)
    excess = np.where(np.isfinite(g_probe), np.maximum(g_probe - g_centre, 1e-12), 1e6)
    weights = excess ** (1.0 / 3.0)
    weights /= weights.max()

    active_lo, active_hi = np.zeros((1, d)), np.ones((1, d))
    closed_lo, closed_hi = [], []
    upper, spread_upper = 0.0, np.zeros(nu)
    lower_found, spread_found = 0.0, np.zeros(nu)
    evaluated = 0

    def outcome(certified: bool, reason: str) -> RateCertificate:
        cells = int(sum(x.shape[0] for x in closed_lo))
        return RateCertificate(
            certified=certified,
            upper=upper if certified else math.inf,
            lower_found=lower_found,
            spread_upper=spread_upper if certified else np.full(nu, math.inf),
            spread_lower_found=spread_found,
            cells=cells if certified else 0,
            evaluated=evaluated,
            seconds=time.perf_counter() - start,
            target=target,
            spread_target=spread_t,
            tube_radius=radius,
            reason=reason,
            cell_lo=np.concatenate(closed_lo) if certified and closed_lo else None,
            cell_hi=np.concatenate(closed_hi) if certified and closed_hi else None,
        )

    while active_lo.shape[0]:
        if evaluated >= max_cells or time.perf_counter() - start > max_seconds:
            covered = float(
                sum(np.prod(hi - lo, axis=1).sum() for lo, hi in zip(closed_lo, closed_hi, strict=True))
            )
            closed = int(sum(x.shape[0] for x in closed_lo))
            return outcome(
                False,
                f"budget exhausted after {evaluated} cells: {closed} closed, covering "
                f"{100 * covered:.3g} % of the region, {active_lo.shape[0]} open",
            )
        # Depth first (the newest cells): the queue stays short.
        cl, ch = active_lo[-batch:], active_hi[-batch:]
        active_lo, active_hi = active_lo[:-batch], active_hi[:-batch]
        evaluated += cl.shape[0]
        g_up, s_up, g_mid, s_mid = evaluate(cl, ch)
        lower_found = max(lower_found, float(np.max(g_mid)))
        spread_found = np.maximum(spread_found, np.max(s_mid, axis=0))
        if lower_found > target or np.any(spread_found > spread_t):
            return outcome(
                False,
                f"a cell centre exceeds the target (rate {lower_found:.6g} vs {target:.6g}, spread "
                f"{np.round(spread_found, 6)} vs {np.round(spread_t, 6)})",
            )
        done = (g_up <= target) & np.all(s_up <= spread_t, axis=1)
        if np.any(done):
            closed_lo.append(cl[done])
            closed_hi.append(ch[done])
            upper = max(upper, float(np.max(g_up[done])))
            spread_upper = np.maximum(spread_upper, np.max(s_up[done], axis=0))
        open_lo, open_hi = cl[~done], ch[~done]
        if open_lo.shape[0] == 0:
            continue
        axis = np.argmax((open_hi - open_lo) * weights, axis=1)
        rows = np.arange(open_lo.shape[0])
        half = (open_lo[rows, axis] + open_hi[rows, axis]) / 2
        left_hi, right_lo = open_hi.copy(), open_lo.copy()
        left_hi[rows, axis] = half
        right_lo[rows, axis] = half
        active_lo = np.concatenate([active_lo, open_lo, right_lo])
        active_hi = np.concatenate([active_hi, left_hi, open_hi])
    return outcome(True, "")


class _NotCertified(Exception):
    """Carries a failed certificate out of `cached_json` (failures are not stored)."""

    def __init__(self, certificate: RateCertificate) -> None:
        super().__init__(certificate.reason)
        self.certificate = certificate


_STORED = (
    "certified",
    "upper",
    "lower_found",
    "spread_upper",
    "spread_lower_found",
    "cells",
    "evaluated",
    "seconds",
    "target",
    "spread_target",
    "tube_radius",
)


def cached_certificate(F: ca.Function, anc: AncillaryFeedback, **options: Any) -> RateCertificate:
    """`certify_rate(F, anc, **options)`, from the disk cache when a certificate was stored for it.

    The entry (the `certificate` section of `etmpc_gym.cache`, keyed by `CERTIFICATE_FORMAT`, the
    serialised RK4 map, the metric, the target dynamics, the regions and every option) keeps the numbers,
    not the cells (`cell_lo`/`cell_hi` are `None` on a load). Only certificates that closed are stored:
    a failure (a budget, a disproved target) is recomputed the next time.
    """
    from etmpc_gym.cache import cached_json, section
    from etmpc_gym.cache_keys import canonical, content_key

    key = {
        "F": F.serialize().encode(),
        "P": anc.P,
        "A_star": anc.A_star,
        "x_lo": anc.x_lo,
        "x_hi": anc.x_hi,
        "u_lo": anc.u_lo,
        "u_hi": anc.u_hi,
        "rho": anc.rho,
        "input_spread": anc.input_spread,
        "tube_radius": anc.tube_radius,
        "options": dict(sorted(options.items())),
    }

    def compute() -> RateCertificate:
        result = certify_rate(F, anc, **options)
        if not result.certified:
            raise _NotCertified(result)
        return result

    def decode(stored: Any) -> RateCertificate:
        values = {name: stored[name] for name in _STORED}
        for name in ("spread_upper", "spread_lower_found", "spread_target"):
            values[name] = np.array(values[name], dtype=float)
        return RateCertificate(**values)

    try:
        return cached_json(
            lambda: section("certificate") / f"{content_key(CERTIFICATE_FORMAT, key)}.json",
            "tube certificate",
            {"format": CERTIFICATE_FORMAT, "key": canonical(key)},
            "certificate",
            decode,
            compute,
            lambda cert: {name: canonical(getattr(cert, name)) for name in _STORED},
        )
    except _NotCertified as failed:
        return failed.certificate


#: Targets tried by `certified_ancillary`: the design's rate, then rates with `1 - rho` shrunk by these.
MARGIN_STEPS = (1.0, 0.75, 0.5, 0.3)


def certified_ancillary(
    F: ca.Function,
    anc: AncillaryFeedback,
    gamma: float | None = None,
    *,
    margin_steps: tuple[float, ...] = MARGIN_STEPS,
    spread_factor: float = 1.05,
    cache: bool = True,
    **options: Any,
) -> tuple[AncillaryFeedback, RateCertificate]:
    """The design with a proven rate and spread (`certificate="certified"`), or unchanged with the reason.

    Each target `rho_T = 1 - (1 - anc.rho) s`, `s` in `margin_steps`, is tried on the tube of its own
    radius `c_w / (1 - rho_T)` (`c_w = disturbance_gain gamma`), with the spreads `spread_factor` times
    the design's; the first that closes gives the design its proven bound `rho = upper <= rho_T` (valid on
    the tube of radius `c_w / (1 - upper)`, which lies inside the one proven) and the proven spreads.

    Args:
        F: The RK4 map.
        anc: The (falsified) design.
        gamma: The disturbance bound the tube is for; default the design's own,
            `tube_radius (1 - rho) / disturbance_gain` (its fixed point).
        margin_steps: Factors of the contraction margin tried, each in `(0, 1]`.
        spread_factor: Spread targets relative to the design's spreads (>= 1).
        cache: Use the disk cache (`cached_certificate`).
        **options: Budgets for `certify_rate` (`max_cells`, `max_seconds`, `batch`).

    Returns:
        The design (certified, or `anc` itself) and the last certificate tried.

    Raises:
        ValueError: On invalid arguments.
    """
    if gamma is None:
        gamma = anc.tube_radius * (1.0 - anc.rho) / anc.disturbance_gain
    if not (math.isfinite(gamma) and gamma >= 0):
        raise ValueError(f"gamma must be finite and >= 0, got {gamma!r}")
    if not margin_steps or not all(0 < s <= 1 for s in margin_steps):
        raise ValueError(f"margin_steps must be factors in (0, 1], got {margin_steps!r}")
    if not (math.isfinite(spread_factor) and spread_factor >= 1):
        raise ValueError(f"spread_factor must be finite and >= 1, got {spread_factor!r}")
    run = cached_certificate if cache else certify_rate
    result = None
    for step in margin_steps:
        rho_t = 1.0 - (1.0 - anc.rho) * step
        radius = anc.disturbance_gain * gamma / (1.0 - rho_t)
        result = run(
            F,
            anc,
            target=rho_t,
            spread_target=anc.input_spread * spread_factor,
            tube_radius=radius,
            **options,
        )
        if result.certified:
            _log.info(
                "tube rate certified: %.6g <= %.6g (found %.6g) over %d cells in %.1f s",
                result.upper,
                rho_t,
                result.lower_found,
                result.cells,
                result.seconds,
            )
            certified = dataclasses.replace(
                anc,
                rho=float(result.upper),
                rho_found=float(max(anc.rho_found, result.lower_found)),
                input_spread=np.maximum(result.spread_upper, anc.input_spread),
                tube_radius=float(radius),
                certificate="certified",
            )
            return certified, result
        _log.info("tube rate %.6g not certified: %s", rho_t, result.reason)
    return anc, result
