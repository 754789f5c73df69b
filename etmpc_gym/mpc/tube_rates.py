"""The feedback tube's contraction rate and input spread: sampled, then falsified by a worst-case ascent.

The rate of the ancillary feedback (`etmpc_gym.mpc.tube`) is the supremum over the design region
`X_R x U_R x {||e||_P <= r}` of

    g(z, v, e) = ||P^1/2 J(z, v, e) P^-1/2||_2,   J = dF/dx + dF/du K(z, v)  at  (z + e, v + K(z, v) e),

and the feedback's input spread of joint `i` the supremum over `X_R x U_R` of `||K_i(z, v) P^-1/2||`. A
sample maximum can only underestimate a supremum. `RateModel` evaluates both (compiled once per RK4 map:
the metric `P` and the target `A*` are arguments, so a search over metrics and gains builds nothing new)
and looks for their worst case:

- **sampled**: the maximum over seeded uniform samples of the region (a quarter of them at `e = 0`);
- **falsified**: from the worst samples, a many-start projected-gradient ascent
  (`etmpc_gym.mpc.tube_ascent`: the gradient of `||P^1/2 J P^-1/2 y||^2` for the top right singular
  vector `y`, Danskin's theorem; the steps projected back onto the box and the tube's ellipsoid, an
  iterate kept only where it raises the value). The worst value found is used. It is still a lower
  bound of the supremum: an estimate that a local search could not beat, not a certificate
  (`etmpc_gym.mpc.tube_certify` certifies small arms).

`fixed_point_rate` iterates the tube radius and the rate it gives until the rate evaluated on the tube of
its own radius does not exceed it (the tube grows with the rate, the rate with the tube).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import casadi as ca
import numpy as np

from etmpc_gym.mpc.tube_ascent import ASCENT_STARTS, ASCENT_STEPS, ascend_rate, ascend_spread
from etmpc_gym.mpc.tube_geometry import Region, design_gains, sqrtm_pair
from etmpc_gym.mpc.tube_jacobian import RK4Jacobians

__all__ = ["RateEstimate", "RateModel", "fixed_point_rate"]

# The fixed point tries the rate 1 - (1 - rho) * this (a slightly larger tube) at each round.
_FIXED_POINT_ROOM = 0.97
# Sets of points whose analytical A, B are kept.
_AB_CACHE = 8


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

    With `gravity` (`g(q)`, `etmpc_gym.mpc.tube_band.gravity_function`) the input coordinate `v` of every
    method is the net torque `v - g(z)` (the plan's input is `g(z) + v`): a region whose inputs are a box
    in it is the gravity-relative band `|u - g(q)| <= h` of `etmpc_gym.mpc.tube_band`. The gains and the
    closed loop are the same as without it, at the plan's input.

    Args:
        F: The RK4 map `F(x, u)`.
        threads: Threads of the mapped evaluations.
        jacobians: The analytical Jacobians of `F`, or `None` (CasADi's throughout).
        gravity: `g(q)` as a CasADi function, or `None` (the input coordinate is the input itself).
    """

    def __init__(
        self,
        F: ca.Function,
        threads: int = 2,
        jacobians: RK4Jacobians | None = None,
        gravity: ca.Function | None = None,
    ) -> None:
        self.F = F
        self.nx, self.nu = F.size1_in(0), F.size1_in(1)
        self.threads = threads
        self.gravity = gravity
        self.analytic = jacobians
        self._ab_cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        nx, nu = self.nx, self.nu
        z, v, e = ca.SX.sym("z", nx), ca.SX.sym("v", nu), ca.SX.sym("e", nx)
        P, As = ca.SX.sym("P", nx, nx), ca.SX.sym("As", nx, nx)
        if gravity is None:
            u = v
            x_next = F(z, v)
            A, B = ca.jacobian(x_next, z), ca.jacobian(x_next, v)
        else:
            u = gravity(z[: nx // 2]) + v  # the plan's input; A, B are F's partial derivatives there
            xs, us = ca.SX.sym("xs", nx), ca.SX.sym("us", nu)
            step = F(xs, us)
            A, B = ca.Function("tube_ab", [xs, us], [ca.jacobian(step, xs), ca.jacobian(step, us)])(z, u)
        BtP = ca.mtimes(B.T, P)
        K = -ca.solve(ca.mtimes(BtP, B), ca.mtimes(BtP, A - As))
        J = ca.jacobian(F(z + e, u + ca.mtimes(K, e)), e)
        self._closed = ca.Function("tube_closed_loop", [z, v, e, P, As], [J, K])
        self.instructions = int(self._closed.n_instructions())
        self._symbols = (z, v, e, P, As, J, K)
        self._gradients: dict[str, ca.Function] = {}
        self._maps: dict[tuple[str, int], ca.Function] = {}

    def mapped(self, name: str, n: int) -> ca.Function:
        """`"closed"`, `"rate"` or `"spread"` (the closed loop, the gradients) mapped over `n` points."""
        key = (name, n)
        if key not in self._maps:
            fun = self._closed if name == "closed" else self._gradient(name)
            self._maps[key] = fun.map(n, "thread", self.threads)
        return self._maps[key]

    def _gradient(self, name: str) -> ca.Function:
        """The ascent's CasADi gradient `"rate"` or `"spread"`, built on first use.

        With the analytical Jacobians the ascent differentiates numerically and never asks for them:
        a large arm's symbolic gradients take seconds to build.
        """
        if name not in self._gradients:
            z, v, e, P, As, J, K = self._symbols
            nx, nu = self.nx, self.nu
            Ph, Pih = ca.SX.sym("Ph", nx, nx), ca.SX.sym("Pih", nx, nx)
            if name == "rate":
                # Of ||Ph J Pih y||^2 (y fixed) in (z, v, e).
                y = ca.SX.sym("y", nx)
                value = ca.sumsqr(ca.mtimes([Ph, J, Pih, y]))
                w = ca.vertcat(z, v, e)
                fun = ca.Function(
                    "tube_rate_gradient", [z, v, e, y, Ph, Pih, P, As], [value, ca.gradient(value, w)]
                )
            elif name == "spread":
                # Of sum_i c_i ||K_i Pih||^2 (the joints' weights c) in (z, v).
                c = ca.SX.sym("c", nu)
                spread = ca.sum1(c * ca.sum2(ca.mtimes(K, Pih) ** 2))
                zv = ca.vertcat(z, v)
                fun = ca.Function(
                    "tube_spread_gradient", [z, v, c, Pih, P, As], [spread, ca.gradient(spread, zv)]
                )
            else:
                raise ValueError(f"name must be 'closed', 'rate' or 'spread', got {name!r}")
            self._gradients[name] = fun
        return self._gradients[name]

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
            J, K = self.mapped("closed", n)(Z.T, V.T, E.T, ca.DM(P), ca.DM(A_star))
            J = np.array(J).reshape(nx, n, nx).transpose(1, 0, 2)
            K = np.array(K).reshape(nu, n, nx).transpose(1, 0, 2)
            return J, K
        if self.gravity is not None:
            V = V + self.plan_gravity(Z)  # the plan's input
        A, B = self._plan_jacobians(Z, V) if keep else self._analytic(Z, V)
        with np.errstate(all="ignore"):
            K = design_gains(A, B, P, A_star)
            J = A + B @ K
            moved = np.any(E != 0, axis=1)
            if np.any(moved):
                Zm, Em, Km = Z[moved], E[moved], K[moved]
                A1, B1 = self._analytic(Zm + Em, V[moved] + np.einsum("nij,nj->ni", Km, Em))
                J[moved] = A1 + B1 @ Km
        return J, K

    @property
    def analytic(self) -> RK4Jacobians | None:
        """The analytical Jacobians `(Z, V) -> (A, B)` at plan points in this model's coordinates.

        With `gravity`, `V` is the net torque: they are evaluated at the input `g(z) + V`.
        """
        base = self._analytic
        if base is None or self.gravity is None:
            return base

        def at_plan(Z: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return base(Z, V + self.plan_gravity(Z))

        return at_plan

    @analytic.setter
    def analytic(self, jacobians: RK4Jacobians | None) -> None:
        self._analytic = jacobians

    def plan_gravity(self, Z: np.ndarray) -> np.ndarray:
        """`g(z)` at the rows of `Z (n, nx)`, `(n, nu)` (with `gravity`)."""
        n = Z.shape[0]
        key = ("gravity", n)
        if key not in self._maps:
            self._maps[key] = self.gravity.map(n, "thread", self.threads)
        return np.array(self._maps[key](Z[:, : self.nx // 2].T)).T.reshape(n, self.nu)

    def _plan_jacobians(self, Z: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`A`, `B` at the rows of `Z`, `V` (analytical), kept for the last few sets of points."""
        key = hashlib.sha1(np.ascontiguousarray(Z).tobytes() + np.ascontiguousarray(V).tobytes()).digest()
        if key not in self._ab_cache:
            if len(self._ab_cache) >= _AB_CACHE:
                self._ab_cache.pop(next(iter(self._ab_cache)))
            self._ab_cache[key] = self._analytic(Z, V)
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
        starts: int = ASCENT_STARTS,
        steps: int = ASCENT_STEPS,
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
        rho = max(rho_s, ascend_rate(self, region, P, A_star, Z[order], V[order], E[order], steps))
        if not spread_ascent:
            return RateEstimate(rho, rho_s, spread_s, spread_s, "falsified")
        per_joint = max(4, ASCENT_STARTS // (2 * self.nu))
        rows = np.concatenate([np.argsort(spread[:, i])[::-1][:per_joint] for i in range(self.nu)])
        joints = np.repeat(np.arange(self.nu), per_joint)
        found = ascend_spread(self, region, P, A_star, Z[rows], V[rows], joints)
        spread_f = np.maximum(spread_s, found)
        return RateEstimate(rho, rho_s, spread_f, spread_s, "falsified")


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
