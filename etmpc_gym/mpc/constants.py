"""The constants of the robust NMPC and of the triggering rules (`Constants`) and their formulas.

The paper takes as given the Lipschitz constants `L_f` / `L_fd` of the dynamics in `x`, `L_F` / `L_c` of
the stage cost, `L_E` / `L_V` of the terminal cost, and `alpha`, `omega` with `L(x, u) >= alpha
||x||^omega`. For a manipulator none has a closed form: `etmpc_gym.mpc.estimation.estimate_constants`
estimates them from the model (estimates, not certified bounds; its docstring says how each is obtained).
`Constants` holds them and the formulas built on them: the tightening radii, `L_Z`, the continuous error
bounds `gamma` and `mu`, and the robust-feasibility bounds.

`L^N` can overflow for large `L` and `N`: every method catches the overflow and returns `inf` (tightening
radii, `L_Z`, `gamma`, `mu`) or `0.0` (robust bounds) instead of raising.

`cached_constants` stores the constants as JSON under `$ETMPC_GYM_CACHE/constants/<sha256>.json` (default
`~/.cache/etmpc_gym`, through `etmpc_gym.cache`), keyed by the caller's description of everything the
estimate depends on.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from etmpc_gym.cache import cached_json, section
from etmpc_gym.cache_keys import canonical
from etmpc_gym.mpc.terminal import TerminalIngredients

__all__ = [
    "CONSTANTS_FORMAT",
    "ESTIMATION_REGIONS",
    "Constants",
    "cached_constants",
    "constants_dir",
    "constants_path",
    "geometric_sum",
    "nan_to_none",
]

#: Where `estimate_constants` samples (`region`); the NMPC's own choice is one of
#: `etmpc_gym.mpc.settings.CONSTANTS_REGIONS`, the first two.
ESTIMATION_REGIONS = ("box", "terminal", "samples")
#: Version of the constants' file format; part of their cache key.
CONSTANTS_FORMAT = "etmpc_gym.constants/1"


def _power(L: float, m: float) -> float:
    """`L^m` for `L > 0`, `inf` on overflow."""
    try:
        return math.pow(L, m)
    except OverflowError:
        return math.inf


def geometric_sum(L: float, m: int) -> float:
    """`(L^m - 1) / (L - 1) = sum_{i < m} L^i` (`m` for `L == 1`), accurate near 1, `inf` on overflow.

    Args:
        L: Ratio, > 0.
        m: Number of terms, >= 0.

    Raises:
        ValueError: If `L <= 0` or `m < 0`.
    """
    if not L > 0:
        raise ValueError(f"L must be > 0, got {L}")
    if m < 0:
        raise ValueError(f"m must be >= 0, got {m}")
    if m == 0:
        return 0.0
    if L == 1.0:
        return float(m)
    try:
        return math.expm1(m * math.log(L)) / (L - 1.0)
    except OverflowError:
        return math.inf


def _positive(value: float, name: str, *, allow_nan: bool = False) -> float:
    value = float(value)
    if allow_nan and math.isnan(value):
        return value
    if not (math.isfinite(value) and value > 0):
        extra = " (or nan when not estimated)" if allow_nan else ""
        raise ValueError(f"{name} must be finite and > 0{extra}, got {value}")
    return value


def integer(value, name: str, minimum: int) -> int:
    """`value` as an `int` (not a bool) of at least `minimum`, else a `ValueError` naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True, kw_only=True)
