"""The feedback tube's contraction rate and input spread: sampled, then falsified by a worst-case ascent.

The rate of the ancillary feedback (`etmpc_gym.mpc.tube`) is the supremum over the design region
`X_R x U_R x {||e||_P <= r}` of

    g(z, v, e) = ||P^1/2 J(z, v, e) P^-1/2||_2,   J = dF/dx + dF/du K(z, v)  at  (z + e, v + K(z, v) e),

and the feedback's input spread of joint `i` the supremum over `X_R x U_R` of `||K_i(z, v) P^-1/2||`. A
sample maximum can only underestimate a supremum. `RateModel` evaluates both (compiled once per RK4 map:
the metric `P` and the target `A*` are arguments, so a search over metrics and gains builds nothing new)
and looks for their worst case:

- **sampled**: the maximum over seeded uniform samples of the region (a quarter of them at `e = 0`);
- **falsified**: from the worst samples, a many-start projected-gradient ascent (the gradient of
  `||P^1/2 J P^-1/2 y||^2` for the top right singular vector `y`, Danskin's theorem; the steps projected
  back onto the box and the tube's ellipsoid, an iterate kept only where it raises the value). The worst
  value found is used. It is still a lower bound of the supremum: an estimate that a local search could
  not beat, not a certificate (`etmpc_gym.mpc.tube_certify` certifies small arms).

`fixed_point_rate` iterates the tube radius and the rate it gives until the rate evaluated on the tube of
its own radius does not exceed it (the tube grows with the rate, the rate with the tube).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from etmpc_gym.mpc.tube_jacobian import RK4Jacobians

__all__ = ["RateEstimate", "RateModel", "Region", "fixed_point_rate", "sqrtm_pair"]

# Ascent: starts, iterations, initial step (relative to the region's widths) and its decay per rejection.
_ASCENT_STARTS = 32
_ASCENT_STEPS = 25
_ASCENT_STEP0 = 0.05
_ASCENT_SHRINK = 0.5
_ASCENT_GROW = 1.3
# The fixed point tries the rate 1 - (1 - rho) * this (a slightly larger tube) at each round.
_FIXED_POINT_ROOM = 0.97
# Forward-difference step of the ascent's gradient with the analytical Jacobians, relative to each
# coordinate's scale (the region's width; the tube's largest deviation for the deviation).
_FD_STEP = 1e-7
# Sets of points whose analytical A, B are kept.
_AB_CACHE = 8


def _gains(A: np.ndarray, B: np.ndarray, P: np.ndarray, A_star: np.ndarray) -> np.ndarray:
    """`K = -(B' P B)^-1 B' P (A - A*)` for the rows of `A (n, nx, nx)`, `B (n, nx, nu)` (NaN if singular)."""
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


@dataclass(frozen=True)
class RateEstimate:
    """A rate and input spread with how they were found.

    Attributes:
        rho: The worst contraction rate found (sampled, then raised by the ascent when `kind` is
            `"falsified"`).
        rho_sampled: The sampled maximum alone.
        input_spread: The worst `||K_i P^-1/2||` found per joint.
        input_spread_sampled: The sampled maximum alone.
        kind: `"sampled"` or `"falsified"`.
    """

    rho: float
    rho_sampled: float
    input_spread: np.ndarray
    input_spread_sampled: np.ndarray
    kind: str


class RateModel:
    """The closed-loop Jacobian, the gains and their gradients for one RK4 map (compiled once).

    With `jacobians` (`etmpc_gym.mpc.tube_jacobian.analytic_jacobians`, checked against `F`) the values
    (`J`, `K`) come from the analytical Jacobians of `F`, cached per set of points (the same seeded points
    serve every metric and gain of a region, and every round of the fixed point); the ascent's gradients
    stay CasADi's, evaluated only where an iterate is kept.

    Args:
        F: The RK4 map `F(x, u)`.
        threads: Threads of the mapped evaluations.
        jacobians: The analytical Jacobians of `F`, or `None` (CasADi's throughout).
    """

    def __init__(self, F: ca.Function, threads: int = 2, jacobians: RK4Jacobians | None = None) -> None:
        self.F = F
        self.nx, self.nu = F.size1_in(0), F.size1_in(1)
        self.threads = threads
        self.analytic = jacobians
        self._ab_cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        nx, nu = self.nx, self.nu
        z, v, e = ca.SX.sym("z", nx), ca.SX.sym("v", nu), ca.SX.sym("e", nx)
        P, As = ca.SX.sym("P", nx, nx), ca.SX.sym("As", nx, nx)
        x_next = F(z, v)
        A, B = ca.jacobian(x_next, z), ca.jacobian(x_next, v)
        BtP = ca.mtimes(B.T, P)
        K = -ca.solve(ca.mtimes(BtP, B), ca.mtimes(BtP, A - As))
        J = ca.jacobian(F(z + e, v + ca.mtimes(K, e)), e)
        self._closed = ca.Function("tube_closed_loop", [z, v, e, P, As], [J, K])
        self.instructions = int(self._closed.n_instructions())
        # Gradients for the ascent: of ||Ph J Pih y||^2 (y fixed) and of ||K_i Pih||^2 (one per joint).
        Ph, Pih, y = ca.SX.sym("Ph", nx, nx), ca.SX.sym("Pih", nx, nx), ca.SX.sym("y", nx)
        value = ca.sumsqr(ca.mtimes([Ph, J, Pih, y]))
        w = ca.vertcat(z, v, e)
        self._rate_grad = ca.Function(
            "tube_rate_gradient", [z, v, e, y, Ph, Pih, P, As], [value, ca.gradient(value, w)]
        )
        c = ca.SX.sym("c", nu)  # weights of the joints: c_i ||K_i Pih||^2 summed
        spread = ca.sum1(c * ca.sum2(ca.mtimes(K, Pih) ** 2))
        zv = ca.vertcat(z, v)
        self._spread_grad = ca.Function(
            "tube_spread_gradient", [z, v, c, Pih, P, As], [spread, ca.gradient(spread, zv)]
        )
        self._maps: dict[tuple[str, int], ca.Function] = {}

    def _mapped(self, name: str, n: int) -> ca.Function:
        key = (name, n)
        if key not in self._maps:
            fun = {"closed": self._closed, "rate": self._rate_grad, "spread": self._spread_grad}[name]
            self._maps[key] = fun.map(n, "thread", self.threads)
        return self._maps[key]

    def jacobians(
        self,
        Z: np.ndarray,
        V: np.ndarray,
        E: np.ndarray,
        P: np.ndarray,
        A_star: np.ndarray,
        keep: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """`J (n, nx, nx)` and `K (n, nu, nx)` at the rows of `Z (n, nx)`, `V (n, nu)`, `E (n, nx)`.

        `keep`: keep the analytical `A`, `B` at the rows of `Z`, `V` for the next call on the same points.
        """
        n, nx, nu = Z.shape[0], self.nx, self.nu
        if self.analytic is None:
            J, K = self._mapped("closed", n)(Z.T, V.T, E.T, ca.DM(P), ca.DM(A_star))
            J = np.array(J).reshape(nx, n, nx).transpose(1, 0, 2)
            K = np.array(K).reshape(nu, n, nx).transpose(1, 0, 2)
            return J, K
        A, B = self._plan_jacobians(Z, V) if keep else self.analytic(Z, V)
        with np.errstate(all="ignore"):
            K = _gains(A, B, P, A_star)
            J = A + B @ K
            moved = np.any(E != 0, axis=1)
            if np.any(moved):
                Zm, Em, Km = Z[moved], E[moved], K[moved]
                A1, B1 = self.analytic(Zm + Em, V[moved] + np.einsum("nij,nj->ni", Km, Em))
                J[moved] = A1 + B1 @ Km
        return J, K

    def _plan_jacobians(self, Z: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`A`, `B` at the rows of `Z`, `V` (analytical), kept for the last few sets of points."""
        key = hashlib.sha1(np.ascontiguousarray(Z).tobytes() + np.ascontiguousarray(V).tobytes()).digest()
        if key not in self._ab_cache:
            if len(self._ab_cache) >= _AB_CACHE:
                self._ab_cache.pop(next(iter(self._ab_cache)))
            self._ab_cache[key] = self.analytic(Z, V)
        return self._ab_cache[key]

    def rates(
        self, Z: np.ndarray, V: np.ndarray, E: np.ndarray, P: np.ndarray, A_star: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """`g` at the rows (`(n,)`, non-finite values as `inf`) and `||K_i P^-1/2||` `(n, nu)`."""
        P_half, P_inv_half = sqrtm_pair(P)
        J, K = self.jacobians(Z, V, E, P, A_star, keep=True)
        with np.errstate(invalid="ignore", over="ignore"):
            finite = np.all(np.isfinite(J), axis=(1, 2))
            J = np.where(finite[:, None, None], J, 0.0)
            g = np.linalg.norm(P_half @ J @ P_inv_half, 2, axis=(1, 2))
        g[~finite] = np.inf
        spread = np.linalg.norm(K @ P_inv_half, axis=2)
        spread[~np.all(np.isfinite(K), axis=(1, 2))] = np.inf
        return g, spread

    def samples(
        self, region: Region, count: int, seed: int, P: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Seeded samples of the region: `Z`, `V`, `E`.

        Half of the points are uniform in `X_R x U_R`, the other half have their velocities and inputs
        at random corners of their boxes (the positions uniform): the worst rates sit where fast motion
        meets extreme torques. A quarter of all have `e = 0`, the rest are uniform in the tube.
        """
        rng = np.random.default_rng(seed)
        nx, nu = self.nx, self.nu
        unit_z, unit_v = rng.uniform(size=(count, nx)), rng.uniform(size=(count, nu))
        nq = nx // 2
        corners = np.arange(count) % 2 == 1
        unit_z[corners, nq:] = rng.integers(0, 2, size=(int(corners.sum()), nx - nq))
        unit_v[corners] = rng.integers(0, 2, size=(int(corners.sum()), nu))
        D = rng.standard_normal((count, nx))
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        D *= rng.uniform(size=(count, 1)) ** (1.0 / nx)
        D[: count // 4] = 0.0
        D[count - count // 8 :] /= np.linalg.norm(D[count - count // 8 :], axis=1, keepdims=True).clip(1e-300)
        _, P_inv_half = sqrtm_pair(P)
        Z = region.x_lo + unit_z * (region.x_hi - region.x_lo)
        V = region.u_lo + unit_v * (region.u_hi - region.u_lo)
        return Z, V, region.radius * D @ P_inv_half

    def estimate(
        self,
        region: Region,
        P: np.ndarray,
        A_star: np.ndarray,
        *,
        samples: int,
        seed: int,
        ascent: bool = True,
        starts: int = _ASCENT_STARTS,
        steps: int = _ASCENT_STEPS,
        spread_ascent: bool = True,
    ) -> RateEstimate:
        """The sampled maxima, raised by the worst-case ascent when `ascent` (module docstring).

        Args:
            region: The boxes and the tube's radius.
            P: The metric.
            A_star: The target error dynamics.
            samples: Number of samples.
            seed: Seed of the samples.
            ascent: Run the ascent.
            starts: Starts of the rate's ascent (the worst samples).
            steps: Its iterations.
            spread_ascent: Also run the input spread's ascent.
        """
        Z, V, E = self.samples(region, samples, seed, P)
        g, spread = self.rates(Z, V, E, P, A_star)
        rho_s, spread_s = float(np.max(g)), np.max(spread, axis=0)
        if not ascent or not np.isfinite(rho_s):
            return RateEstimate(rho_s, rho_s, spread_s, spread_s, "sampled")
        order = np.argsort(g)[::-1][:starts]
        rho = max(rho_s, self._rate_ascent(region, P, A_star, Z[order], V[order], E[order], steps))
        if not spread_ascent:
            return RateEstimate(rho, rho_s, spread_s, spread_s, "falsified")
        per_joint = max(4, _ASCENT_STARTS // (2 * self.nu))
        rows = np.concatenate([np.argsort(spread[:, i])[::-1][:per_joint] for i in range(self.nu)])
        joints = np.repeat(np.arange(self.nu), per_joint)
        found = self._spread_ascent(region, P, A_star, Z[rows], V[rows], joints)
        spread_f = np.maximum(spread_s, found)
        return RateEstimate(rho, rho_s, spread_f, spread_s, "falsified")

    def _rate_ascent(
        self,
        region: Region,
        P: np.ndarray,
        A_star: np.ndarray,
        Z: np.ndarray,
        V: np.ndarray,
        E: np.ndarray,
        steps: int = _ASCENT_STEPS,
    ) -> float:
        """Projected-gradient ascent of `g` from the rows of `Z, V, E`; the largest value reached.

        The gradient is of `||P^1/2 J P^-1/2 y||^2` at the current top right singular vector `y`:
        CasADi's exact one, or with the analytical Jacobians the forward difference of the same function
        (`_rate_gradient_fd`, steps of `_FD_STEP` of each coordinate's scale).
        """
        P_half, P_inv_half = sqrtm_pair(P)
        n, nx = Z.shape
        lo = np.r_[region.x_lo, region.u_lo]
        width = np.r_[region.x_hi - region.x_lo, region.u_hi - region.u_lo]
        # Work in the box's unit coordinates and the tube's unit ball: d = P^1/2 e / r.
        p = (np.c_[Z, V] - lo) / width
        d = E @ P_half / region.radius if region.radius > 0 else np.zeros((n, nx))
        step = np.full(n, _ASCENT_STEP0)
        args = (ca.DM(P_half), ca.DM(P_inv_half), ca.DM(P), ca.DM(A_star))

        def evaluate(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            zv = lo + p * width
            z, v, e = zv[:, :nx], zv[:, nx:], region.radius * d @ P_inv_half
            J, _ = self.jacobians(z, v, e, P, A_star)
            with np.errstate(invalid="ignore", over="ignore"):
                ok = np.all(np.isfinite(J), axis=(1, 2))
                _, s, Vt = np.linalg.svd(P_half @ np.where(ok[:, None, None], J, 0.0) @ P_inv_half)
            value = np.where(ok, s[:, 0], np.inf)
            return value, (z, v, e, Vt[:, 0, :]), ok

        def gradient(point: tuple, rows: np.ndarray) -> np.ndarray:
            """CasADi's gradient at the `rows` only (the iterates that are kept)."""
            z, v, e, y = (a[rows] for a in point)
            out = np.zeros((int(np.count_nonzero(rows)), 2 * nx + self.nu))
            if not out.shape[0]:
                return out
            if self.analytic is not None:
                return self._rate_gradient_fd(z, v, e, y, P_half, P_inv_half, P, A_star, width)
            _, g = self._mapped("rate", out.shape[0])(z.T, v.T, e.T, y.T, *args)
            out[:] = np.array(g).T
            return out

        best, point, ok = evaluate(p, d)
        grad = gradient(point, np.ones(n, dtype=bool))
        top = float(np.max(best))
        for _ in range(steps):
            if not np.isfinite(top):
                return top
            g_zv = grad[:, : nx + self.nu] * width  # chain rule into unit coordinates
            g_d = grad[:, nx + self.nu :] @ P_inv_half.T * region.radius
            g_all = np.c_[g_zv, g_d if region.radius > 0 else np.zeros_like(g_d)]
            norm = np.linalg.norm(g_all, axis=1, keepdims=True)
            direction = g_all / np.maximum(norm, 1e-300)
            trial_p = np.clip(p + step[:, None] * direction[:, : nx + self.nu], 0.0, 1.0)
            trial_d = d + step[:, None] * direction[:, nx + self.nu :]
            trial_d /= np.maximum(1.0, np.linalg.norm(trial_d, axis=1, keepdims=True))
            value, point, ok = evaluate(trial_p, trial_d)
            better = ok & (value > best)
            p[better], d[better], grad[better] = trial_p[better], trial_d[better], gradient(point, better)
            best[better] = value[better]
            top = max(top, float(np.max(np.where(ok, value, -np.inf))), float(np.max(best)))
            if np.any(~ok):
                return math.inf
            step = np.where(better, step * _ASCENT_GROW, step * _ASCENT_SHRINK)
            if np.all(step < 1e-4):
                break
        return top

    def _rate_gradient_fd(
        self,
        z: np.ndarray,
        v: np.ndarray,
        e: np.ndarray,
        y: np.ndarray,
        P_half: np.ndarray,
        P_inv_half: np.ndarray,
        P: np.ndarray,
        A_star: np.ndarray,
        width: np.ndarray,
    ) -> np.ndarray:
        """Forward differences of `||P^1/2 J(z, v, e) P^-1/2 y||^2` in `(z, v, e)`, `(n, 2 nx + nu)`.

        The plan point's `A`, `B` (hence `K`) change with `z` and `v` only; the state's with all three.
        """
        n, nx, nu = z.shape[0], self.nx, self.nu
        m = 2 * nx + nu
        scale = np.r_[width, np.full(nx, max(float(np.max(np.abs(e))), 1e-3))]
        h = _FD_STEP * scale
        steps = np.eye(m) * h  # row k: the step of coordinate k
        W = np.c_[z, v, e]
        points = np.concatenate([W[:, None, :], W[:, None, :] + steps[None]], axis=1).reshape(-1, m)
        Zp, Vp, Ep = points[:, :nx], points[:, nx : nx + nu], points[:, nx + nu :]
        plan = np.arange(n * (m + 1)).reshape(n, m + 1)[:, : nx + nu + 1].ravel()  # base, z and v steps
        A0, B0 = self.analytic(Zp[plan], Vp[plan])
        with np.errstate(all="ignore"):
            K_plan = _gains(A0, B0, P, A_star).reshape(n, nx + nu + 1, nu, nx)
            K = np.concatenate([K_plan, np.repeat(K_plan[:, :1], nx, axis=1)], axis=1).reshape(-1, nu, nx)
            A1, B1 = self.analytic(Zp + Ep, Vp + np.einsum("nij,nj->ni", K, Ep))
            J = (A1 + B1 @ K).reshape(n, m + 1, nx, nx)
            f = np.sum((P_half @ J @ P_inv_half @ y[:, None, :, None])[..., 0] ** 2, axis=2)
            return (f[:, 1:] - f[:, :1]) / h

    def _spread_ascent(
        self,
        region: Region,
        P: np.ndarray,
        A_star: np.ndarray,
        Z: np.ndarray,
        V: np.ndarray,
        joints: np.ndarray,
    ) -> np.ndarray:
        """Projected-gradient ascent of `||K_i P^-1/2||` over `X_R x U_R`, row `k` for joint `joints[k]`.

        Returns:
            The largest value reached per joint, `(nu,)`.
        """
        _, P_inv_half = sqrtm_pair(P)
        n, nx = Z.shape
        lo = np.r_[region.x_lo, region.u_lo]
        width = np.r_[region.x_hi - region.x_lo, region.u_hi - region.u_lo]
        p = (np.c_[Z, V] - lo) / width
        c = np.zeros((self.nu, n))
        c[joints, np.arange(n)] = 1.0
        args = (ca.DM(P_inv_half), ca.DM(P), ca.DM(A_star))

        def evaluate(p: np.ndarray) -> np.ndarray:
            zv = lo + p * width
            if self.analytic is None:
                value = np.array(self._mapped("spread", n)(zv[:, :nx].T, zv[:, nx:].T, c, *args)[0]).ravel()
            else:
                _, K = self.jacobians(zv[:, :nx], zv[:, nx:], np.zeros((n, nx)), P, A_star)
                with np.errstate(all="ignore"):
                    value = np.sum((K @ P_inv_half) ** 2, axis=2)[np.arange(n), joints]
            value = np.sqrt(np.maximum(value, 0.0))
            return np.where(np.isfinite(value), value, np.inf)

        def gradient(p: np.ndarray, rows: np.ndarray) -> np.ndarray:
            """The gradient at the `rows` only (the iterates that are kept).

            CasADi's, or with the analytical Jacobians forward differences (`_FD_STEP` of the widths).
            """
            zv = (lo + p * width)[rows]
            k = zv.shape[0]
            if not k:
                return np.zeros((0, nx + self.nu))
            if self.analytic is not None:
                m = nx + self.nu
                h = _FD_STEP * width
                pts = (zv[:, None, :] + np.concatenate([np.zeros((1, m)), np.diag(h)])[None]).reshape(-1, m)
                A, B = self.analytic(pts[:, :nx], pts[:, nx:])
                with np.errstate(all="ignore"):
                    K = _gains(A, B, P, A_star).reshape(k, m + 1, self.nu, nx)
                    rows_K = K[np.arange(k), :, joints[rows], :]  # (k, m + 1, nx)
                    f = np.sum((rows_K @ P_inv_half) ** 2, axis=2)
                    return (f[:, 1:] - f[:, :1]) / h * width
            _, g = self._mapped("spread", k)(zv[:, :nx].T, zv[:, nx:].T, c[:, rows], *args)
            return np.array(g).T * width

        best = evaluate(p)
        grad = gradient(p, np.ones(n, dtype=bool))
        step = np.full(n, _ASCENT_STEP0)
        for _ in range(_ASCENT_STEPS // 2):
            direction = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-300)
            trial = np.clip(p + step[:, None] * direction, 0.0, 1.0)
            value = evaluate(trial)
            better = value > best
            grad[better] = gradient(trial, better)
            p[better], best[better] = trial[better], value[better]
            step = np.where(better, step * _ASCENT_GROW, step * _ASCENT_SHRINK)
            if np.all(step < 1e-4):
                break
        out = np.zeros(self.nu)
        np.maximum.at(out, joints, best)
        return out


def fixed_point_rate(
    model: RateModel,
    region: Region,
    P: np.ndarray,
    A_star: np.ndarray,
    radius_of,
    *,
    samples: int,
    seed: int,
    safety_factor: float,
    ascent: bool = True,
    max_rounds: int = 8,
    initial_rho: float | None = None,
    later_samples: int | None = None,
) -> tuple[RateEstimate, float, float, bool]:
    """The rate on the tube of its own radius.

    Starting at `e = 0`, each round tries a rate a little above the last one found (3 % of its margin),
    estimates the rate on the tube of the radius `radius_of` gives for it (the safety factor applied to
    the margin), and stops when that estimate does not exceed the rate tried: the rate used is then an
    upper bound of what the search finds on the tube of its own radius.

    Args:
        model: The compiled rate model.
        region: The boxes (its radius is ignored).
        P: The metric.
        A_star: The target error dynamics.
        radius_of: `rho -> r`: the tube radius for a rate (`c_w / (1 - rho)`).
        samples: Samples per round.
        seed: Seed of the samples.
        safety_factor: `rho = 1 - (1 - rho_found)/safety_factor`.
        ascent: Falsify each round's estimate by the ascent.
        max_rounds: At most this many rounds.
        initial_rho: A rate to start from (e.g. a cheaper estimate's) instead of the estimate at
            `e = 0`; the rounds then start at the tube it gives.
        later_samples: Samples of the rounds after the first (default `samples`): the ascent starts
            from their worst, and the first round's worst are kept as well.

    Returns:
        The final round's estimate, the rate used (with the safety factor), the tube radius it was
        checked on, and whether the iteration reached its fixed point (the estimate on the tube of
        radius `radius_of(rho)` is at most `rho`). A rate `>= 1` means no contraction.
    """
    no_tube = float(radius_of(0.0)) == 0.0
    if initial_rho is None or no_tube:
        estimate = model.estimate(
            region.with_radius(0.0), P, A_star, samples=samples, seed=seed, ascent=ascent
        )
        rho = 1.0 - (1.0 - estimate.rho) / safety_factor
        if no_tube:  # no disturbance: the tube is the plan itself
            return estimate, rho, 0.0, True
    else:
        rho = float(initial_rho)
    radius = 0.0
    count = samples
    for _ in range(max_rounds):
        if not rho < 1:
            return estimate, rho, radius, False
        # Try a rate a little above the last one found: its larger tube leaves room for the rate to
        # grow with the tube, so that the round can close.
        trial = 1.0 - (1.0 - rho) * _FIXED_POINT_ROOM
        radius = float(radius_of(trial))
        estimate = model.estimate(
            region.with_radius(radius), P, A_star, samples=count, seed=seed, ascent=ascent
        )
        count = samples if later_samples is None else later_samples
        found = 1.0 - (1.0 - estimate.rho) / safety_factor
        if found <= trial:
            return estimate, trial, radius, True
        rho = found
    return estimate, rho, radius, False
