"""Second-order Taylor models of CasADi SX functions: enclosures that keep the quadratic correlations.

`TaylorFunction` runs the instructions of a CasADi SX function on *quadratic forms with a remainder*, one
per cell of a batch. With one noise symbol `eps_k in [-1, 1]` per input coordinate (input coordinate `k`
of a cell with centre `m_k` and half-width `h_k` is `m_k + h_k eps_k`), a quantity is

    x = c + a' eps + eps' Q eps + delta,   |delta| <= r,

the polynomial part exact in the symbols shared by every quantity, the remainder an interval. Sums are
exact. A product keeps every term of degree at most two and bounds the rest: with `|a|` the sum of
absolute coefficients, `S(Q)` that of `Q` and `D = |a| + S(Q)` the polynomial's deviation bound,

    x y = c_x c_y + (c_x a_y + c_y a_x)' eps + eps' (c_x Q_y + c_y Q_x + sym(a_x a_y')) eps + delta,
    |delta| <= |a_x| S(Q_y) + |a_y| S(Q_x) + S(Q_x) S(Q_y) + r_x (|c_y| + D_y) + r_y (|c_x| + D_x) + r_x r_y.

A smooth unary `f` (`sin`, `cos`, `1/x`, `sqrt`, `exp`, `log`) is expanded at the centre by Taylor's
theorem with the Lagrange remainder, `f(c + d) = f(c) + f'(c) d + f''(c) d^2 / 2 + f'''(xi) d^3 / 6`:
`d^2` keeps `(a' eps)^2` and bounds the rest, and `|f'''|` is bounded on the argument's whole range
`[c - D - r, c + D + r]` (`1/x`, `sqrt`, `log` on a range that reaches their singularity give
`r = inf`). `fabs`, `fmin`, `fmax` keep the form where the sign (or the order) is decided on the range and
become the interval hull of the range otherwise.

Why second order: the closed-loop Jacobian `A + B K` of the tube is nearly constant over the region
because the gain cancels most of the variation of `A`, to first *and* second order; first-order affine
forms collapse the second-order variations of `A` and of `B K` into two independent remainders that no
longer cancel, so their enclosure of `P^1/2 (A + B K) P^-1/2` is wider than the whole variation of the
rate unless the cells are tiny. Here the excess over the true range is third order in the cell's size.

**Rounding.** Every operation adds `ROUNDING * (|c| + D + r)` to `r`: a relative `1e-13` of the
form's magnitude, far above the few roundings (each at most `2^-53` relative) of the float64 operations
that computed its coefficients, far below any margin. A product or a unary function adds the same fraction
of the terms its coefficients are sums of (which may cancel), and of `|f(c)|`, `|f'(c)|` and `|f''(c)|`
times what they multiply (numpy's `sin`, `cos`, `exp`, `log` and `sqrt` are within a few units in the last
place), so that the form encloses the exact value of the operation on the exact inputs.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import casadi as ca
import numpy as np

__all__ = ["ROUNDING", "TaylorForms", "TaylorFunction", "form_bounds", "sx_program"]

#: Relative slack added to every form's remainder per operation (module docstring).
ROUNDING = 1e-13
_TINY = 1e-300

#: A batch of forms: centres `(n,)`, linear coefficients `(n, m)`, quadratic `(n, m, m)`, remainders `(n,)`.
TaylorForms = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _abs1(a: np.ndarray) -> np.ndarray:
    return np.abs(a).sum(axis=1)


def _absQ(Q: np.ndarray) -> np.ndarray:
    return np.abs(Q).sum(axis=(1, 2))


def _rounded(c, a, Q, r) -> TaylorForms:
    with np.errstate(invalid="ignore", over="ignore"):
        r = r + ROUNDING * (np.abs(c) + _abs1(a) + _absQ(Q) + r) + _TINY
        bad = (
            ~np.isfinite(c) | ~np.isfinite(r) | ~np.isfinite(a).all(axis=1) | ~np.isfinite(Q).all(axis=(1, 2))
        )
    if np.any(bad):
        r = np.where(bad, np.inf, r)
        c = np.where(bad, 0.0, c)
        a = np.where(bad[:, None], 0.0, a)
        Q = np.where(bad[:, None, None], 0.0, Q)
    return c, a, Q, r


def _sym_outer(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    o = x[:, :, None] * y[:, None, :]
    return (o + o.transpose(0, 2, 1)) / 2


def _mul(x: TaylorForms, y: TaylorForms) -> TaylorForms:
    cx, ax, Qx, rx = x
    cy, ay, Qy, ry = y
    with np.errstate(invalid="ignore", over="ignore"):
        ax1, ay1, sx, sy = _abs1(ax), _abs1(ay), _absQ(Qx), _absQ(Qy)
        acx, acy = np.abs(cx), np.abs(cy)
        r = ax1 * sy + ay1 * sx + sx * sy + rx * (acy + ay1 + sy) + ry * (acx + ax1 + sx) + rx * ry
        # Round-off of the coefficients, relative to the terms they sum (which may cancel).
        r = r + ROUNDING * (acx * acy + acx * (ay1 + sy) + acy * (ax1 + sx) + ax1 * ay1)
        Q = cx[:, None, None] * Qy + cy[:, None, None] * Qx + _sym_outer(ax, ay)
        return _rounded(cx * cy, cx[:, None] * ay + cy[:, None] * ax, Q, r)


def _sq(x: TaylorForms) -> TaylorForms:
    c, a, Q, r = x
    with np.errstate(invalid="ignore", over="ignore"):
        a1, s = _abs1(a), _absQ(Q)
        rr = 2 * a1 * s + s * s + 2 * r * (np.abs(c) + a1 + s) + r * r
        rr = rr + ROUNDING * (c * c + 2 * np.abs(c) * (a1 + s) + a1 * a1)  # round-off of the terms
        Qz = 2 * c[:, None, None] * Q + a[:, :, None] * a[:, None, :]
        return _rounded(c * c, 2 * c[:, None] * a, Qz, rr)


def _unary(x: TaylorForms, d0, d1, d2, d3_bound) -> TaylorForms:
    """Second-order Taylor expansion at the centre with a Lagrange remainder (module docstring).

    `d3_bound(lo, hi)` bounds `|f'''|` on `[lo, hi]` (`inf` where `f` is not smooth there).
    """
    c, a, Q, r = x
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        a1, s = _abs1(a), _absQ(Q)
        D = a1 + s
        total = D + r
        f0, f1, f2 = d0(c), d1(c), d2(c)
        e2 = 2 * a1 * s + s * s + 2 * r * D + r * r  # d^2 minus its quadratic part (a' eps)^2
        rr = np.abs(f1) * r + 0.5 * np.abs(f2) * e2 + d3_bound(c - total, c + total) * total**3 / 6
        # Round-off of the terms, and libm's error in f(c), f'(c), f''(c) times what they multiply.
        rr = rr + ROUNDING * (np.abs(f0) + np.abs(f1) * (a1 + s) + 0.5 * np.abs(f2) * a1 * a1)
        Qz = f1[:, None, None] * Q + 0.5 * f2[:, None, None] * a[:, :, None] * a[:, None, :]
        return _rounded(f0, f1[:, None] * a, Qz, rr)


def _abs_cos_max(lo: np.ndarray, hi: np.ndarray, shift: float = 0.0) -> np.ndarray:
    """`max |cos(x + shift)|` over `[lo, hi]`."""
    a, b = lo + shift, hi + shift
    with np.errstate(invalid="ignore"):
        hits = np.ceil(a / math.pi) <= np.floor(b / math.pi)  # a multiple of pi inside
        value = np.maximum(np.abs(np.cos(a)), np.abs(np.cos(b)))
    wide = ~np.isfinite(a) | ~np.isfinite(b)
    return np.where(hits | wide, 1.0, np.minimum(value * (1 + 1e-15) + 1e-300, 1.0))


def _positive_min(lo: np.ndarray) -> np.ndarray:
    """`lo` where it is positive, else `nan` (a bound that reaches the singularity is `inf`)."""
    return np.where(lo > 0, lo, np.nan)


def _d3_inv(lo, hi):
    near = np.where((lo > 0) | (hi < 0), np.minimum(np.abs(lo), np.abs(hi)), np.nan)
    return np.nan_to_num(6.0 / near**4, nan=np.inf)


def _interval(lo: np.ndarray, hi: np.ndarray, like: TaylorForms) -> TaylorForms:
    return (lo + hi) / 2, np.zeros_like(like[1]), np.zeros_like(like[2]), (hi - lo) / 2


def _range(x: TaylorForms) -> tuple[np.ndarray, np.ndarray]:
    c, a, Q, r = x
    total = _abs1(a) + _absQ(Q) + r
    return c - total, c + total


def _fabs(x: TaylorForms) -> TaylorForms:
    lo, hi = _range(x)
    sign = np.where(lo >= 0, 1.0, np.where(hi <= 0, -1.0, 0.0))
    hull = _interval(np.zeros_like(lo), np.maximum(np.abs(lo), np.abs(hi)), x)
    keep = sign != 0
    c, a, Q, r = x
    return (
        np.where(keep, sign * c, hull[0]),
        np.where(keep[:, None], sign[:, None] * a, hull[1]),
        np.where(keep[:, None, None], sign[:, None, None] * Q, hull[2]),
        np.where(keep, r, hull[3]),
    )


def _extreme(x: TaylorForms, y: TaylorForms, take_max: bool) -> TaylorForms:
    (x_lo, x_hi), (y_lo, y_hi) = _range(x), _range(y)
    pick_x = (x_lo >= y_hi) if take_max else (x_hi <= y_lo)
    pick_y = (y_lo >= x_hi) if take_max else (y_hi <= x_lo)
    f = np.maximum if take_max else np.minimum
    hull = _interval(f(x_lo, y_lo), f(x_hi, y_hi), x)
    out = []
    for vx, vy, vh in zip(x, y, hull, strict=True):
        shape = (-1,) + (1,) * (vx.ndim - 1)
        px, py = pick_x.reshape(shape), pick_y.reshape(shape)
        out.append(np.where(px, vx, np.where(py, vy, vh)))
    return out[0], out[1], out[2], out[3]


def _guard(x: TaylorForms, bad: np.ndarray, out: TaylorForms) -> TaylorForms:
    """`out` with an infinite remainder where `bad` (the argument's range reaches a singularity)."""
    c, a, Q, r = out
    return (
        np.where(bad, 0.0, c),
        np.where(bad[:, None], 0.0, a),
        np.where(bad[:, None, None], 0.0, Q),
        np.where(bad, np.inf, r),
    )


def _inv(x: TaylorForms) -> TaylorForms:
    lo, hi = _range(x)
    bad = (lo <= 0) & (hi >= 0)
    c = np.where(bad, 1.0, x[0])
    out = _unary((c, *x[1:]), lambda t: 1.0 / t, lambda t: -1.0 / t**2, lambda t: 2.0 / t**3, _d3_inv)
    return _guard(x, bad, out)


def _positive(x: TaylorForms, d0, d1, d2, d3_bound) -> TaylorForms:
    lo, _ = _range(x)
    bad = lo <= 0
    c = np.where(bad, 1.0, x[0])
    return _guard(x, bad, _unary((c, *x[1:]), d0, d1, d2, d3_bound))


def sx_program(fun: ca.Function, known: set[int], rules: str) -> list[tuple[int, Any, Any, float | None]]:
    """The instructions of the SX function `fun`: `(operation, inputs, outputs, constant)` each.

    The enclosures (the Taylor models here) replay them on their own arithmetic, register by register.

    Raises:
        ValueError: An operation outside `known`, the operations the `rules` arithmetic encloses.
    """
    program = []
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        if op not in known:
            raise ValueError(f"no {rules} rule for CasADi operation {op} (instruction {k})")
        constant = fun.instruction_constant(k) if op == ca.OP_CONST else None
        program.append((op, fun.instruction_input(k), fun.instruction_output(k), constant))
    return program


class TaylorFunction:
    """An SX function evaluated on second-order Taylor models (module docstring).

    Args:
        fun: A CasADi `SXFunction` with dense vector inputs and outputs.

    Raises:
        ValueError: `fun` is not an SX function or holds an operation without a rule.
    """

    _SMOOTH: ClassVar[dict] = {
        ca.OP_SIN: (np.sin, np.cos, lambda t: -np.sin(t), _abs_cos_max),
        ca.OP_COS: (
            np.cos,
            lambda t: -np.sin(t),
            lambda t: -np.cos(t),
            lambda lo, hi: _abs_cos_max(lo, hi, -math.pi / 2),
        ),
        ca.OP_EXP: (np.exp, np.exp, np.exp, lambda lo, hi: np.exp(hi)),
    }
    _POSITIVE: ClassVar[dict] = {
        ca.OP_SQRT: (
            np.sqrt,
            lambda t: 0.5 / np.sqrt(t),
            lambda t: -0.25 / t**1.5,
            lambda lo, hi: np.nan_to_num(0.375 / _positive_min(lo) ** 2.5, nan=np.inf),
        ),
        ca.OP_LOG: (
            np.log,
            lambda t: 1.0 / t,
            lambda t: -1.0 / t**2,
            lambda lo, hi: np.nan_to_num(2.0 / _positive_min(lo) ** 3, nan=np.inf),
        ),
    }
    _OTHER: ClassVar[set] = {
        ca.OP_INPUT,
        ca.OP_OUTPUT,
        ca.OP_CONST,
        ca.OP_ASSIGN,
        ca.OP_ADD,
        ca.OP_SUB,
        ca.OP_NEG,
        ca.OP_TWICE,
        ca.OP_MUL,
        ca.OP_DIV,
        ca.OP_SQ,
        ca.OP_INV,
        ca.OP_FABS,
        ca.OP_FMIN,
        ca.OP_FMAX,
    }

    def __init__(self, fun: ca.Function) -> None:
        if not isinstance(fun, ca.Function) or not fun.is_a("SXFunction"):
            raise ValueError("TaylorFunction needs a CasADi SX function")
        known = self._OTHER | set(self._SMOOTH) | set(self._POSITIVE)
        self.fun = fun
        self.n_registers = fun.sz_w()
        self.program = sx_program(fun, known, "Taylor-model")
        self.input_sizes = [fun.nnz_in(i) for i in range(fun.n_in())]
        self.output_sizes = [fun.nnz_out(i) for i in range(fun.n_out())]
        self.n_symbols = sum(self.input_sizes)

    def __call__(self, centres: list[np.ndarray], halves: list[np.ndarray]) -> list[TaylorForms]:
        """The outputs' forms on the cells `centre +- half` (each input `(cells, n_in)`).

        Input coordinates get one noise symbol each, in the order of the inputs.

        Returns:
            Per output `(c, a, Q, r)`: `(cells, n)`, `(cells, n, m)`, `(cells, n, m, m)`, `(cells, n)`.
        """
        cells = centres[0].shape[0]
        m = self.n_symbols
        offsets = np.cumsum([0, *self.input_sizes])
        reg: list = [None] * self.n_registers
        zero_a, zero_Q, zero_r = np.zeros((cells, m)), np.zeros((cells, m, m)), np.zeros(cells)
        outs = [
            (np.empty((cells, n)), np.empty((cells, n, m)), np.empty((cells, n, m, m)), np.empty((cells, n)))
            for n in self.output_sizes
        ]
        for op, inputs, outputs, constant in self.program:
            if op == ca.OP_INPUT:
                i, nz = inputs
                a = np.zeros((cells, m))
                a[:, offsets[i] + nz] = halves[i][:, nz]
                reg[outputs[0]] = (np.asarray(centres[i][:, nz], float), a, zero_Q, zero_r)
                continue
            if op == ca.OP_OUTPUT:
                o, nz = outputs
                for part, value in zip(outs[o], reg[inputs[0]], strict=True):
                    part[:, nz] = value
                continue
            if op == ca.OP_CONST:
                reg[outputs[0]] = (np.full(cells, constant), zero_a, zero_Q, zero_r)
                continue
            x = reg[inputs[0]]
            if op == ca.OP_ASSIGN:
                out = x
            elif op == ca.OP_NEG:
                out = (-x[0], -x[1], -x[2], x[3])
            elif op == ca.OP_TWICE:
                out = (2 * x[0], 2 * x[1], 2 * x[2], 2 * x[3])
            elif op in (ca.OP_ADD, ca.OP_SUB):
                y = reg[inputs[1]]
                if op == ca.OP_SUB and inputs[0] == inputs[1]:
                    out = (np.zeros(cells), zero_a, zero_Q, zero_r)
                elif op == ca.OP_ADD:
                    out = _rounded(x[0] + y[0], x[1] + y[1], x[2] + y[2], x[3] + y[3])
                else:
                    out = _rounded(x[0] - y[0], x[1] - y[1], x[2] - y[2], x[3] + y[3])
            elif op == ca.OP_MUL:
                out = _sq(x) if inputs[0] == inputs[1] else _mul(x, reg[inputs[1]])
            elif op == ca.OP_DIV:
                if inputs[0] == inputs[1]:
                    out = (np.ones(cells), zero_a, zero_Q, zero_r)
                else:
                    out = _mul(x, _inv(reg[inputs[1]]))
            elif op == ca.OP_SQ:
                out = _sq(x)
            elif op == ca.OP_INV:
                out = _inv(x)
            elif op == ca.OP_FABS:
                out = _fabs(x)
            elif op in (ca.OP_FMIN, ca.OP_FMAX):
                out = _extreme(x, reg[inputs[1]], op == ca.OP_FMAX)
            elif op in self._SMOOTH:
                out = _unary(x, *self._SMOOTH[op])
            else:
                out = _positive(x, *self._POSITIVE[op])
            reg[outputs[0]] = out
        return outs


def form_bounds(forms: TaylorForms) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper ends of the range of each form (`(cells, n)` each), rigorous up to `ROUNDING`."""
    c, a, Q, r = forms
    diag = np.diagonal(Q, axis1=-2, axis2=-1)
    # eps_k^2 in [0, 1]: its term lies in [min(0, Q_kk), max(0, Q_kk)]; the cross terms in +-|Q_kl|.
    off = np.abs(Q).sum(axis=(-2, -1)) - np.abs(diag).sum(axis=-1)
    lin = np.abs(a).sum(axis=-1)
    lo = c - lin - off + np.minimum(diag, 0).sum(axis=-1) - r
    hi = c + lin + off + np.maximum(diag, 0).sum(axis=-1) + r
    pad = ROUNDING * (np.abs(lo) + np.abs(hi)) + _TINY
    return lo - pad, hi + pad
