"""The ancillary feedback of the feedback tube (`etmpc_gym.mpc.tube`) and its entry in the disk cache.

`AncillaryFeedback` is a designed feedback: its metric `P`, target error dynamics `A*`, contraction rate,
the tube radii and the per-step tightenings they give, and the gains `K(z, v)` along a plan
(`gain_function`, compiled from the RK4 map). `cached_ancillary` keeps a design on disk (the `ancillary`
section of `etmpc_gym.cache`), keyed by the serialised RK4 map and every argument of the design.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.cache import cached_json, section, verified, write_atomic
from etmpc_gym.cache_keys import canonical, content_key

__all__ = [
    "CACHE_FORMAT",
    "AncillaryFeedback",
    "ancillary_cache_path",
    "cached_ancillary",
    "cached_failure",
    "gain_function",
]


@dataclass(frozen=True, eq=False)
class AncillaryFeedback:
    """The ancillary feedback, its incremental Lyapunov function and the tube it gives.

    Attributes:
        P: Metric of the incremental Lyapunov function `||x - z||_P`, `(nx, nx)`.
        A_star: Target error dynamics `(nx, nx)`.
        rho: Contraction rate used, `< 1`: the worst rate found (`rho_found`) with the safety factor
            applied to its margin, on the tube of the radius this rate gives (a fixed point); with
            `certificate == "certified"` a proven upper bound of the supremum over the design region.
        rho_sampled: The sampled maximum alone (its gap to `rho` is `rate_gap`).
        disturbance_gain: `sqrt(lambda_max(E' P E))`: `||E w||_P <= disturbance_gain ||w||`.
        state_spread: `sqrt(diag(P^-1))`: the largest change of each state coordinate over `||e||_P <= 1`.
        input_spread: Largest `||K_i(z, v) P^-1/2||` found over `X_R x U_R` (samples raised by the
            worst-case ascent; a proven bound when certified): the largest feedback torque of joint `i`
            over `||e||_P <= 1`.
        u_lo: Lower corner of the input region `U_R`.
        u_hi: Upper corner of `U_R`.
        omega: Natural frequency of the target error dynamics (rad/s).
        zeta: Its damping ratio.
        x_lo: Lower corner of the state region `X_R` (the plan is kept inside it).
        x_hi: Upper corner of `X_R`.
        rho_found: The worst rate found before the safety factor (sampled, then raised by the ascent).
        input_spread_sampled: The sampled maximum of the input spread alone.
        tube_radius: The `P`-norm radius of the tube the rate was evaluated on.
        certificate: How far the rate and the spread can be trusted: `"certified"` (an upper bound
            proven over cells covering the region, `etmpc_gym.mpc.tube_certify`), `"falsified"` (the
            worst value a many-start worst-case ascent found: an estimate no local search beat) or
            `"sampled"` (the maximum of the samples alone).
        metric: `"identity"` or `"inertia"` (`etmpc_gym.mpc.tube_search`), `"given"` for a given `S`.
        choice: The searched or given knobs, `{"omega": ..., "position_margin": ..., ...}`.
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
    x_lo: np.ndarray | None = None
    x_hi: np.ndarray | None = None
    rho_found: float = math.nan
    input_spread_sampled: np.ndarray | None = None
    tube_radius: float = 0.0
    certificate: str = "sampled"
    metric: str = "identity"
    choice: dict | None = None

    @property
    def rate_gap(self) -> float:
        """`rho - rho_sampled`: how much the worst case (and the safety factor) added to the samples."""
        return self.rho - self.rho_sampled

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

    def gains(self, z: np.ndarray, v: np.ndarray, jacobians: Any = None) -> np.ndarray:
        """`K(z_l, v_l)` for a plan's states `(n, nx)` and inputs `(n, nu)`: `(n, nu, nx)`.

        With `jacobians` (`etmpc_gym.mpc.tube_jacobian.analytic_jacobians` of the same map, which checked
        them against it) `A` and `B` come from Pinocchio's analytical derivatives and the gain is solved
        in numpy, equal to the CasADi function's to rounding: on a 6-DoF arm about 10x faster than the
        virtual machine's evaluation of the symbolic Jacobians.
        """
        z, v = np.atleast_2d(z), np.atleast_2d(v)
        n = v.shape[0]
        if jacobians is not None:
            A, B = jacobians(np.ascontiguousarray(z[:n], dtype=float), np.ascontiguousarray(v, dtype=float))
            BtP = np.transpose(B, (0, 2, 1)) @ self.P
            return -np.linalg.solve(BtP @ B, BtP @ (A - self.A_star))
        mapped = self._mapped_gain(n)
        np.copyto(mapped.inputs["z"], np.ascontiguousarray(z[:n], dtype=float).ravel())
        np.copyto(mapped.inputs["v"], np.ascontiguousarray(v, dtype=float).ravel())
        mapped()
        nu = v.shape[1]
        out = mapped.outputs["K"].reshape(-1, nu).T  # the (nu, n nx) matrix, stored column-major
        return out.reshape(nu, n, -1).transpose(1, 0, 2).copy()  # not a view of the next call's buffer

    def _mapped_gain(self, n: int) -> Any:
        """The gain mapped over `n` points, compiled (cached on disk) and called through its buffers.

        Built once per `n` (a plan's length) and kept on the design: rebuilding the map and evaluating
        it in CasADi's virtual machine cost about as much as a warm solve of the 2-link arm.
        """
        from etmpc_gym.mpc.compiled import BufferedFunction, compiled_function

        maps = self.__dict__.setdefault("_mapped", {})  # a cache beside the frozen fields
        if n not in maps:
            maps[n] = BufferedFunction(compiled_function(self._gain.map(n)))
        return maps[n]

    @property
    def gain_instructions(self) -> int:
        """The size of the gain's CasADi function (instructions of its virtual machine)."""
        return int(self._gain.n_instructions())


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
CACHE_FORMAT = "etmpc_gym.ancillary/2"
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
    "x_lo",
    "x_hi",
    "rho_found",
    "input_spread_sampled",
    "tube_radius",
    "certificate",
    "metric",
    "choice",
)