class Constants:
    """Estimated constants of the robust NMPC and the triggering rules (see the module docstring).

    Attributes:
        L_f: Lipschitz constant in `x` of the continuous dynamics `f` (estimate).
        L_fd: Lipschitz constant in `x` of the discrete map `F` (estimate; the paper's `L_fd`, `L`).
        L_c: Lipschitz constant in `x` of the stage cost (discrete time).
        L_F: The same for continuous time (the same cost, so `L_F == L_c`).
        L_V: Lipschitz constant of the discrete terminal cost `V` on `Phi` (exact).
        L_E: Lipschitz constant of the continuous terminal cost `E` on its set (exact), `nan` when no
            continuous terminal ingredients were given.
        alpha_cost: The `alpha` of `L(x, u) >= alpha ||x - x_g||^omega` used by rule (24): `lambda_min(Q)`.
        lambda_min_Q: `lambda_min(Q)` (used by rule (19) for `L_Q`).
        lambda_min_QR: `lambda_min(blockdiag(Q, R))`, the constant of the paper's joint `(x, u)` bound.
        safety_factor: Factor (>= 1) applied to the sampled maxima.
        samples: Number of samples used.
        region: `"box"`, `"terminal"` or `"samples"`.
        method: Human-readable description of how each constant was obtained.
        omega: Exponent of the cost bound (2 for a quadratic cost).
    """

    L_f: float
    L_fd: float
    L_c: float
    L_F: float
    L_V: float
    L_E: float
    alpha_cost: float
    lambda_min_Q: float
    lambda_min_QR: float
    safety_factor: float
    samples: int
    region: str
    method: str
    omega: float = 2.0

    def __post_init__(self) -> None:
        for name in ("L_f", "L_fd", "L_c", "L_F", "L_V", "alpha_cost", "lambda_min_Q", "lambda_min_QR"):
            object.__setattr__(self, name, _positive(getattr(self, name), name))
        object.__setattr__(self, "L_E", _positive(self.L_E, "L_E", allow_nan=True))
        factor = float(self.safety_factor)
        if not (math.isfinite(factor) and factor >= 1):
            raise ValueError(f"safety_factor must be finite and >= 1, got {self.safety_factor}")
        object.__setattr__(self, "safety_factor", factor)
        object.__setattr__(self, "samples", integer(self.samples, "samples", 1))
        if self.region not in ESTIMATION_REGIONS:
            raise ValueError(f"region must be one of {ESTIMATION_REGIONS}, got {self.region!r}")
        if not isinstance(self.method, str):
            raise ValueError(f"method must be a string, got {type(self.method).__name__}")
        omega = float(self.omega)
        if not (math.isfinite(omega) and omega >= 1):
            raise ValueError(f"omega must be finite and >= 1, got {self.omega}")
        object.__setattr__(self, "omega", omega)

    # -- discrete time -------------------------------------------------------------------------------------

    def tightening_radii(self, gamma_d: float, N: int) -> np.ndarray:
        """Radii `r_j = gamma_d (L^j - 1) / (L - 1)`, `j = 0..N`, with `L = L_fd` (`gamma_d j` if `L == 1`).

        The derived form of docs/theory.md: `r_0 = 0`, `r_1 = gamma_d` (the paper prints `L^(j-1)`, which is 0
        at `j = 1`). `X_j` is the state box shrunk by `r_j` on every bound. Entries overflow to `inf`.

        Args:
            gamma_d: Disturbance bound `||w_k|| <= gamma_d`, >= 0.
            N: Horizon (steps), >= 1.

        Returns:
            Array `(N + 1,)`.

        Raises:
            ValueError: If `gamma_d < 0` (or not finite) or `N < 1`.
        """
        gamma_d = _nonnegative(gamma_d, "gamma_d")
        N = integer(N, "N", 1)
        radii = np.array([gamma_d * geometric_sum(self.L_fd, j) if gamma_d else 0.0 for j in range(N + 1)])
        return radii

    def L_Z(self, j: int, N: int) -> float:
        """`L_Zj = L_V L^((N-1)-j) + L_c (L^((N-1)-j) - 1) / (L - 1)`, `L = L_fd`, `j in [0, N-1]`.

        The paper prints the numerator as `L^((N-1)-j-1)`; read as the geometric sum (docs/theory.md).
        `inf` on overflow.

        Raises:
            ValueError: If `N < 1` or `j` is outside `[0, N-1]`.
        """
        N = integer(N, "N", 1)
        j = integer(j, "j", 0)
        if j > N - 1:
            raise ValueError(f"j must be in [0, N-1] = [0, {N - 1}], got {j}")
        m = (N - 1) - j
        return self.L_V * _power(self.L_fd, m) + self.L_c * geometric_sum(self.L_fd, m)

    def robust_bound_discrete(self, terminal: TerminalIngredients, N: int) -> float:
        """Largest `gamma_d` for robust feasibility: `(alpha - alpha_v) / (L_V L_fd^(N-1))`.

        The paper (Section IV, following Limon et al.) states no discrete bound explicitly; this is the
        condition of Limon et al.'s constraint-tightening robust MPC: the disturbance propagated over the
        `N-1` predicted steps, `L_fd^(N-1) gamma_d`, must not move `V` by more than the gap between `Phi`
        and `X_f`. `L_V` is taken from `terminal` (`2 sqrt(alpha lambda_max(P))`, the value of `L_V` when
        `terminal` is the one the constants were estimated with). Returns `0.0` if `L_fd^(N-1)` overflows.

        Raises:
            ValueError: If `terminal` is not discrete or `N < 1`.
        """
        if not isinstance(terminal, TerminalIngredients) or terminal.time_model != "discrete":
            raise ValueError("terminal must be TerminalIngredients with time_model='discrete'")
        N = integer(N, "N", 1)
        denominator = terminal.lipschitz * _power(self.L_fd, N - 1)
        return 0.0 if math.isinf(denominator) else (terminal.alpha - terminal.alpha_v) / denominator

    # -- continuous time -----------------------------------------------------------------------------------

    def gamma(self, s: float | np.ndarray, gamma_sup: float) -> float | np.ndarray:
        """Error bound (5): `gamma(s) = (gamma_sup / L_f) (exp(L_f s) - 1)`, `inf` on overflow.

        Args:
            s: Time since the last solve (>= 0), scalar or array.
            gamma_sup: Disturbance bound `||w(t)|| <= gamma_sup`, >= 0.
        """
        s_arr, gamma_sup = _times(s), _nonnegative(gamma_sup, "gamma_sup")
        if gamma_sup == 0:  # no disturbance, no error: not 0 * inf where exp overflows
            out = np.zeros_like(s_arr)
        else:
            with np.errstate(over="ignore"):
                out = (gamma_sup / self.L_f) * np.expm1(self.L_f * s_arr)
        return float(out) if np.ndim(s) == 0 else out

    def mu(self, s: float | np.ndarray, gamma_sup: float) -> float | np.ndarray:
        """`mu(s) = integral_0^s gamma = (gamma_sup / L_f) ((exp(L_f s) - 1) / L_f - s)` (derived form).

        docs/theory.md: the paper prints a form depending on absolute time; this is the integral of (5). A
        Taylor series is used for `L_f s < 1e-3` (the closed form cancels). `inf` on overflow.
        """
        s_arr, gamma_sup = _times(s), _nonnegative(gamma_sup, "gamma_sup")
        if gamma_sup == 0:  # no disturbance, no error: not 0 * inf where exp overflows
            out = np.zeros_like(s_arr)
            return float(out) if np.ndim(s) == 0 else out
        z = self.L_f * s_arr
        with np.errstate(over="ignore", invalid="ignore"):
            closed = (np.expm1(z) - z) / self.L_f**2
            series = (z**2 / 2 + z**3 / 6 + z**4 / 24 + z**5 / 120) / self.L_f**2
        out = gamma_sup * np.where(z < 1e-3, series, closed)
        return float(out) if np.ndim(s) == 0 else out

    def robust_bound_continuous(self, terminal: TerminalIngredients, T_p: float) -> float:
        """Largest `gamma_sup` for robust feasibility: `(alpha_E - alpha_Ef) L_f / (L_E (exp(L_f T_p) - 1))`.

        `L_E` is taken from `terminal` (`2 sqrt(alpha_E lambda_max(P))`). Returns `0.0` on overflow.

        Raises:
            ValueError: If `terminal` is not continuous or `T_p <= 0`.
        """
        if not isinstance(terminal, TerminalIngredients) or terminal.time_model != "continuous":
            raise ValueError("terminal must be TerminalIngredients with time_model='continuous'")
        T_p = float(T_p)
        if not (math.isfinite(T_p) and T_p > 0):
            raise ValueError(f"T_p must be finite and > 0, got {T_p}")
        try:
            growth = math.expm1(self.L_f * T_p)
        except OverflowError:
            return 0.0
        return (terminal.alpha - terminal.alpha_v) * self.L_f / (terminal.lipschitz * growth)

    # -- serialisation -------------------------------------------------------------------------------------

    def to_dict(self, *, json_safe: bool = False) -> dict:
        """Plain-data form, inverse of `from_dict`.

        Args:
            json_safe: Write `nan` (`L_E` when not estimated) as `None`, so that `json.dumps(...,
                allow_nan=False)` gives valid JSON; `from_dict` reads `None` back as `nan`.
        """
        data = asdict(self)
        return nan_to_none(data) if json_safe else data

    @classmethod
    def from_dict(cls, data: Mapping) -> Constants:
        """Rebuild from `to_dict` output (validated; unknown keys rejected)."""
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown Constants fields {sorted(unknown)}")
        values = dict(data)
        if values.get("L_E", 0.0) is None:
            values["L_E"] = math.nan
        return cls(**values)


