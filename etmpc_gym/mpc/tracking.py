"""Terminal ingredients about a moving reference: a time-varying LQR and a terminal set that moves with it.

A tracking task gives a reference `(x_r(s), u_r(s))` at the control instants `s = 0, 1, ...` (time `s dt`)
that the discrete model `F` does not follow exactly (`u_r` is the continuous inverse dynamics, held over
a period). The fixed goal's construction (`etmpc_gym.mpc.terminal`) carries over with the time index:

1. **Time-varying LQR.** `A_s, B_s` of `F` at `(x_r(s), u_r(s))`; the backward Riccati recursion
   (`etmpc_gym.mpc.riccati.tv_riccati`) of `(A_s, B_s, Q, R)` over a block of indices plus a look-ahead,
   from the DARE of the linearisation at the look-ahead's end (the frozen, steady solution there). `K_s`
   is its gain and `P_s = inflation S_s` the terminal weight, which satisfies the linearised decrease with
   the slack `(inflation - 1) L` as the fixed goal's `P` does. Blocks are computed as the episode needs
   them, each from its own look-ahead: `P_s` and `K_s` depend on `s` only, never on when they are asked for.
2. **Feed-forward.** The linearised error `e = x - x_r` obeys `e+ = A_s e + B_s (u - u_r(s)) + d_s` with
   the reference's own gap `d_s = F(x_r(s), u_r(s)) - x_r(s+1)`; the optimal affine law of that problem
   (`affine_feedforward`) is `u = ubar_s + K_s e`, `ubar_s = u_r(s) + k_s`, `k_s = -(R + B_s' S_{s+1}
   B_s)^-1 B_s' (S_{s+1} d_s + g_{s+1})`, `g_s = A_s' (S_{s+1} (B_s k_s + d_s) + g_{s+1})`, `g = 0` at the
   look-ahead's end: to first order the NMPC's own tracking of a reference the model cannot follow.
3. **Centres.** The local controller is `kappa_s(x) = ubar_s + K_s (x - x_r(s))`. Its nominal trajectory
   from the reference's start, `c_0 = x_r(0)`, `c_{s+1} = F(c_s, kappa_s(c_s))`, is a trajectory of `F`
   that stays near `x_r` (the LQR rejects the residual mismatch): the centres of the moving sets. With
   `v_s = kappa_s(c_s)`, `kappa_s(x) = v_s + K_s (x - c_s)`, and the error `e = x - c_s` obeys
   `e+ = F(c_s + e, v_s + K_s e) - F(c_s, v_s)`, zero at zero: the fixed goal's setting, index by index.
4. **Levels.** `V_s(x) = (x - c_s)' P_s (x - c_s)`, `Phi_s = {V_s <= alpha}`, `X_f(s) = {V_s <= alpha_v}`,
   one pair of levels for the whole reference. `alpha` is the largest level with `Phi_s` inside the OCP's
   last state box and `kappa_s(Phi_s)` inside its last input box (exact, support functions, the smallest
   over the indices) and with the decrease `V_{s+1}(F(x, kappa_s(x))) - V_s(x) <= -L^c_s(x, kappa_s(x))`
   (`L^c` the stage cost about `(c_s, v_s)`) on seeded samples `(s, x)` over the design span: a bisection
   on the level, then a hill climb from the worst samples (the index kept, the direction moved) at the
   candidate level, repeated while it finds violations, then `backoff`. `alpha_v` is the largest
   `V_{s+1}(F(x, kappa_s(x)))` over fresh samples of the `Phi_s` and a hill climb of it, plus
   `alpha_v_gap` of the remaining gap, at most `(1 - c) alpha`, `c` the smallest exact decay rate.
5. **Robust invariance** (`MovingTerminal.invariance_bound`): `x in Phi_s` and `||w|| <= gamma` give
   `sqrt(V_{s+1}(F(x, kappa_s(x)) + E w)) <= sqrt(alpha_v) + sqrt(lambda_max(E' P_{s+1} E)) gamma`, in
   `Phi_{s+1}` whenever `gamma <= min_s (sqrt(alpha) - sqrt(alpha_v)) / sqrt(lambda_max(E' P_{s+1} E))`.

An index whose centre is not strictly inside the OCP's boxes (a reference that leaves the region the
OCP's tightening keeps the plan in) has no terminal set: it is *uncertified* (`MovingTerminal.certified`),
its window's OCP keeps the terminal cost only and dual mode's local controller does not act there. A
reference without any certified index in the design span gets no levels (a `DesignWarning`; every index
uncertified).
Indices beyond the design span are checked at the design's levels on fresh samples (no hill climb); an
index that fails becomes uncertified, with a `DesignWarning`.

What kind of certificate this is: the box and input conditions and the invariance bound given `alpha_v`
are exact; the decrease and `alpha_v` are the worst values a seeded sampled-then-local search found
(`MovingTerminal.certificate == "falsified"`, the kind of the fixed goal's levels and of the feedback
tube's rate). The OCP's stage cost is about the task's reference, not about the centres: the decrease of
the candidate's cost then holds up to the exact offset `MovingTerminal.cost_offset(s)` (docs/theory.md).

The construction is split: `etmpc_gym.mpc.tracking_lqr` holds steps 1 and 2 (the Riccati blocks and the
feed-forward, `affine_feedforward`), `etmpc_gym.mpc.tracking_levels` step 4 and the checks beyond the
design span (the base `MovingSetLevels` of `MovingTerminal`); this module holds the compiled design and
the queries of one reference's ingredients.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.levels import check_design_options, inv_sqrt
from etmpc_gym.mpc.terminal import TerminalIngredients
from etmpc_gym.mpc.tracking_levels import MovingSetLevels
from etmpc_gym.mpc.tracking_lqr import Reference, affine_feedforward, lqr_block

__all__ = ["MovingTerminal", "Reference", "TrackingDesign", "affine_feedforward"]


class TrackingDesign:
    """The compiled parts of the moving terminal design for one NMPC; `episode` designs one reference.

    Args:
        mpc: A parametric `RobustNMPC` (its `F`, weights, the OCP's last state and input boxes, `dt`).
        inflation: `P_s = inflation S_s` (> 1), as the fixed goal's design.
        backoff: Factor in `(0, 1]` on the sampled decrease level.
        alpha_v_gap: Share in `[0, 1)` of the gap added to the sampled maximum of `V_{s+1}` after a step.
        samples: Seeded samples `(s, x)` per check (>= 2); also the batch of the compiled step.
        seed: Seed of the samples.
        block: Indices per Riccati block (>= 1).
        lookahead: Riccati steps beyond a block's end (default `2 N`).
        design_span: Indices the levels are designed over at the start of a reference (default `300`,
            the benchmark's episodes and two horizons).
        compile: Compile the batched step to C (cached on disk) when a compiler is available.
    """

    def __init__(
        self,
        mpc: Any,
        *,
        inflation: float = 1.5,
        backoff: float = 0.8,
        alpha_v_gap: float = 0.1,
        samples: int = 1024,
        seed: int = 0,
        block: int = 100,
        lookahead: int | None = None,
        design_span: int = 300,
        compile: bool = True,
    ) -> None:
        from etmpc_gym.mpc.compiled import BufferedFunction, compiled_function
        from etmpc_gym.mpc.symbolic import compact_rk4_step

        check_design_options(samples, seed, inflation, backoff, alpha_v_gap)
        n = mpc.settings.horizon
        lookahead = 2 * n if lookahead is None else lookahead
        for name, value, low in (
            ("block", block, 1),
            ("lookahead", lookahead, 0),
            ("design_span", design_span, 1),
        ):
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        self.mpc = mpc
        self.nx, self.nu, self.dt = mpc.robot.nx, mpc.robot.nu, float(mpc.settings.dt)
        self.Q, self.R = np.asarray(mpc.cost.Q, dtype=float), np.asarray(mpc.cost.R, dtype=float)
        self.inflation, self.backoff, self.alpha_v_gap = float(inflation), float(backoff), float(alpha_v_gap)
        self.samples, self.seed = int(samples), int(seed)
        self.block, self.lookahead, self.design_span = int(block), int(lookahead), int(design_span)
        lower, upper = mpc.state_bounds()
        self.x_lower, self.x_upper = lower[-1].copy(), upper[-1].copy()  # Phi_s inside X_N
        u_lower, u_upper = mpc.input_bounds()
        self.u_lower, self.u_upper = u_lower[-1].copy(), u_upper[-1].copy()  # kappa_s(Phi_s) in U_{N-1}
        nx, nu = self.nx, self.nu
        step = compact_rk4_step(mpc.f, self.dt)
        x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
        out = step(x, u)
        one = ca.Function(
            "etmpc_track_step",
            [x, u],
            [out, ca.densify(ca.jacobian(out, x)), ca.densify(ca.jacobian(out, u))],
            ["x", "u"],
            ["x_next", "A", "B"],
        )
        X, U = ca.MX.sym("X", nx, self.samples), ca.MX.sym("U", nu, self.samples)
        batch = ca.Function(
            "etmpc_track_batch", [X, U], [step.map(self.samples)(X, U)], ["X", "U"], ["X_next"]
        )
        self._one = BufferedFunction(compiled_function(one) if compile else one)
        self._batch = BufferedFunction(compiled_function(batch) if compile else batch)

    # -- the compiled calls --------------------------------------------------------------------------
    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`F(x, u)`, `dF/dx`, `dF/du` at one point."""
        fun = self._one
        fun.inputs["x"][:] = x
        fun.inputs["u"][:] = u
        fun()
        nx, nu = self.nx, self.nu
        return (
            fun.outputs["x_next"].copy(),
            fun.outputs["A"].reshape(nx, nx, order="F").copy(),
            fun.outputs["B"].reshape(nx, nu, order="F").copy(),
        )

    def step_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """`F` on the columns of `X (nx, n)`, `U (nu, n)`, in batches of `samples` (padded)."""
        n, size = X.shape[1], self.samples
        out = np.empty((self.nx, n))
        fun = self._batch
        for start in range(0, n, size):
            stop = min(start + size, n)
            Xp, Up = np.empty((self.nx, size)), np.empty((self.nu, size))
            Xp[:, : stop - start], Up[:, : stop - start] = X[:, start:stop], U[:, start:stop]
            Xp[:, stop - start :], Up[:, stop - start :] = X[:, start : start + 1], U[:, start : start + 1]
            fun.inputs["X"][:] = Xp.ravel(order="F")
            fun.inputs["U"][:] = Up.ravel(order="F")
            fun()
            out[:, start:stop] = fun.outputs["X_next"].reshape(size, self.nx).T[:, : stop - start]
        return out

    def episode(self, reference: Reference) -> MovingTerminal:
        """Design the moving terminal ingredients of `reference` (module docstring).

        Raises:
            ValueError: If no index of the design span is certified, or the decrease fails at every level.
        """
        return MovingTerminal(self, reference)


class MovingTerminal(MovingSetLevels):
    """The moving terminal ingredients of one reference (`TrackingDesign.episode`), extended on demand.

    Attributes:
        alpha: The level of every `Phi_s`.
        alpha_v: The level of every terminal set `X_f(s)`.
        certificate: `"falsified"` (module docstring).
    """

    certificate = "falsified"

    def __init__(self, design: TrackingDesign, reference: Reference) -> None:
        self.design, self.reference = design, reference
        nx, nu = design.nx, design.nu
        self._x_ref = np.zeros((0, nx))
        self._u_ref = np.zeros((0, nu))
        self._u_ff = np.zeros((0, nu))
        self._K = np.zeros((0, nu, nx))
        self._P = np.zeros((0, nx, nx))
        self._P_is = np.zeros((0, nx, nx))
        self._centre = np.zeros((0, nx))
        self._v = np.zeros((0, nu))
        self._certified = np.zeros(0, dtype=bool)
        self._checked = 0  # indices whose conditions were checked (design or verification)
        self._rng = np.random.default_rng(design.seed)
        self._warned = False
        self._extend(design.design_span + 1)
        self._design_levels(design.design_span)

    # -- queries -----------------------------------------------------------------------------------
    def ensure(self, s: int) -> None:
        """Compute and check the ingredients of every index up to `s`."""
        if s >= self._checked:
            self._extend(s + 2)
            self._verify(self._checked, s + 1)

    def certified(self, s: int) -> bool:
        """Whether index `s` has a terminal set (its centre inside the boxes, its conditions checked)."""
        self.ensure(s)
        return bool(self._certified[s])

    def at(self, s: int) -> TerminalIngredients:
        """The ingredients at index `s`: `P_s`, `K_s`, centre `c_s`, input `v_s`, `alpha`, `alpha_v`."""
        self.ensure(s)
        return TerminalIngredients(
            self._P[s], self._K[s], self._centre[s], self._v[s], self.alpha, self.alpha_v, "discrete"
        )

    def window(self, s: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The local controllers of indices `s .. s+n-1`: centres `(n, nx)`, inputs `(n, nu)`, gains.

        The gains have shape `(n, nu, nx)`.
        """
        self.ensure(s + n - 1)
        return self._centre[s : s + n], self._v[s : s + n], self._K[s : s + n]

    def weight(self, s: int) -> np.ndarray:
        """`P_s`."""
        self.ensure(s)
        return self._P[s]

    def centre(self, s: int) -> np.ndarray:
        """`c_s`."""
        self.ensure(s)
        return self._centre[s]

    def control(self, s: int, x: np.ndarray) -> np.ndarray:
        """`kappa_s(x) = v_s + K_s (x - c_s)` (not clipped)."""
        self.ensure(s)
        return self._v[s] + self._K[s] @ (np.asarray(x, dtype=float) - self._centre[s])

    def V(self, s: int, x: np.ndarray) -> float:
        """`V_s(x) = (x - c_s)' P_s (x - c_s)`."""
        self.ensure(s)
        d = np.asarray(x, dtype=float) - self._centre[s]
        return float(d @ self._P[s] @ d)

    def invariance_bound(self, disturbed: np.ndarray, span: int | None = None) -> float:
        """The largest `gamma` under which every certified `Phi_s` (`s < span`) is robustly invariant.

        `min_s (sqrt(alpha) - sqrt(alpha_v)) / sqrt(lambda_max(E' P_{s+1} E))` over the certified indices
        whose successor is certified, with `E` the columns `disturbed`; `0` if there is none.
        """
        span = self._checked - 1 if span is None else int(span)
        self.ensure(span)
        idx = np.asarray(disturbed, dtype=int)
        gap = max(math.sqrt(self.alpha) - math.sqrt(self.alpha_v), 0.0)
        scales = [
            math.sqrt(float(np.linalg.eigvalsh(self._P[s + 1][np.ix_(idx, idx)]).max()))
            for s in range(span)
            if self._certified[s] and self._certified[s + 1]
        ]
        return gap / max(scales) if scales else 0.0

    def cost_offset(self, s: int) -> float:
        """The exact largest `L_s - L^c_s` over `X_f(s)` under `kappa_s` (the decrease's offset at `s`).

        `L_s` is the stage cost about the task's reference `(x_r(s), u_r(s))`, `L^c_s` about `(c_s, v_s)`;
        with `e = x - c_s`, their difference is `2 e' (Q dc + K_s' R du) + dc' Q dc + du' R du`
        (`dc = c_s - x_r(s)`, `du = v_s - u_r(s)`), whose largest value on `{e' P_s e <= alpha_v}` is
        `2 sqrt(alpha_v) ||P_s^-1/2 (Q dc + K_s' R du)|| + dc' Q dc + du' R du`.
        """
        self.ensure(s)
        Q, R = self.design.Q, self.design.R
        dc, du = self._centre[s] - self._x_ref[s], self._v[s] - self._u_ref[s]
        g = Q @ dc + self._K[s].T @ R @ du
        return float(
            2 * math.sqrt(self.alpha_v) * np.linalg.norm(self._P_is[s] @ g) + dc @ Q @ dc + du @ R @ du
        )

    def mismatch(self, s: int) -> np.ndarray:
        """`F(x_r(s), ubar_s) - x_r(s+1)`: the one-step gap of the feed-forward on the reference."""
        self.ensure(s)
        return self.design.step(self._x_ref[s], self._u_ff[s])[0] - self._x_ref[s + 1]

    # -- construction ------------------------------------------------------------------------------
    def _extend(self, size: int) -> None:
        """Compute Riccati blocks until indices `0 .. size-1` exist."""
        d = self.design
        while self._P.shape[0] < size:
            start = self._P.shape[0]
            stop = start + d.block
            x_ref, u_ref, u_ff, K, P = lqr_block(d, self.reference, start)
            self._x_ref = np.concatenate([self._x_ref, x_ref])
            self._u_ref = np.concatenate([self._u_ref, u_ref])
            self._u_ff = np.concatenate([self._u_ff, u_ff])
            self._K = np.concatenate([self._K, K])
            self._P = np.concatenate([self._P, P])
            self._P_is = np.concatenate([self._P_is, np.array([inv_sqrt(p) for p in P])])
            if start == 0:  # the centres start on the reference
                self._centre = x_ref[:1].copy()
            centres, inputs = [self._centre[-1]], []
            for i in range(d.block):
                c = centres[-1]
                v = u_ff[i] + K[i] @ (c - x_ref[i])
                inputs.append(v)
                centres.append(d.step(c, v)[0])
            self._centre = np.concatenate([self._centre, np.array(centres[1:])])
            self._v = np.concatenate([self._v, np.array(inputs)])
            inside = self._inside(start, stop)
            self._certified = np.concatenate([self._certified, inside])

    def _inside(self, start: int, stop: int) -> np.ndarray:
        """Whether the centres and their inputs of indices `start .. stop-1` lie strictly inside the boxes."""
        d = self.design
        c, v = self._centre[start:stop], self._v[start:stop]
        in_x = np.all((c > d.x_lower) & (c < d.x_upper), axis=1)
        in_u = np.all((v > d.u_lower) & (v < d.u_upper), axis=1)
        return in_x & in_u & np.all(np.isfinite(c), axis=1)