def ancillary_cache_path(key_parts: Mapping[str, Any]) -> Path:
    """The cache entry of the design for `key_parts`: `$ETMPC_GYM_CACHE/ancillary/<content key>.json`."""
    return section("ancillary") / f"{content_key(CACHE_FORMAT, key_parts)}.json"


def _from_record(data: Mapping[str, Any], F: ca.Function) -> AncillaryFeedback:
    values = {name: data[name] for name in _STORED}
    texts = {k: str(values.pop(k)) for k in ("certificate", "metric")}
    choice = values.pop("choice")
    if not isinstance(choice, dict):
        raise ValueError("the stored design's choice is not a mapping")
    arrays = {k: np.array(v, dtype=float) for k, v in values.items() if isinstance(v, list)}
    scalars = {k: float(v) for k, v in values.items() if not isinstance(v, list)}
    nx = F.size1_in(0)
    if arrays["P"].shape != (nx, nx) or arrays["A_star"].shape != (nx, nx) or len(scalars) != 7:
        raise ValueError("the stored design does not fit the map's dimensions")
    gain = gain_function(F, arrays["P"], arrays["A_star"])
    return AncillaryFeedback(**arrays, **scalars, **texts, choice=choice, _gain=gain)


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


def cached_failure(
    key_parts: Mapping[str, Any], attempt: Callable[[], AncillaryFeedback]
) -> AncillaryFeedback:
    """`attempt()`, remembering on disk that it raised a `ValueError` for `key_parts` (a failed search).

    A search that finds no contracting design costs as much as one that finds one; its message is stored
    under the content key of `key_parts` (an integrity-checked entry of the `ancillary` section) and raised
    again without searching. A cache that cannot be used only costs the memory of the failure.

    Raises:
        ValueError: The stored or fresh failure of `attempt`.
    """
    header = {"format": CACHE_FORMAT, "key": canonical({**key_parts, "outcome": "no design"})}
    try:
        path = ancillary_cache_path({**key_parts, "outcome": "no design"})
    except OSError:
        return attempt()
    if verified(path, "ancillary design failure", stacklevel=3):
        try:
            data = json.loads(path.read_text())
            stored = str(data["error"]) if all(data.get(k) == v for k, v in header.items()) else None
        except (OSError, ValueError, KeyError, TypeError):
            stored = None
        if stored is not None:
            raise ValueError(stored)
    try:
        return attempt()
    except ValueError as err:
        with contextlib.suppress(OSError):
            write_atomic(path, json.dumps({**header, "error": str(err)}).encode())
        raise
