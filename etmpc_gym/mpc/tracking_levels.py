"""The moving sets' levels and their falsification (the base of `etmpc_gym.mpc.tracking.MovingTerminal`).

`MovingSetLevels` holds step 4 of the construction in `etmpc_gym.mpc.tracking`'s module docstring and the
checks beyond the design span: the exact box and input levels of the `Phi_s` (`_linear_levels`), the
sampled decrease `V_{s+1}(F(x, kappa_s(x))) - V_s(x) <= -L^c_s` (`_evaluate`, `_violation`, seeded
`_samples`), the hill climb from the worst samples (`_climb`), the bisection on the level
(`etmpc_gym.mpc.levels.largest_level`), the design of `alpha` and `alpha_v` over the span
(`_design_levels`) and the verification of later indices at those levels (`_verify`).
"""

from __future__ import annotations

import math

import numpy as np

from etmpc_gym.errors import DesignWarning, warn
from etmpc_gym.mpc.levels import largest_level

__all__ = ["MovingSetLevels"]

_CLIMB_STARTS = 32
_CLIMB_PROPOSALS = 8
_CLIMB_STEPS = 25
_CLIMB_SIGMA = (0.3, 0.005)
_CLIMB_ROUNDS = 6
#: The levels of a reference without a certified index (every set empty in effect; `certified` is False).
_EMPTY_LEVEL = float(np.finfo(float).tiny)


