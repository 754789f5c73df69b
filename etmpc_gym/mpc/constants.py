"""The constants of the robust NMPC and of the triggering rules, estimated from the model, and cached.

The paper takes as given the Lipschitz constants `L_f` / `L_fd` of the dynamics in `x`, `L_F` / `L_c` of
the stage cost, `L_E` / `L_V` of the terminal cost, and `alpha`, `omega` with `L(x, u) >= alpha
||x||^omega`. For a manipulator none has a closed form; `estimate_constants` estimates them (they are
estimates, not certified bounds):

- `L_f`, `L_fd`: `safety_factor` times the largest spectral norm of `df/dx` / `dF/dx` over the samples of
  the region (plus the goal). By the mean-value theorem the supremum of the Jacobian norm over a convex set
  is the Lipschitz constant in `x` (Euclidean) on that set; the sampled maximum can only underestimate it,
  hence the factor. `L_fd` is *not* clipped to 1: on the manipulators it is `>= 1` anyway (the RK4 map of a
  frictionless arm has `||dF/dx|| >= 1` near rest, e.g. 1.03 for `two_link` at the goal), and every formula
  below also holds for `L < 1`.
- `L_c` (discrete) `= L_F` (continuous): both time models share the stage cost `L(x, u) = (x - x_g)' Q (x -
  x_g) + (u - u_g)' R (u - u_g)`. The proofs (Limon et al.) compare costs of two state trajectories under
  the same inputs, so the constant needed is the Lipschitz constant in `x` for fixed `u`: `max ||2 Q (x -
  x_g)||` over the region. It is computed exactly where possible: over the vertices of the box `X` (the norm
  of an affine map is convex, so its maximum over a box is at a vertex; enumerated for `nx <= 16`, sampled
  beyond), in closed form `2 sqrt(alpha lambda_max(P^-1/2 Q^2 P^-1/2))` on `Phi`, and as the maximum over
  the given states for `region="samples"` (times `safety_factor` when sampled).
- `L_V`, `L_E`: `max ||grad V|| = 2 sqrt(alpha lambda_max(P))` on `Phi = {V <= alpha}`, exact.
- `alpha_cost = lambda_min(Q)`, `omega = 2`: rule (24) sums only states (`S_j = sigma alpha sum ||x||^omega`)
  and `L(x, u) >= lambda_min(Q) ||x - x_g||^2` for every `u`, so `lambda_min(Q)` is the constant that makes
  the rule's comparison valid. The paper's assumption on `(x, u)` jointly would give the smaller
  `lambda_min(blockdiag(Q, R))`, exposed as `lambda_min_QR`.

Regions (`region`):

- `"box"`: uniform samples of `X x U`, the theory's literal requirement. Very conservative on a manipulator
  (velocity-dependent Coriolis terms and torque-dependent accelerations): e.g. `L_fd ~ 19` for `two_link`
  at `dt = 0.05` and `~ 99` for the UR5, against `~ 1.03` at the goal.
- `"terminal"`: `x` uniform in `Phi` of the discrete terminal ingredients, `u` independently in `h(Phi)` (the
  product set `Phi x h(Phi)`).
- `"samples"`: the given `states` `(n, nx)` and `inputs` `(n, nu)` (e.g. the states a closed loop visits,
  each with a few perturbations around it), used as they are.

`L^N` can overflow for large `L` and `N`: every method catches the overflow and returns `inf` (tightening
radii, `L_Z`, `gamma`, `mu`) or `0.0` (robust bounds) instead of raising.

`etmpc_gym.cache.cached_constants` stores the constants as JSON under
`$ETMPC_GYM_CACHE/constants/<sha256>.json` (default `~/.cache/etmpc_gym`), keyed by the caller's
description of everything the estimate depends on.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

import casadi as ca
import numpy as np

from etmpc_gym.cache import nan_to_none
from etmpc_gym.mpc.levels import inv_sqrt
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.terminal import TerminalIngredients

__all__ = ["ESTIMATION_REGIONS", "Constants", "estimate_constants", "geometric_sum"]

#: Where `estimate_constants` samples (`region`); the NMPC's own choice is one of
#: `etmpc_gym.mpc.settings.CONSTANTS_REGIONS`, the first two.
ESTIMATION_REGIONS = ("box", "terminal", "samples")
# Enumerate the vertices of X for L_c up to this state dimension (2^16 vertices).
_MAX_VERTEX_DIM = 16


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


def _integer(value, name: str, minimum: int) -> int:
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
        object.__setattr__(self, "samples", _integer(self.samples, "samples", 1))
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
        N = _integer(N, "N", 1)
        radii = np.array([gamma_d * geometric_sum(self.L_fd, j) if gamma_d else 0.0 for j in range(N + 1)])
        return radii

    def L_Z(self, j: int, N: int) -> float:
        """`L_Zj = L_V L^((N-1)-j) + L_c (L^((N-1)-j) - 1) / (L - 1)`, `L = L_fd`, `j in [0, N-1]`.

        The paper prints the numerator as `L^((N-1)-j-1)`; read as the geometric sum (docs/theory.md).
        `inf` on overflow.

        Raises:
            ValueError: If `N < 1` or `j` is outside `[0, N-1]`.
        """
        N = _integer(N, "N", 1)
        j = _integer(j, "j", 0)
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
        N = _integer(N, "N", 1)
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
        with np.errstate(over="ignore"):
            out = (gamma_sup / self.L_f) * np.expm1(self.L_f * s_arr)
        if gamma_sup == 0:
            out = np.zeros_like(s_arr)
        return float(out) if np.ndim(s) == 0 else out

    def mu(self, s: float | np.ndarray, gamma_sup: float) -> float | np.ndarray:
        """`mu(s) = integral_0^s gamma = (gamma_sup / L_f) ((exp(L_f s) - 1) / L_f - s)` (derived form).

        docs/theory.md: the paper prints a form depending on absolute time; this is the integral of (5). A
        Taylor series is used for `L_f s < 1e-3` (the closed form cancels). `inf` on overflow.
        """
        s_arr, gamma_sup = _times(s), _nonnegative(gamma_sup, "gamma_sup")
        z = self.L_f * s_arr
        with np.errstate(over="ignore", invalid="ignore"):
            closed = (np.expm1(z) - z) / self.L_f**2
        series = (z**2 / 2 + z**3 / 6 + z**4 / 24 + z**5 / 120) / self.L_f**2
        out = gamma_sup * np.where(z < 1e-3, series, closed)
        if gamma_sup == 0:
            out = np.zeros_like(s_arr)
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


# ----------------------------------------------------------------------------------------------------------
# Estimation
# ----------------------------------------------------------------------------------------------------------


def _jacobian_norms(fun: ca.Function, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Spectral norms of `d fun / dx` at the columns of `X (nx, n)`, `U (nu, n)`."""
    nx, n = X.shape
    sym = ca.SX if fun.is_a("SXFunction") else ca.MX
    x, u = sym.sym("x", nx), sym.sym("u", U.shape[0])
    jac = ca.Function("state_jacobian", [x, u], [ca.jacobian(fun(x, u), x)]).map(n)
    J = np.array(jac(X, U)).reshape(nx, n, nx).transpose(1, 0, 2)
    return np.linalg.norm(J, ord=2, axis=(1, 2))


