"""The ancillary feedback of the feedback tube (`etmpc_gym.mpc.tube`) and its entry in the disk cache.

`AncillaryFeedback` is a designed feedback: its metric `P`, target error dynamics `A*`, contraction rate,
the tube radii and the per-step tightenings they give, and the gains `K(z, v)` along a plan
(`gain_function`, compiled from the RK4 map). `cached_ancillary` keeps a design on disk (the `ancillary`
section of `etmpc_gym.cache`), keyed by the serialised RK4 map and every argument of the design.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.cache import cached_json, section
from etmpc_gym.cache_keys import canonical, content_key

__all__ = [
    "CACHE_FORMAT",
    "AncillaryFeedback",
    "ancillary_cache_path",
    "cached_ancillary",
    "gain_function",
]


@dataclass(frozen=True, eq=False)
class AncillaryFeedback:
    """The ancillary feedback, its incremental Lyapunov function and the tube it gives.

    Attributes:
        P: Metric of the incremental Lyapunov function `||x - z||_P`, `(nx, nx)`.
        A_star: Target error dynamics `(nx, nx)`.
        rho: Contraction rate used (sampled maximum with the safety factor applied to its margin), `< 1`.
        rho_sampled: The sampled maximum itself.
        disturbance_gain: `sqrt(lambda_max(E' P E))`: `||E w||_P <= disturbance_gain ||w||`.
        state_spread: `sqrt(diag(P^-1))`: the largest change of each state coordinate over `||e||_P <= 1`.
        input_spread: Largest `||K_i(z, v) P^-1/2||` over the samples: the largest feedback torque of
            joint `i` over `||e||_P <= 1` (estimate).
        u_lo: Lower corner of the input region `U_R`.
        u_hi: Upper corner of `U_R`.
        omega: Natural frequency of the target error dynamics (rad/s).
        zeta: Its damping ratio.
    """

    P: np.ndarray
    A_star: np.ndarray
    rho: float
    rho_sampled: float
    disturbance_gain: float
    state_spread: np.ndarray
    input_spread: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    omega: float
    zeta: float
    _gain: ca.Function

    def radii(self, gamma_d: float, N: int) -> np.ndarray:
        """`P`-norm tube radii `r_j = c_w (1 - rho^j)/(1 - rho)`, `c_w = disturbance_gain gamma_d`, j <= N."""
        j = np.arange(N + 1)
        return self.disturbance_gain * gamma_d * (1.0 - self.rho**j) / (1.0 - self.rho)

    def radius_limit(self, gamma_d: float) -> float:
        """`sup_j r_j = c_w / (1 - rho)`: the tube's radius for every horizon."""
        return self.disturbance_gain * gamma_d / (1.0 - self.rho)

    def state_tightening(self, gamma_d: float, N: int) -> np.ndarray:
        """Per-coordinate shrink of `X` at each step, `(N + 1, nx)`: `r_j sqrt((P^-1)_ii)` (exact)."""
        return np.outer(self.radii(gamma_d, N), self.state_spread)

    def input_tightening(self, gamma_d: float, N: int) -> np.ndarray:
        """Per-joint shrink of `U_R` at each step, `(N + 1, nu)`: `r_j max ||K_i P^-1/2||`."""
        return np.outer(self.radii(gamma_d, N), self.input_spread)

    def gains(self, z: np.ndarray, v: np.ndarray) -> np.ndarray:
        """`K(z_l, v_l)` for a plan's states `(n, nx)` and inputs `(n, nu)`: `(n, nu, nx)`."""
        z, v = np.atleast_2d(z), np.atleast_2d(v)
        n = v.shape[0]
        out = np.array(self._gain.map(n)(z[:n].T, v.T))
        nu = v.shape[1]
        return out.reshape(nu, n, -1).transpose(1, 0, 2)


def gain_function(F: ca.Function, P: np.ndarray, A_star: np.ndarray) -> ca.Function:
    """The gain `K(z, v) = -(B' P B)^-1 B' P (A - A*)`, `A`, `B` the Jacobians of `F` at `(z, v)`."""
    nx, nu = F.size1_in(0), F.size1_in(1)
    z, v = ca.SX.sym("z", nx), ca.SX.sym("v", nu)
    x_next = F(z, v)
    A, B = ca.jacobian(x_next, z), ca.jacobian(x_next, v)
    BtP = ca.mtimes(B.T, ca.DM(P))
    K = -ca.solve(ca.mtimes(BtP, B), ca.mtimes(BtP, A - ca.DM(A_star)))
    return ca.Function("ancillary_gain", [z, v], [K], ["z", "v"], ["K"])


#: Version of the cached design's file format; part of the key.
CACHE_FORMAT = "etmpc_gym.ancillary/1"
#: The design's arrays and numbers stored in the cache (the gain function is rebuilt from `F`, `P`, `A*`).
_STORED = (
    "P",
    "A_star",
    "rho",
    "rho_sampled",
    "disturbance_gain",
    "state_spread",
    "input_spread",
    "u_lo",
    "u_hi",
    "omega",
    "zeta",
)


def ancillary_cache_path(key_parts: Mapping[str, Any]) -> Path:
    """The cache entry of the design for `key_parts`: `$ETMPC_GYM_CACHE/ancillary/<content key>.json`."""
    return section("ancillary") / f"{content_key(CACHE_FORMAT, key_parts)}.json"


def _from_record(data: Mapping[str, Any], F: ca.Function) -> AncillaryFeedback:
    values = {name: data[name] for name in _STORED}
    arrays = {k: np.array(v, dtype=float) for k, v in values.items() if isinstance(v, list)}
    scalars = {k: float(v) for k, v in values.items() if not isinstance(v, list)}
    nx = F.size1_in(0)
    if arrays["P"].shape != (nx, nx) or arrays["A_star"].shape != (nx, nx) or len(scalars) != 5:
        raise ValueError("the stored design does not fit the map's dimensions")
    gain = gain_function(F, arrays["P"], arrays["A_star"])
    return AncillaryFeedback(**arrays, **scalars, _gain=gain)


def cached_ancillary(
    key_parts: Mapping[str, Any], compute: Callable[[], AncillaryFeedback], F: ca.Function
) -> AncillaryFeedback:
    """Load the design for `key_parts` from the disk cache, or compute and store it.

    The entry (JSON, under the `ancillary` section of `etmpc_gym.cache`, named by the content key of
    `key_parts` and `CACHE_FORMAT`) is read only after it matches its integrity record
    (`etmpc_gym.cache.verified`); an entry that is damaged, unreadable or stored for another key is
    deleted and recomputed with a `CacheWarning`. The write is atomic; a failed write only warns. The
    gain function is not stored: it is rebuilt from `F` and the stored `P` and `A*` (a few tenths of a
    second on a 6-DoF arm, against seconds for the sampled rate).

    Args:
        key_parts: JSON-like description of everything the design depends on.
        compute: Called without arguments on a miss.
        F: The RK4 map the design is for (to rebuild the gain function).

    Returns:
        The cached or freshly computed design.
    """
    return cached_json(
        lambda: ancillary_cache_path(key_parts),
        "ancillary design",
        {"format": CACHE_FORMAT, "key": canonical(key_parts)},
        "design",
        lambda stored: _from_record(stored, F),
        compute,
        lambda design: {name: canonical(getattr(design, name)) for name in _STORED},
    )
