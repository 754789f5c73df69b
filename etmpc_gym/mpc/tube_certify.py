"""A certificate of the feedback tube's rate and input spread: branch and bound with interval arithmetic.

The rate the design uses (`AncillaryFeedback.rho`) must bound

    g(z, v, e) = ||P^1/2 J(z, v, e) P^-1/2||_2   over  z in X_R, v in U_R, e in the tube,

and the input spread `||K_i(z, v) P^-1/2||` over `X_R x U_R`. Here both are proven:

- **Interval evaluation.** `IntervalFunction` runs the instructions of a CasADi SX function on
  intervals (numpy arrays of lower and upper ends, one entry per cell): sums, products, quotients,
  squares, square roots, `sin`, `cos`, ... each with an enclosure of its exact range, so that the
  outputs enclose every value the function takes on the cell. Rounding is outward by a relative
  `1e-12` per operation (far above the round-off of the float64 operations, far below the margins).
- **The norm of an interval matrix.** With `J` in `[J_c - D, J_c + D]`,
  `||P^1/2 J P^-1/2|| <= ||P^1/2 J_c P^-1/2|| + || |P^1/2| D |P^-1/2| ||` (the second factor an
  entrywise bound of `P^1/2 (J - J_c) P^-1/2`, whose spectral norm is at most that of the entrywise
  absolute values).
- **Branch and bound.** The cells cover `X_R x U_R` (the tube's deviations enter as the box that
  contains the ellipsoid `||e||_P <= r`, never split). A cell whose bound is at most the target is
  closed; a cell whose centre already exceeds it disproves the target; any other is halved along its
  widest side (in units of the region's width). The certificate holds when every cell closes; the
  closed cells cover the region by construction (a split replaces a cell by its two halves).

Plain intervals lose every cancellation of the closed loop `A + B K` against the target, so this proves
linear maps only. `certify_design` uses the second-order Taylor models of `etmpc_gym.mpc.certify_rate`
instead, which keep the first- and second-order correlations.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback
from etmpc_gym.mpc.certify_taylor import sx_program
from etmpc_gym.mpc.tube_geometry import bisect_cells, sqrtm_pair

__all__ = ["CERTIFY_SECONDS", "Certificate", "IntervalFunction", "certify_design", "certify_rates"]

_log = logging.getLogger(__name__)
# Outward rounding of every interval operation (relative, plus an absolute floor).
_ROUND = 1e-12
_TINY = 1e-300


def _widen(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pad_lo = np.abs(lo) * _ROUND + _TINY
    pad_hi = np.abs(hi) * _ROUND + _TINY
    return lo - pad_lo, hi + pad_hi


def _mul(al, ah, bl, bh):
    p = (al * bl, al * bh, ah * bl, ah * bh)
    with np.errstate(invalid="ignore"):
        lo = np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3]))
        hi = np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3]))
    bad = np.isnan(lo) | np.isnan(hi)
    return np.where(bad, -np.inf, lo), np.where(bad, np.inf, hi)


def _inv(al, ah):
    zero = (al <= 0) & (ah >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = 1.0 / ah, 1.0 / al
    return np.where(zero, -np.inf, lo), np.where(zero, np.inf, hi)


def _sq(al, ah):
    a2, b2 = al * al, ah * ah
    lo = np.where((al <= 0) & (ah >= 0), 0.0, np.minimum(a2, b2))
    return lo, np.maximum(a2, b2)


def _sin(al, ah, shift=0.0):
    """Range of `sin(x + shift)` over `[al, ah]`."""
    a, b = al + shift, ah + shift
    two_pi = 2 * math.pi
    with np.errstate(invalid="ignore"):
        lo = np.minimum(np.sin(a), np.sin(b))
        hi = np.maximum(np.sin(a), np.sin(b))
        has_max = np.ceil((a - math.pi / 2) / two_pi) <= np.floor((b - math.pi / 2) / two_pi)
        has_min = np.ceil((a + math.pi / 2) / two_pi) <= np.floor((b + math.pi / 2) / two_pi)
    wide = ~np.isfinite(a) | ~np.isfinite(b) | (b - a >= two_pi)
    hi = np.where(has_max | wide, 1.0, hi)
    lo = np.where(has_min | wide, -1.0, lo)
    return lo, hi


class IntervalFunction:
    """An SX function evaluated on intervals (module docstring).

    Args:
        fun: A CasADi `SXFunction` with dense vector inputs and outputs.

    Raises:
        ValueError: `fun` is not an SX function or holds an operation without an interval rule.
    """

    _UNARY_MONOTONE: ClassVar[dict] = {ca.OP_SQRT: np.sqrt, ca.OP_EXP: np.exp, ca.OP_LOG: np.log}

    def __init__(self, fun: ca.Function) -> None:
        if not fun.is_a("SXFunction"):
            raise ValueError("IntervalFunction needs an SX function")
        self.fun = fun
        self.n_registers = fun.sz_w()
        known = {
            ca.OP_INPUT,
            ca.OP_OUTPUT,
            ca.OP_CONST,
            ca.OP_ASSIGN,
            ca.OP_ADD,
            ca.OP_SUB,
            ca.OP_MUL,
            ca.OP_DIV,
            ca.OP_NEG,
            ca.OP_TWICE,
            ca.OP_SQ,
            ca.OP_INV,
            ca.OP_SIN,
            ca.OP_COS,
            ca.OP_FABS,
            ca.OP_FMIN,
            ca.OP_FMAX,
            *self._UNARY_MONOTONE,
        }
        self.program = sx_program(fun, known, "interval")
        self.output_sizes = [fun.nnz_out(i) for i in range(fun.n_out())]

    def __call__(
        self, lows: list[np.ndarray], highs: list[np.ndarray]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Enclosures of the outputs for the input intervals, each input `(n_in, cells)`.

        Returns:
            Per output, `(lower, upper)` of shape `(n_out, cells)`.
        """
        cells = lows[0].shape[1]
        lo: list = [None] * self.n_registers
        hi: list = [None] * self.n_registers
        out = [(np.empty((n, cells)), np.empty((n, cells))) for n in self.output_sizes]
        for op, inputs, outputs, constant in self.program:
            if op == ca.OP_INPUT:
                i, nz = inputs
                lo[outputs[0]], hi[outputs[0]] = lows[i][nz], highs[i][nz]
                continue
            if op == ca.OP_OUTPUT:
                o, nz = outputs
                out[o][0][nz], out[o][1][nz] = lo[inputs[0]], hi[inputs[0]]
                continue
            r = outputs[0]
            if op == ca.OP_CONST:
                lo[r] = hi[r] = np.full(cells, constant)
                continue
            al, ah = lo[inputs[0]], hi[inputs[0]]
            if op == ca.OP_ASSIGN:
                lo[r], hi[r] = al, ah
                continue
            if op in (ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_FMIN, ca.OP_FMAX):
                same = inputs[0] == inputs[1]
                bl, bh = lo[inputs[1]], hi[inputs[1]]
                if op == ca.OP_ADD:
                    nl, nh = al + bl, ah + bh
                elif op == ca.OP_SUB:
                    nl, nh = (np.zeros(cells), np.zeros(cells)) if same else (al - bh, ah - bl)
                elif op == ca.OP_MUL:
                    nl, nh = _sq(al, ah) if same else _mul(al, ah, bl, bh)
                elif op == ca.OP_DIV:
                    nl, nh = (np.ones(cells), np.ones(cells)) if same else _mul(al, ah, *_inv(bl, bh))
                elif op == ca.OP_FMIN:
                    nl, nh = np.minimum(al, bl), np.minimum(ah, bh)
                else:
                    nl, nh = np.maximum(al, bl), np.maximum(ah, bh)
            elif op == ca.OP_NEG:
                nl, nh = -ah, -al
            elif op == ca.OP_TWICE:
                nl, nh = 2 * al, 2 * ah
            elif op == ca.OP_SQ:
                nl, nh = _sq(al, ah)
            elif op == ca.OP_INV:
                nl, nh = _inv(al, ah)
            elif op == ca.OP_SIN:
                nl, nh = _sin(al, ah)
            elif op == ca.OP_COS:
                nl, nh = _sin(al, ah, math.pi / 2)
            elif op == ca.OP_FABS:
                nl = np.where((al <= 0) & (ah >= 0), 0.0, np.minimum(np.abs(al), np.abs(ah)))
                nh = np.maximum(np.abs(al), np.abs(ah))
            else:  # monotone increasing
                f = self._UNARY_MONOTONE[op]
                with np.errstate(invalid="ignore", divide="ignore"):
                    nl, nh = f(al), f(ah)
                nl, nh = np.where(np.isnan(nl), -np.inf, nl), np.where(np.isnan(nh), np.inf, nh)
            if op not in (ca.OP_NEG, ca.OP_TWICE):
                nl, nh = _widen(nl, nh)
            lo[r], hi[r] = nl, nh
        return out


