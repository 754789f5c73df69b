"""Third-order Taylor models of CasADi SX functions: the cubic terms of the split coordinates kept.

`TaylorFunction3` is `etmpc_gym.mpc.certify_taylor.TaylorFunction` one order higher. A quantity is

    x = c + a' eps + eps' Q eps + C[eps_s, eps_s, eps_s] + delta,   |delta| <= r,

with `eps in [-1, 1]^m` (one symbol per input coordinate), the quadratic part over all `m` symbols and
the cubic part `C` (an `s x s x s` tensor) over the first `s` of them only (the cell's split coordinates;
the cubic terms with a symbol beyond `s`, the tube's deviations, are bounded into the remainder).

Why: the second-order models of the 2-link arm's closed loop lose almost all of their accuracy to
intermediate quantities that are *cubic* at a cell's centre, such as the Coriolis torques
`sin(q2) v1 (v1 + v2)` about `q2 = 0`, `v = 0`: their whole value goes to the remainder, which the
later products and the Jacobian's chain rule then amplify. Keeping the cubic terms makes them exact and
leaves truncations of fourth order.

With `|a|` the sum of absolute coefficients, `S(Q)`, `S(C)` those of `Q` and `C`, `D = |a| + S(Q) +
S(C)` the polynomial's deviation bound, a product keeps every term of degree at most three (the cubic
ones on split symbols only) and bounds the rest:

    |delta| <= [|a_x| S(Q_y) + |a_y| S(Q_x) over the index triples with a tube symbol]
               + |a_x| S(C_y) + |a_y| S(C_x) + (S(Q_x) + S(C_x)) (S(Q_y) + S(C_y))      (degree >= 4)
               + r_x (|c_y| + D_y) + r_y (|c_x| + D_x) + r_x r_y.

A smooth unary `f` is expanded at the centre to third order with the Lagrange remainder
`f''''(xi) d^4 / 24`, `|f''''|` bounded over the argument's whole range. The rounding slack is the same as
the second-order models' (`etmpc_gym.mpc.certify_taylor.ROUNDING`, relative to every operation's terms).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from etmpc_gym.mpc.certify_taylor import ROUNDING, TaylorFunction, _abs_cos_max, _positive_min, sx_program

__all__ = ["TaylorForms3", "TaylorFunction3", "form3_bounds"]

_TINY = 1e-300

#: A batch of forms: centres `(n,)`, linear `(n, m)`, quadratic `(n, m, m)`, cubic `(n, s, s, s)`,
#: remainders `(n,)`.
TaylorForms3 = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _abs1(a: np.ndarray) -> np.ndarray:
    return np.abs(a).sum(axis=1)


def _absQ(Q: np.ndarray) -> np.ndarray:
    return np.abs(Q).sum(axis=(1, 2))


def _absC(C: np.ndarray) -> np.ndarray:
    return np.abs(C).sum(axis=(1, 2, 3))


def _sym3(T: np.ndarray) -> np.ndarray:
    """The symmetrisation of `T` `(n, s, s, s)` when `T` is symmetric in its last two indices."""
    return (T + T.transpose(0, 2, 3, 1) + T.transpose(0, 3, 1, 2)) / 3


def _sums(a: np.ndarray, Q: np.ndarray, C: np.ndarray, s: int) -> tuple[np.ndarray, ...]:
    """`|a|`, `|a_s|` (split symbols), `S(Q)`, `S(Q_ss)`, `S(C)` of a batch."""
    with np.errstate(invalid="ignore", over="ignore"):
        return _abs1(a), _abs1(a[:, :s]), _absQ(Q), _absQ(Q[:, :s, :s]), _absC(C)


def _rounded(c, a, Q, C, r, s: int):
    """The form with its rounding slack and its sums (`_sums`, kept as a sixth element)."""
    sums = _sums(a, Q, C, s)
    with np.errstate(invalid="ignore", over="ignore"):
        r = r + ROUNDING * (np.abs(c) + sums[0] + sums[2] + sums[4] + r) + _TINY
        bad = ~np.isfinite(c) | ~np.isfinite(r) | ~np.isfinite(sums[0] + sums[2] + sums[4])
    if np.any(bad):
        r = np.where(bad, np.inf, r)
        c = np.where(bad, 0.0, c)
        a = np.where(bad[:, None], 0.0, a)
        Q = np.where(bad[:, None, None], 0.0, Q)
        C = np.where(bad[:, None, None, None], 0.0, C)
        sums = _sums(a, Q, C, s)
    return c, a, Q, C, r, sums


def _scale(x, k: np.ndarray, rk: np.ndarray, s: int):
    """`x` times a form without polynomial part, `k +- rk` (a constant of the program)."""
    c, a, Q, C, r, (a1, _, q, _, kk) = x
    with np.errstate(invalid="ignore", over="ignore"):
        size = np.abs(c) + a1 + q + kk
        rr = np.abs(k) * r + rk * (size + r) + ROUNDING * np.abs(k) * size
        return _rounded(k * c, k[:, None] * a, k[:, None, None] * Q, k[:, None, None, None] * C, rr, s)


def _mul(x: TaylorForms3, y: TaylorForms3, s: int) -> TaylorForms3:
    cx, ax, Qx, Cx, rx, (ax1, axs, qx, qxs, kx) = x
    cy, ay, Qy, Cy, ry, (ay1, ays, qy, qys, ky) = y
    with np.errstate(invalid="ignore", over="ignore"):
        acx, acy = np.abs(cx), np.abs(cy)
        Dx, Dy = ax1 + qx + kx, ay1 + qy + ky
        # Cubic terms a_i Q_jk with a tube symbol among i, j, k (bounded, not kept).
        tube3 = (ax1 - axs) * qy + axs * (qy - qys) + (ay1 - ays) * qx + ays * (qx - qxs)
        # Every term of degree four and more.
        quartic = ax1 * ky + ay1 * kx + (qx + kx) * (qy + ky)
        r = tube3 + quartic + rx * (acy + Dy) + ry * (acx + Dx) + rx * ry
        r = r + ROUNDING * (acx + Dx) * (acy + Dy)  # the coefficients' round-off (their terms' sums)
        a = cx[:, None] * ay + cy[:, None] * ax
        o = ax[:, :, None] * ay[:, None, :]
        Q = cx[:, None, None] * Qy + cy[:, None, None] * Qx + (o + o.transpose(0, 2, 1)) / 2
        T = ax[:, :s, None, None] * Qy[:, None, :s, :s] + ay[:, :s, None, None] * Qx[:, None, :s, :s]
        C = cx[:, None, None, None] * Cy + cy[:, None, None, None] * Cx + _sym3(T)
        return _rounded(cx * cy, a, Q, C, r, s)


def _unary(x: TaylorForms3, s: int, d0, d1, d2, d3, d4_bound) -> TaylorForms3:
    """Third-order expansion at the centre with a Lagrange remainder (module docstring).

    `d4_bound(lo, hi)` bounds `|f''''|` on `[lo, hi]` (`inf` where `f` is not smooth there).
    """
    c, a, Q, C, r, (a1, a_s, q, qs, k) = x
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        D = a1 + q + k
        total = D + r
        f0, f1, f2, f3 = d0(c), d1(c), d2(c), d3(c)
        rest = q + k + r  # |d - a' eps|
        # d^2 minus (a' eps)^2 and 2 (a' eps) (eps' Q eps) on split symbols: (A1 + A2 + A3 + delta)^2's rest.
        e2 = q * q + 2 * a1 * (k + r) + 2 * q * (k + r) + (k + r) ** 2
        e2 = e2 + 2 * ((a1 - a_s) * q + a_s * (q - qs))  # the cubic terms with a tube symbol
        # d^3 minus (a_s' eps_s)^3: |(x + y)^3 - x^3| <= (|x| + |y|)^3 - |x|^3, and the tube symbols' part.
        e3 = rest * (total * total + total * a1 + a1 * a1) + (a1 - a_s) * (a1 * a1 + a1 * a_s + a_s * a_s)
        rr = np.abs(f1) * r + 0.5 * np.abs(f2) * e2 + np.abs(f3) * e3 / 6
        rr = rr + d4_bound(c - total, c + total) * total**4 / 24
        rr = rr + ROUNDING * (np.abs(f0) + np.abs(f1) * D + 0.5 * np.abs(f2) * D * D + np.abs(f3) * D**3 / 6)
        aa = a[:, :, None] * a[:, None, :]
        Qz = f1[:, None, None] * Q + 0.5 * f2[:, None, None] * aa
        As = a[:, :s]
        T = As[:, :, None, None] * Q[:, None, :s, :s]
        cube = As[:, :, None, None] * As[:, None, :, None] * As[:, None, None, :]
        Cz = f1[:, None, None, None] * C + f2[:, None, None, None] * _sym3(T)
        Cz = Cz + (f3 / 6)[:, None, None, None] * cube
        return _rounded(f0, f1[:, None] * a, Qz, Cz, rr, s)


def _range(x) -> tuple[np.ndarray, np.ndarray]:
    c, r, (a1, _, q, _, k) = x[0], x[4], x[5]
    total = a1 + q + k + r
    return c - total, c + total


def _interval(lo: np.ndarray, hi: np.ndarray, like):
    zero = np.zeros_like(lo)
    return (
        (lo + hi) / 2,
        np.zeros_like(like[1]),
        np.zeros_like(like[2]),
        np.zeros_like(like[3]),
        (hi - lo) / 2,
        (zero, zero, zero, zero, zero),
    )


def _select(keep: np.ndarray, x: TaylorForms3, y: TaylorForms3) -> TaylorForms3:
    shape = lambda v: keep.reshape((-1,) + (1,) * (v.ndim - 1))  # noqa: E731
    out = [np.where(shape(vx), vx, vy) for vx, vy in zip(x[:5], y[:5], strict=True)]
    sums = tuple(np.where(keep, sx, sy) for sx, sy in zip(x[5], y[5], strict=True))
    return out[0], out[1], out[2], out[3], out[4], sums


def _fabs(x: TaylorForms3) -> TaylorForms3:
    lo, hi = _range(x)
    sign = np.where(lo >= 0, 1.0, np.where(hi <= 0, -1.0, 0.0))
    hull = _interval(np.zeros_like(lo), np.maximum(np.abs(lo), np.abs(hi)), x)
    c, a, Q, C, r, sums = x
    signed = (sign * c, sign[:, None] * a, sign[:, None, None] * Q, sign[:, None, None, None] * C, r, sums)
    return _select(sign != 0, signed, hull)


def _extreme(x: TaylorForms3, y: TaylorForms3, take_max: bool) -> TaylorForms3:
    (x_lo, x_hi), (y_lo, y_hi) = _range(x), _range(y)
    pick_x = (x_lo >= y_hi) if take_max else (x_hi <= y_lo)
    pick_y = (y_lo >= x_hi) if take_max else (y_hi <= x_lo)
    f = np.maximum if take_max else np.minimum
    hull = _interval(f(x_lo, y_lo), f(x_hi, y_hi), x)
    return _select(pick_x, x, _select(pick_y, y, hull))


def _guard(bad: np.ndarray, out):
    c, a, Q, C, r, sums = out
    return (
        np.where(bad, 0.0, c),
        np.where(bad[:, None], 0.0, a),
        np.where(bad[:, None, None], 0.0, Q),
        np.where(bad[:, None, None, None], 0.0, C),
        np.where(bad, np.inf, r),
        tuple(np.where(bad, 0.0, v) for v in sums),
    )


def _d4_inv(lo, hi):
    near = np.where((lo > 0) | (hi < 0), np.minimum(np.abs(lo), np.abs(hi)), np.nan)
    return np.nan_to_num(24.0 / near**5, nan=np.inf)


def _inv(x: TaylorForms3, s: int) -> TaylorForms3:
    lo, hi = _range(x)
    bad = (lo <= 0) & (hi >= 0)
    c = np.where(bad, 1.0, x[0])
    out = _unary(
        (c, *x[1:]),
        s,
        lambda t: 1.0 / t,
        lambda t: -1.0 / t**2,
        lambda t: 2.0 / t**3,
        lambda t: -6.0 / t**4,
        _d4_inv,
    )
    return _guard(bad, out)


def _positive(x: TaylorForms3, s: int, derivatives) -> TaylorForms3:
    lo, _ = _range(x)
    bad = lo <= 0
    c = np.where(bad, 1.0, x[0])
    return _guard(bad, _unary((c, *x[1:]), s, *derivatives))


def _flat_operands(program, n_registers: int) -> list[int | None]:
    """Per instruction: which operand of a product is a literal constant (0 or 1; `None`: neither).

    A register holds a constant from its `OP_CONST` until the next instruction that writes it. Such a
    product is a scaling (`_scale`): exact, with no truncation.
    """
    literal = [False] * n_registers
    flat: list[int | None] = []
    for op, inputs, outputs, _ in program:
        tag = None
        if op == ca.OP_MUL and inputs[0] != inputs[1]:
            if literal[inputs[1]]:
                tag = 1
            elif literal[inputs[0]]:
                tag = 0
        flat.append(tag)
        if op != ca.OP_OUTPUT:
            for o in outputs[:1]:
                literal[o] = op == ca.OP_CONST
    return flat


class TaylorFunction3:
    """An SX function evaluated on third-order Taylor models (module docstring).

    Args:
        fun: A CasADi `SXFunction` with dense vector inputs and outputs.
        cubic: How many of the first symbols (input coordinates, in the order of the inputs) carry
            cubic terms (the rest enter the cubic and higher terms through the remainder).

    Raises:
        ValueError: `fun` is not an SX function, holds an operation without a rule, or `cubic` is not
            in `[0, number of symbols]`.
    """

    _SMOOTH: ClassVar[dict] = {
        ca.OP_SIN: (
            np.sin,
            np.cos,
            lambda t: -np.sin(t),
            lambda t: -np.cos(t),
            lambda lo, hi: _abs_cos_max(lo, hi, -math.pi / 2),
        ),
        ca.OP_COS: (
            np.cos,
            lambda t: -np.sin(t),
            lambda t: -np.cos(t),
            np.sin,
            _abs_cos_max,
        ),
        ca.OP_EXP: (np.exp, np.exp, np.exp, np.exp, lambda lo, hi: np.exp(hi)),
    }
    _POSITIVE: ClassVar[dict] = {
        ca.OP_SQRT: (
            np.sqrt,
            lambda t: 0.5 / np.sqrt(t),
            lambda t: -0.25 / t**1.5,
            lambda t: 0.375 / t**2.5,
            lambda lo, hi: np.nan_to_num(0.9375 / _positive_min(lo) ** 3.5, nan=np.inf),
        ),
        ca.OP_LOG: (
            np.log,
            lambda t: 1.0 / t,
            lambda t: -1.0 / t**2,
            lambda t: 2.0 / t**3,
            lambda lo, hi: np.nan_to_num(6.0 / _positive_min(lo) ** 4, nan=np.inf),
        ),
    }
    #: The operations handled without a Taylor expansion: the second-order models' own.
    _OTHER: ClassVar[set] = TaylorFunction._OTHER

    def __init__(self, fun: ca.Function, cubic: int | None = None) -> None:
        if not isinstance(fun, ca.Function) or not fun.is_a("SXFunction"):
            raise ValueError("TaylorFunction3 needs a CasADi SX function")
        known = self._OTHER | set(self._SMOOTH) | set(self._POSITIVE)
        self.fun = fun
        self.n_registers = fun.sz_w()
        self.program = sx_program(fun, known, "Taylor-model")
        self.input_sizes = [fun.nnz_in(i) for i in range(fun.n_in())]
        self.output_sizes = [fun.nnz_out(i) for i in range(fun.n_out())]
        self.n_symbols = sum(self.input_sizes)
        cubic = self.n_symbols if cubic is None else cubic
        if isinstance(cubic, bool) or not isinstance(cubic, int) or not 0 <= cubic <= self.n_symbols:
            raise ValueError(f"cubic must be an integer in [0, {self.n_symbols}], got {cubic!r}")
        self.cubic = cubic
        self._flat = _flat_operands(self.program, self.n_registers)

    def __call__(self, centres: list[np.ndarray], halves: list[np.ndarray]) -> list[TaylorForms3]:
        """The outputs' forms on the cells `centre +- half` (each input `(cells, n_in)`).

        Returns:
            Per output `(c, a, Q, C, r)`: `(cells, n)`, `(cells, n, m)`, `(cells, n, m, m)`,
            `(cells, n, s, s, s)`, `(cells, n)`.
        """
        cells = centres[0].shape[0]
        m, s = self.n_symbols, self.cubic
        offsets = np.cumsum([0, *self.input_sizes])
        reg: list[Any] = [None] * self.n_registers
        zero_a, zero_Q = np.zeros((cells, m)), np.zeros((cells, m, m))
        zero_C, zero = np.zeros((cells, s, s, s)), np.zeros(cells)
        no_sums = (zero, zero, zero, zero, zero)
        outs = [
            (
                np.empty((cells, n)),
                np.empty((cells, n, m)),
                np.empty((cells, n, m, m)),
                np.empty((cells, n, s, s, s)),
                np.empty((cells, n)),
            )
            for n in self.output_sizes
        ]
        for (op, inputs, outputs, constant), flat in zip(self.program, self._flat, strict=True):
            if op == ca.OP_INPUT:
                i, nz = inputs
                a = np.zeros((cells, m))
                a[:, offsets[i] + nz] = halves[i][:, nz]
                c = np.asarray(centres[i][:, nz], float)
                reg[outputs[0]] = (c, a, zero_Q, zero_C, zero, _sums(a, zero_Q, zero_C, s))
                continue
            if op == ca.OP_OUTPUT:
                o, nz = outputs
                for part, value in zip(outs[o], reg[inputs[0]][:5], strict=True):
                    part[:, nz] = value
                continue
            if op == ca.OP_CONST:
                reg[outputs[0]] = (np.full(cells, constant), zero_a, zero_Q, zero_C, zero, no_sums)
                continue
            x = reg[inputs[0]]
            if op == ca.OP_ASSIGN:
                out = x
            elif op == ca.OP_NEG:
                out = (-x[0], -x[1], -x[2], -x[3], x[4], x[5])
            elif op == ca.OP_TWICE:
                out = (2 * x[0], 2 * x[1], 2 * x[2], 2 * x[3], 2 * x[4], tuple(2 * v for v in x[5]))
            elif op in (ca.OP_ADD, ca.OP_SUB):
                y = reg[inputs[1]]
                if op == ca.OP_SUB and inputs[0] == inputs[1]:
                    out = (zero, zero_a, zero_Q, zero_C, zero, no_sums)
                elif op == ca.OP_ADD:
                    out = _rounded(x[0] + y[0], x[1] + y[1], x[2] + y[2], x[3] + y[3], x[4] + y[4], s)
                else:
                    out = _rounded(x[0] - y[0], x[1] - y[1], x[2] - y[2], x[3] - y[3], x[4] + y[4], s)
            elif op == ca.OP_MUL:
                y = x if inputs[0] == inputs[1] else reg[inputs[1]]
                if flat == 1:
                    out = _scale(x, y[0], y[4], s)
                elif flat == 0:
                    out = _scale(y, x[0], x[4], s)
                else:
                    out = _mul(x, y, s)
            elif op == ca.OP_DIV:
                if inputs[0] == inputs[1]:
                    out = (np.ones(cells), zero_a, zero_Q, zero_C, zero, no_sums)
                else:
                    out = _mul(x, _inv(reg[inputs[1]], s), s)
            elif op == ca.OP_SQ:
                out = _mul(x, x, s)
            elif op == ca.OP_INV:
                out = _inv(x, s)
            elif op == ca.OP_FABS:
                out = _fabs(x)
            elif op in (ca.OP_FMIN, ca.OP_FMAX):
                out = _extreme(x, reg[inputs[1]], op == ca.OP_FMAX)
            elif op in self._SMOOTH:
                out = _unary(x, s, *self._SMOOTH[op])
            else:
                out = _positive(x, s, self._POSITIVE[op])
            reg[outputs[0]] = out
        return outs


def form3_bounds(forms: TaylorForms3) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper ends of the range of each form (`(cells, n)` each), rigorous up to `ROUNDING`."""
    c, a, Q, C, r = forms
    diag = np.diagonal(Q, axis1=-2, axis2=-1)
    off = np.abs(Q).sum(axis=(-2, -1)) - np.abs(diag).sum(axis=-1)
    lin = np.abs(a).sum(axis=-1) + np.abs(C).sum(axis=(-3, -2, -1))
    lo = c - lin - off + np.minimum(diag, 0).sum(axis=-1) - r
    hi = c + lin + off + np.maximum(diag, 0).sum(axis=-1) + r
    pad = ROUNDING * (np.abs(lo) + np.abs(hi)) + _TINY
    return lo - pad, hi + pad