class MovingSetLevels:
    """The levels of the moving sets and their checks, mixed into `MovingTerminal`.

    It reads the terminal's `design` (a `TrackingDesign`), its per-index arrays (`_P`, `_P_is`, `_K`,
    `_centre`, `_v`, `_certified`), its generator `_rng`, and sets `alpha`, `alpha_v`, `_checked`.
    """

    def _linear_levels(self, idx: np.ndarray) -> np.ndarray:
        """Per index: the largest level with `Phi_s` in the state box, `kappa_s(Phi_s)` in the input box."""
        d = self.design
        out = np.empty(idx.size)
        for j, s in enumerate(idx):
            P_inv = np.linalg.inv(self._P[s])
            spread_x = np.sqrt(np.diag(P_inv))
            room_x = np.maximum(np.minimum(d.x_upper - self._centre[s], self._centre[s] - d.x_lower), 0.0)
            K = self._K[s]
            spread_u = np.sqrt(np.einsum("ij,jk,ik->i", K, P_inv, K))
            room_u = np.maximum(np.minimum(d.u_upper - self._v[s], self._v[s] - d.u_lower), 0.0)
            level = float(np.min((room_x / spread_x) ** 2))
            nz = spread_u > 0
            if np.any(nz):
                level = min(level, float(np.min((room_u[nz] / spread_u[nz]) ** 2)))
            out[j] = level
        return out

    def _evaluate(
        self, idx: np.ndarray, Z: np.ndarray, level: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At `x = c_s + P_s^-1/2 z sqrt(level)`: `V_{s+1}(F(x, kappa_s(x)))`, `V_s(x)` and `L^c_s`."""
        d = self.design
        dX = np.einsum("nij,jn->in", self._P_is[idx], Z) * math.sqrt(level)
        dU = np.einsum("nij,jn->in", self._K[idx], dX)
        X_next = d.step_batch(self._centre[idx].T + dX, self._v[idx].T + dU)
        dX_next = X_next - self._centre[idx + 1].T
        v_next = np.einsum("in,nij,jn->n", dX_next, self._P[idx + 1], dX_next)
        v_now = np.einsum("in,nij,jn->n", dX, self._P[idx], dX)
        stage = np.einsum("in,ij,jn->n", dX, d.Q, dX) + np.einsum("in,ij,jn->n", dU, d.R, dU)
        return np.where(np.isfinite(v_next), v_next, np.inf), v_now, stage

    def _violation(self, idx: np.ndarray, Z: np.ndarray, level: float) -> np.ndarray:
        """Relative violation of the decrease (`> 0`: violated) at the samples."""
        v_next, v_now, stage = self._evaluate(idx, Z, level)
        ratio = (v_next - v_now + stage - 1e-12 * level) / np.maximum(stage, 1e-300)
        return np.where(np.isfinite(ratio), ratio, np.inf)

    def _samples(self, idx_pool: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
        """`count` seeded pairs: an index of `idx_pool` and a direction (half on the sphere, half inside)."""
        nx, rng = self.design.nx, self._rng
        idx = idx_pool[rng.integers(0, idx_pool.size, count)]
        Z = rng.standard_normal((nx, count))
        Z /= np.linalg.norm(Z, axis=0, keepdims=True)
        radii = np.ones(count)
        radii[count // 2 :] = rng.uniform(size=count - count // 2) ** (1.0 / nx)
        return idx, Z * radii

    def _climb(self, score, idx: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hill climb on the unit sphere from the worst samples of `score(idx, Z)`, each index kept.

        Returns:
            The best indices, directions and scores found (`_CLIMB_STARTS` of each).
        """
        nx, rng = self.design.nx, self._rng
        dirs = Z / np.linalg.norm(Z, axis=0, keepdims=True)
        first = score(idx, dirs)
        order = np.argsort(first)[::-1][:_CLIMB_STARTS]
        best_idx, best, best_score = idx[order], dirs[:, order], first[order]
        k = best.shape[1]
        for it in range(_CLIMB_STEPS):
            sigma = _CLIMB_SIGMA[0] * (_CLIMB_SIGMA[1] / _CLIMB_SIGMA[0]) ** (it / (_CLIMB_STEPS - 1))
            cand = np.repeat(best, _CLIMB_PROPOSALS, axis=1) + sigma * rng.standard_normal(
                (nx, k * _CLIMB_PROPOSALS)
            )
            cand /= np.linalg.norm(cand, axis=0, keepdims=True)
            cand_idx = np.repeat(best_idx, _CLIMB_PROPOSALS)
            cand_score = score(cand_idx, cand).reshape(k, _CLIMB_PROPOSALS)
            pick = np.argmax(cand_score, axis=1)
            top = cand_score[np.arange(k), pick]
            better = top > best_score
            cols = np.arange(k) * _CLIMB_PROPOSALS + pick
            best[:, better] = cand[:, cols[better]]
            best_score[better] = top[better]
        return best_idx, best, best_score

    def _design_levels(self, span: int) -> None:
        """`alpha` and `alpha_v` over the indices `0 .. span-1` (step 4 of `etmpc_gym.mpc.tracking`)."""
        d = self.design
        pool = np.flatnonzero(self._certified[:span])
        if pool.size == 0:
            warn(
                f"no index of the reference's first {span} steps has its centre inside the OCP's last state "
                "and input boxes (the reference leaves the region the OCP's tightening keeps the plan in): "
                "no terminal set moves with it, every index is uncertified",
                DesignWarning,
            )
            self.alpha = self.alpha_v = _EMPTY_LEVEL
            self._checked = span
            return
        upper = float(self._linear_levels(pool).min())
        idx, Z = self._samples(pool, d.samples)
        alpha = upper
        for _ in range(_CLIMB_ROUNDS):

            def feasible(level: float, idx: np.ndarray = idx, Z: np.ndarray = Z) -> bool:
                return bool(np.all(self._violation(idx, Z, level) <= 0))

            alpha = min(
                upper,
                d.backoff
                * largest_level(
                    feasible,
                    upper / d.backoff,
                    "the moving terminal set's decrease fails",
                    "increase `inflation` or check the reference",
                ),
            )
            half = Z.shape[1] // 2 + 1
            found_idx, found, found_score = self._climb(
                lambda i, z, level=alpha: self._violation(i, z, level), idx[:half], Z[:, :half]
            )
            bad = found_score > 0
            if not np.any(bad):
                break
            idx, Z = np.concatenate([idx, found_idx[bad]]), np.concatenate([Z, found[:, bad]], axis=1)
        else:
            warn(
                f"the moving terminal set's decrease check still finds violations after {_CLIMB_ROUNDS} "
                f"rounds; alpha={alpha:.4g} may be too large",
                DesignWarning,
            )
        # alpha_v: fresh samples of the Phi_s and a climb of V_{s+1} after one step.
        idx_v, Z_v = self._samples(pool, d.samples)
        v_next = self._evaluate(idx_v, Z_v, alpha)[0]
        climbed = self._climb(lambda i, z: self._evaluate(i, z, alpha)[0], idx_v, Z_v)[2]
        v_max = float(max(v_next.max(), climbed.max()))
        decay = min(
            float(
                np.linalg.eigvalsh(
                    self._P_is[s] @ (d.Q + self._K[s].T @ d.R @ self._K[s]) @ self._P_is[s]
                ).min()
            )
            for s in pool
        )
        cap = (1 - min(decay, 1.0)) * alpha
        if not (math.isfinite(v_max) and v_max < alpha):
            warn(
                f"the sampled largest V_(s+1) after one step ({v_max:.4g}) is not below alpha ({alpha:.4g}): "
                "alpha_v set to alpha, the moving set is not invariant",
                DesignWarning,
            )
            alpha_v = alpha
        else:
            alpha_v = min(v_max + d.alpha_v_gap * (alpha - v_max), cap)
        self.alpha, self.alpha_v = float(alpha), float(alpha_v if alpha_v > 0 else alpha)
        self._checked = span
        self._certified[:span] &= self._linear_levels(np.arange(span)) >= self.alpha * (1 - 1e-12)

    def _verify(self, start: int, stop: int) -> None:
        """Check the indices `start .. stop-1` at the design's levels on fresh samples (no hill climb)."""
        d = self.design
        idx = np.arange(start, stop)
        if self.alpha == _EMPTY_LEVEL:  # no level was designed: nothing is certified
            self._certified[idx] = False
            self._checked = stop
            return
        ok = self._certified[idx] & (self._linear_levels(idx) >= self.alpha * (1 - 1e-12))
        pool = idx[ok]
        if pool.size:
            per = max(d.samples // 4, 2)
            sample_idx = np.repeat(pool, per)
            Z = self._samples(pool, sample_idx.size)[1]
            v_next = self._evaluate(sample_idx, Z, self.alpha)[0]
            bad_decrease = self._violation(sample_idx, Z, self.alpha) > 0
            bad = bad_decrease | (v_next > self.alpha_v)
            failed = np.unique(sample_idx[bad])
            if failed.size:
                ok[np.isin(idx, failed)] = False
                if not self._warned:
                    self._warned = True
                    warn(
                        f"the moving terminal set fails its check at {failed.size} index(es) from "
                        f"{failed[0]} on (beyond the design span): those have no terminal set",
                        DesignWarning,
                    )
        self._certified[idx] = ok
        self._checked = stop