@dataclass(frozen=True)
class Certificate:
    """The outcome of `certify_rates`.

    Attributes:
        certified: Every cell closed below the targets.
        rho_bound: The largest proven bound of the rate over the closed cells (`inf` if not certified).
        spread_bound: The largest proven bound of each joint's input spread (`inf` if not certified).
        cells: Closed cells (their union is the region).
        evaluated: Cells evaluated.
        reason: Why it failed (`""` when certified).
        seconds: Time taken.
    """

    certified: bool
    rho_bound: float
    spread_bound: np.ndarray
    cells: int
    evaluated: int
    reason: str
    seconds: float
    lower: np.ndarray | None = None  # the closed cells' corners in unit coordinates `(cells, d)`
    upper: np.ndarray | None = None


def _norm_bounds(
    Jl: np.ndarray, Jh: np.ndarray, P_half: np.ndarray, P_inv_half: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Upper bounds of `||P^1/2 J P^-1/2||_2` over interval matrices stored column-major `(r*c, cells)`."""
    rows, cols = shape
    cells = Jl.shape[1]
    Jc = ((Jl + Jh) / 2).reshape(cols, rows, cells).transpose(2, 1, 0)
    D = ((Jh - Jl) / 2).reshape(cols, rows, cells).transpose(2, 1, 0)
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.all(np.isfinite(Jc), axis=(1, 2)) & np.all(np.isfinite(D), axis=(1, 2))
        Jc, D = np.where(finite[:, None, None], Jc, 0.0), np.where(finite[:, None, None], D, 0.0)
        centre = np.linalg.norm(P_half @ Jc @ P_inv_half, 2, axis=(1, 2))
        spread = np.linalg.norm(np.abs(P_half) @ D @ np.abs(P_inv_half), 2, axis=(1, 2))
    bound = (centre + spread) * (1 + 1e-12)
    return np.where(finite, bound, np.inf)


def certify_rates(
    F: ca.Function,
    anc: AncillaryFeedback,
    *,
    rho_target: float | None = None,
    spread_target: np.ndarray | None = None,
    max_cells: int = 400_000,
    max_seconds: float = 120.0,
    batch: int = 4096,
) -> Certificate:
    """Prove `sup g <= rho_target` and `sup ||K_i P^-1/2|| <= spread_target_i` over the design region.

    Args:
        F: The RK4 map the design is for.
        anc: The design (its metric, target, regions and tube radius).
        rho_target: The rate to prove (default `anc.rho`).
        spread_target: The spreads to prove (default `anc.input_spread` raised by 2 %: the sampled
            and falsified maxima are lower bounds; the proven bounds replace them).
        max_cells: Budget of cells evaluated.
        max_seconds: Budget of time.
        batch: Cells evaluated at once.

    Returns:
        The `Certificate`.
    """
    start = time.perf_counter()
    nx, nu = F.size1_in(0), F.size1_in(1)
    rho_target = anc.rho if rho_target is None else float(rho_target)
    spread_target = anc.input_spread * 1.02 if spread_target is None else np.asarray(spread_target, float)
    P_half, P_inv_half = sqrtm_pair(anc.P)
    z, v, e = ca.SX.sym("z", nx), ca.SX.sym("v", nu), ca.SX.sym("e", nx)
    x_next = F(z, v)
    A, B = ca.jacobian(x_next, z), ca.jacobian(x_next, v)
    BtP = ca.mtimes(B.T, ca.DM(anc.P))
    K = -ca.solve(ca.mtimes(BtP, B), ca.mtimes(BtP, A - ca.DM(anc.A_star)))
    J = ca.jacobian(F(z + e, v + ca.mtimes(K, e)), e)
    fun = ca.Function("tube_certificate", [z, v, e], [ca.vec(J), ca.vec(K)])
    interval = IntervalFunction(fun)
    lo_box = np.r_[anc.x_lo, anc.u_lo]
    width = np.r_[anc.x_hi - anc.x_lo, anc.u_hi - anc.u_lo]
    d = width.size
    e_half = anc.tube_radius * np.sqrt(np.diag(np.linalg.inv(anc.P)))
    # Point evaluations at the cells' centres (a centre above a target disproves it).
    point = fun.map(batch, "thread", 2)
    active_lo, active_hi = np.zeros((1, d)), np.ones((1, d))
    closed_lo, closed_hi = [], []
    rho_bound, spread_bound = 0.0, np.zeros(nu)
    evaluated = 0
    while active_lo.shape[0]:
        if evaluated >= max_cells or time.perf_counter() - start > max_seconds:
            return Certificate(
                False,
                math.inf,
                np.full(nu, math.inf),
                0,
                evaluated,
                f"budget exhausted with {active_lo.shape[0]} open cells",
                time.perf_counter() - start,
            )
        cl, ch = active_lo[:batch], active_hi[:batch]
        active_lo, active_hi = active_lo[batch:], active_hi[batch:]
        n = cl.shape[0]
        evaluated += n
        xl, xh = lo_box + cl * width, lo_box + ch * width
        lows = [xl[:, :nx].T, xl[:, nx:].T, np.tile(-e_half, (n, 1)).T]
        highs = [xh[:, :nx].T, xh[:, nx:].T, np.tile(e_half, (n, 1)).T]
        (Jl, Jh), (Kl, Kh) = interval(lows, highs)
        g_up = _norm_bounds(Jl, Jh, P_half, P_inv_half, (nx, nx))
        Kc = ((Kl + Kh) / 2).reshape(nx, nu, n).transpose(2, 1, 0)
        KD = ((Kh - Kl) / 2).reshape(nx, nu, n).transpose(2, 1, 0)
        with np.errstate(invalid="ignore", over="ignore"):
            s_up = np.linalg.norm(np.abs(Kc @ P_inv_half) + KD @ np.abs(P_inv_half), axis=2) * (1 + 1e-12)
        s_up = np.where(np.isfinite(s_up), s_up, np.inf)
        done = (g_up <= rho_target) & np.all(s_up <= spread_target, axis=1)
        if np.any(done):
            closed_lo.append(cl[done])
            closed_hi.append(ch[done])
            rho_bound = max(rho_bound, float(np.max(g_up[done])))
            spread_bound = np.maximum(spread_bound, np.max(s_up[done], axis=0))
        open_lo, open_hi = cl[~done], ch[~done]
        if open_lo.shape[0] == 0:
            continue
        # A centre above a target disproves it.
        mid = lo_box + (open_lo + open_hi) / 2 * width
        m = mid.shape[0]
        padded = np.zeros((batch, d))
        padded[:m] = mid
        Jp, Kp = point(padded[:, :nx].T, padded[:, nx:].T, np.zeros((nx, batch)))
        Jp = np.array(Jp)[:, :m].reshape(nx, nx, m).transpose(2, 1, 0)
        Kp = np.array(Kp)[:, :m].reshape(nx, nu, m).transpose(2, 1, 0)
        g_mid = np.linalg.norm(P_half @ Jp @ P_inv_half, 2, axis=(1, 2))
        s_mid = np.linalg.norm(Kp @ P_inv_half, axis=2)
        if np.any(g_mid > rho_target) or np.any(s_mid > spread_target):
            return Certificate(
                False,
                math.inf,
                np.full(nu, math.inf),
                0,
                evaluated,
                f"a cell centre exceeds the target (rate {g_mid.max():.6g} vs {rho_target:.6g})",
                time.perf_counter() - start,
            )
        # Halve each open cell along its widest side.
        halves_lo, halves_hi = bisect_cells(open_lo, open_hi)
        active_lo = np.concatenate([active_lo, halves_lo])
        active_hi = np.concatenate([active_hi, halves_hi])
    lower, upper = np.concatenate(closed_lo), np.concatenate(closed_hi)
    return Certificate(
        True,
        rho_bound,
        spread_bound,
        lower.shape[0],
        evaluated,
        "",
        time.perf_counter() - start,
        lower,
        upper,
    )


def certify_design(F: ca.Function, anc: AncillaryFeedback, **options) -> AncillaryFeedback:
    """`anc` with a proven rate and spread (`certificate="certified"`) where it closes, else `anc`.

    Uses the second-order Taylor-model branch and bound (`etmpc_gym.mpc.certify_rate.certified_ancillary`,
    cached on disk): the design's rate is proven on the tube of its own radius, or a slightly larger
    rate on the tube of that rate's radius. `options` go to `certified_ancillary` (`gamma`, `cache`,
    budgets); the time budget defaults to `CERTIFY_SECONDS` per target rate.
    """
    from etmpc_gym.mpc.certify_rate import certified_ancillary

    options.setdefault("max_seconds", CERTIFY_SECONDS)
    certified, result = certified_ancillary(F, anc, **options)
    if certified is anc:
        _log.info(
            "tube rate not certified: %s (%d cells, %.1f s)", result.reason, result.evaluated, result.seconds
        )
    return certified


#: Time budget (s) of `certify_design` per target rate (four targets at most).
CERTIFY_SECONDS = 60.0