def _nonnegative(value: float, name: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value}")
    return value


def _times(s: float | np.ndarray) -> np.ndarray:
    s_arr = np.asarray(s, dtype=float)
    if not np.all(np.isfinite(s_arr)) or np.any(s_arr < 0):
        raise ValueError(f"s must be finite and >= 0, got {s}")
    return s_arr


# ---------------------------------------------------------------------------------------------------------
# The disk cache
# ---------------------------------------------------------------------------------------------------------


def constants_dir() -> Path:
    """`$ETMPC_GYM_CACHE/constants` (default `~/.cache/etmpc_gym/constants`), created 0700 and checked."""
    return section("constants")


def _constants_key_text(key_parts: Mapping) -> str:
    if not isinstance(key_parts, Mapping):
        raise ValueError(f"key_parts must be a mapping, got {type(key_parts).__name__}")
    payload = {"format": CONSTANTS_FORMAT, "key": canonical(key_parts)}
    return json.dumps(payload, sort_keys=True, separators=(",", ":"))


def constants_path(key_parts: Mapping) -> Path:
    """The file of the constants for `key_parts`: `constants_dir() / (sha256(key JSON) + ".json")`."""
    digest = hashlib.sha256(_constants_key_text(key_parts).encode()).hexdigest()
    return constants_dir() / f"{digest}.json"