def _box_vertices_max(Q2: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """`max ||Q2 d||` over the vertices `d` of the box `[lo, hi]` (nx <= _MAX_VERTEX_DIM)."""
    best = 0.0
    corners = np.array(list(itertools.product((0, 1), repeat=lo.size)), dtype=bool)
    D = np.where(corners, hi, lo)
    best = float(np.linalg.norm(D @ Q2.T, axis=1).max())
    return best


def estimate_constants(
    problem: OCPProblem,
    terminal_d: TerminalIngredients,
    terminal_c: TerminalIngredients | None = None,
    *,
    region: str = "box",
    samples: int = 2000,
    safety_factor: float = 1.1,
    seed: int = 0,
    states: np.ndarray | None = None,
    inputs: np.ndarray | None = None,
) -> Constants:
    """Estimate the constants on a region (see the module docstring for every choice).

    Args:
        problem: The OCP: the continuous dynamics `f`, the discrete map `F` the OCP predicts with, the
            weights, the goal and the boxes.
        terminal_d: Discrete terminal ingredients (gives `L_V`, and `Phi` for `region="terminal"`).
        terminal_c: Continuous terminal ingredients (gives `L_E`); `None` leaves `L_E = nan`.
        region: `"box"`, `"terminal"` or `"samples"`.
        samples: Number of samples for `"box"` / `"terminal"` (>= 1; ignored for `"samples"`).
        safety_factor: Factor >= 1 on the sampled maxima.
        seed: Seed (integer >= 0).
        states: For `region="samples"`: states `(n, nx)`.
        inputs: For `region="samples"`: inputs `(n, nu)`, one per state.

    Returns:
        The constants.

    Raises:
        ValueError: On an invalid argument (the message names it and its allowed values).
    """
    f, F, Q, R = problem.f, problem.F, problem.Q, problem.R
    nx, nu = problem.nx, problem.nu
    x_goal, u_goal = problem.x_goal, problem.u_goal
    x_min, x_max, u_min, u_max = problem.x_min, problem.x_max, problem.u_min, problem.u_max
    if not isinstance(terminal_d, TerminalIngredients) or terminal_d.time_model != "discrete":
        raise ValueError("terminal_d must be TerminalIngredients with time_model='discrete'")
    if terminal_d.nx != nx or terminal_d.nu != nu:
        raise ValueError(f"terminal_d has nx={terminal_d.nx}, nu={terminal_d.nu}; the model has {nx}, {nu}")
    if terminal_c is not None and (
        not isinstance(terminal_c, TerminalIngredients) or terminal_c.time_model != "continuous"
    ):
        raise ValueError("terminal_c must be None or TerminalIngredients with time_model='continuous'")
    if region not in ESTIMATION_REGIONS:
        raise ValueError(f"region must be one of {ESTIMATION_REGIONS}, got {region!r}")
    safety_factor = float(safety_factor)
    if not (math.isfinite(safety_factor) and safety_factor >= 1):
        raise ValueError(f"safety_factor must be finite and >= 1, got {safety_factor}")
    seed = _integer(seed, "seed", 0)
    samples = _integer(samples, "samples", 1)
    if region != "samples" and (states is not None or inputs is not None):
        raise ValueError(f"states/inputs are only used with region='samples', not region={region!r}")

    rng = np.random.default_rng(seed)
    Q2 = 2 * Q
    factor_note = f"{safety_factor:g} x"
    if region == "box":
        X = rng.uniform(x_min, x_max, size=(samples, nx)).T
        U = rng.uniform(u_min, u_max, size=(samples, nu)).T
        where = f"{samples} seeded uniform samples of X x U plus the goal"
        lo, hi = x_min - x_goal, x_max - x_goal
        if nx <= _MAX_VERTEX_DIM:
            L_c = _box_vertices_max(Q2, lo, hi)
            cost_note = "max ||2 Q (x - x_g)|| over the vertices of X (exact)"
        else:
            D = rng.uniform(lo, hi, size=(samples, nx))
            L_c = safety_factor * float(np.linalg.norm(D @ Q2.T, axis=1).max())
            cost_note = f"{factor_note} max ||2 Q (x - x_g)|| over {samples} samples of X"
    elif region == "terminal":
        S = _ellipsoid_samples(rng, terminal_d, samples)
        S_u = _ellipsoid_samples(rng, terminal_d, samples)
        X = x_goal[:, None] + S
        U = u_goal[:, None] + terminal_d.K @ S_u
        where = f"{samples} seeded samples of Phi x h(Phi) (discrete Phi) plus the goal"
        Pis = inv_sqrt(terminal_d.P)
        L_c = 2 * math.sqrt(terminal_d.alpha * float(np.linalg.eigvalsh(Pis @ Q @ Q @ Pis).max()))
        cost_note = "max ||2 Q (x - x_g)|| over Phi, 2 sqrt(alpha lambda_max(P^-1/2 Q^2 P^-1/2)) (exact)"
    else:
        if states is None or inputs is None:
            raise ValueError("region='samples' needs both states (n, nx) and inputs (n, nu)")
        states = np.asarray(states, dtype=float)
        inputs = np.asarray(inputs, dtype=float)
        if states.ndim != 2 or states.shape[1] != nx or not np.all(np.isfinite(states)):
            raise ValueError(f"states must be a finite array of shape (n, {nx}), got {states.shape}")
        if inputs.shape != (states.shape[0], nu) or not np.all(np.isfinite(inputs)):
            raise ValueError(
                f"inputs must be a finite array of shape ({states.shape[0]}, {nu}), got {inputs.shape}"
            )
        if states.shape[0] < 1:
            raise ValueError("states must hold at least one row")
        X, U = states.T, inputs.T
        samples = states.shape[0]
        where = f"the {samples} given (state, input) samples plus the goal"
        L_c = safety_factor * float(np.linalg.norm((states - x_goal) @ Q2.T, axis=1).max())
        cost_note = f"{factor_note} max ||2 Q (x - x_g)|| over the given states"
    X = np.hstack([X, x_goal[:, None]])
    U = np.hstack([U, u_goal[:, None]])
    L_f = safety_factor * float(_jacobian_norms(f, X, U).max())
    L_fd = safety_factor * float(_jacobian_norms(F, X, U).max())
    if L_c <= 0:  # only the goal itself was given
        L_c = math.ulp(1.0)
    lambda_min_Q = float(np.linalg.eigvalsh(Q).min())
    lambda_min_QR = min(lambda_min_Q, float(np.linalg.eigvalsh(R).min()))
    method = (
        f"L_f, L_fd: {factor_note} max spectral norm of df/dx, dF/dx over {where}; "
        f"L_c = L_F: {cost_note}; L_V, L_E: 2 sqrt(alpha lambda_max(P)) on the terminal level sets (exact); "
        "alpha_cost = lambda_min(Q), omega = 2. Estimates, not certified bounds."
    )
    return Constants(
        L_f=L_f,
        L_fd=L_fd,
        L_c=L_c,
        L_F=L_c,
        L_V=terminal_d.lipschitz,
        L_E=terminal_c.lipschitz if terminal_c is not None else math.nan,
        alpha_cost=lambda_min_Q,
        lambda_min_Q=lambda_min_Q,
        lambda_min_QR=lambda_min_QR,
        safety_factor=safety_factor,
        samples=samples,
        region=region,
        method=method,
    )


def _ellipsoid_samples(rng: np.random.Generator, terminal: TerminalIngredients, n: int) -> np.ndarray:
    """`(nx, n)` offsets uniform in `{d' P d <= alpha}`."""
    nx = terminal.nx
    g = rng.standard_normal((nx, n))
    g *= rng.uniform(size=n) ** (1.0 / nx) / np.linalg.norm(g, axis=0)
    return inv_sqrt(terminal.P) @ g * math.sqrt(terminal.alpha)