def cached_constants(key_parts: Mapping, compute: Callable[[], Constants]) -> Constants:
    """Load the constants for `key_parts` from the disk cache, or compute and store them.

    The key is the canonical JSON (sorted keys, arrays as lists, `canonical`) of
    `key_parts` plus `CONSTANTS_FORMAT`; the caller puts everything the estimate depends on in it (the NMPC
    puts the whole model content, `etmpc_gym.cache_keys.model_content`: every inertia, placement and limit,
    and the gravity; the limits, `dt`, `Q`, `R`, region, samples, safety factor, seed). The entry is
    read only after it matches its integrity record; a missing record, a damaged, corrupt or
    mismatching file is deleted and recomputed with a `CacheWarning`. The write is atomic (temporary
    file, fsync, `os.replace`, then the record); a failed write only warns.

    Args:
        key_parts: JSON-like description of the inputs.
        compute: Called without arguments on a cache miss; must return `Constants`.

    Returns:
        The cached or freshly computed constants.

    Raises:
        ValueError: If `key_parts` is not JSON-like or `compute` does not return `Constants`.
    """
    key = json.loads(_constants_key_text(key_parts))["key"]

    def checked() -> Constants:
        constants = compute()
        if not isinstance(constants, Constants):
            raise ValueError(f"compute must return Constants, got {type(constants).__name__}")
        return constants

    return cached_json(
        lambda: constants_path(key_parts),
        "constants",
        {"format": CONSTANTS_FORMAT, "key": key},
        "constants",
        Constants.from_dict,
        checked,
        lambda constants: constants.to_dict(json_safe=True),
    )


def nan_to_none(data: dict) -> dict:
    """`nan` values (`L_E` when not estimated) as `None`, so that the file is valid JSON."""
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in data.items()}
