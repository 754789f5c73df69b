"""The level sets of the terminal design: the boxes they must fit, their exact and sampled levels.

Shared by `etmpc_gym.mpc.terminal` (the thorough design at one goal) and `etmpc_gym.mpc.goal_design` (the
fast one at any goal):

- `TightenedBoxes` / `tightened_boxes`: the weights, the goal and the shrunk boxes `Phi` and `h(Phi)` must
  lie in; `linear_level`: the largest level inside them, exact (support function of the ellipsoid);
- the sampled search of the largest level with the nonlinear decrease: `unit_samples` (seeded points of the
  unit sphere and ball), `decrease_level` (a bisection on `log(level)` over the samples, then hill climbs on
  the sphere from the worst directions, repeated while they find violations);
- the terminal set's level: `alpha_v_level` (the sampled maximum plus a share of the gap) and `decay_rate`
  (the exact `c = min L / V`).

See the module docstring of `etmpc_gym.mpc.terminal` for the construction they serve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from etmpc_gym._validation import finite_vector
from etmpc_gym.errors import DesignWarning, warn
from etmpc_gym.mpc.problem import OCPProblem

__all__ = [
    "Batched",
    "TightenedBoxes",
    "alpha_v_level",
    "check_design_options",
    "decay_rate",
    "decrease_level",
    "inv_sqrt",
    "linear_level",
    "linearise",
    "quad",
    "stage_cost",
    "tightened_boxes",
    "unit_samples",
]

# Hill climb for violations of the decrease (see `decrease_level`).
_CLIMB_STARTS = 32
_CLIMB_PROPOSALS = 8
_CLIMB_STEPS = 25
_CLIMB_SIGMA = (0.3, 0.005)
_CLIMB_ROUNDS = 6
# Bisection on log(level) stops when the bracket is this narrow (0.1 % of the level).
_BISECTION_LOG_WIDTH = 1e-3
# Smallest level tried by the bisection, relative to the level allowed by the linear constraints.
_MIN_RELATIVE_LEVEL = 1e-10


def linearise(fun: ca.Function, x_goal: np.ndarray, u_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`A = d fun / dx`, `B = d fun / du` at `(x_goal, u_goal)` (CasADi Jacobians, in SX or MX as `fun`)."""
    x = ca.SX.sym("x", x_goal.size) if fun.is_a("SXFunction") else ca.MX.sym("x", x_goal.size)
    u = (ca.SX if fun.is_a("SXFunction") else ca.MX).sym("u", u_goal.size)
    out = fun(x, u)
    jac = ca.Function("linearisation", [x, u], [ca.jacobian(out, x), ca.jacobian(out, u)])
    A, B = (np.array(m, dtype=float) for m in jac(x_goal, u_goal))
    return A, B


@dataclass(frozen=True)
class TightenedBoxes:
    """The data of one terminal design: the weights, the goal and the boxes `Phi` and `h(Phi)` must lie in."""

    Q: np.ndarray
    R: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray
    x_lo: np.ndarray  # X shrunk by the tightening
    x_hi: np.ndarray
    u_lo: np.ndarray  # U shrunk by the input tightening
    u_hi: np.ndarray

    def K_R(self, K: np.ndarray) -> np.ndarray:
        """`K' R K`."""
        return K.T @ self.R @ K


def tightened_boxes(
    problem: OCPProblem,
    tightening: float | np.ndarray = 0.0,
    input_tightening: float | np.ndarray = 0.0,
    *,
    goal: tuple[np.ndarray, np.ndarray] | None = None,
) -> TightenedBoxes:
    """`problem`'s boxes shrunk by `tightening` (states) and `input_tightening` (inputs), checked.

    Args:
        problem: The OCP.
        tightening: Shrink of every state bound, a number or one per state (>= 0).
        input_tightening: Shrink of every input bound, a number or one per input (>= 0).
        goal: `(x_goal, u_goal)` to design at instead of the problem's goal.

    Raises:
        ValueError: A negative or non-finite tightening, or a goal not strictly inside the shrunk boxes.
    """
    nx, nu = problem.nx, problem.nu
    if goal is None:
        x_goal, u_goal = problem.x_goal, problem.u_goal
    else:
        x_goal, u_goal = finite_vector(goal[0], nx, "x_goal"), finite_vector(goal[1], nu, "u_goal")
    tightening = np.asarray(tightening, dtype=float)
    input_tightening = np.asarray(input_tightening, dtype=float)
    if tightening.shape not in ((), (nx,)) or not np.all(np.isfinite(tightening) & (tightening >= 0)):
        raise ValueError(f"tightening must be finite and >= 0 (a number or one per state), got {tightening}")
    if input_tightening.shape not in ((), (nu,)) or not np.all(
        np.isfinite(input_tightening) & (input_tightening >= 0)
    ):
        raise ValueError(
            f"input_tightening must be finite and >= 0 (a number or one per input), got {input_tightening}"
        )
    x_lo, x_hi = problem.x_min + tightening, problem.x_max - tightening
    if not np.all((x_lo < x_goal) & (x_goal < x_hi)):
        raise ValueError(
            f"x_goal must lie strictly inside the state box shrunk by tightening={tightening}: "
            f"[{x_lo}, {x_hi}] does not contain {x_goal}"
        )
    u_lo, u_hi = problem.u_min + input_tightening, problem.u_max - input_tightening
    if not np.all((u_lo < u_goal) & (u_goal < u_hi)):
        raise ValueError(
            f"u_goal must lie strictly inside the (tightened) input box [{u_lo}, {u_hi}], got {u_goal}"
        )
    return TightenedBoxes(problem.Q, problem.R, x_goal, u_goal, x_lo, x_hi, u_lo, u_hi)


def linear_level(prob: TightenedBoxes, P: np.ndarray, K: np.ndarray) -> float:
    """Largest level with the ellipsoid inside the tightened box and `K dx + u_g` inside U (exact)."""
    P_inv = np.linalg.inv(P)
    spread_x = np.sqrt(np.diag(P_inv))  # max e_i' dx over {dx' P dx <= 1}
    room_x = np.minimum(prob.x_hi - prob.x_goal, prob.x_goal - prob.x_lo)
    spread_u = np.sqrt(np.einsum("ij,jk,ik->i", K, P_inv, K))
    room_u = np.minimum(prob.u_hi - prob.u_goal, prob.u_goal - prob.u_lo)
    levels = [np.min((room_x / spread_x) ** 2)]
    nz = spread_u > 0
    if np.any(nz):
        levels.append(np.min((room_u[nz] / spread_u[nz]) ** 2))
    return float(min(levels))


def unit_samples(rng: np.random.Generator, n: int, samples: int) -> np.ndarray:
    """`samples` points `(n, samples)`: the first half on the unit sphere, the rest uniform in the ball."""
    g = rng.standard_normal((n, samples))
    g /= np.linalg.norm(g, axis=0, keepdims=True)
    half = samples // 2
    radii = np.ones(samples)
    radii[half:] = rng.uniform(size=samples - half) ** (1.0 / n)
    return g * radii


def inv_sqrt(P: np.ndarray) -> np.ndarray:
    """`P^-1/2` of a symmetric positive definite `P` (eigendecomposition)."""
    w, v = np.linalg.eigh(P)
    return (v / np.sqrt(w)) @ v.T


def largest_level(
    feasible, upper: float, failure: str = "the decrease condition fails", advice: str | None = None
) -> float:
    """Largest level in `(0, upper]` with `feasible(level)`, by bisection on `log(level)`.

    Args:
        feasible: The condition, monotone in the level.
        upper: The largest level tried.
        failure: What failed, for the error's message.
        advice: What to do about it, for the message (default: the fixed goal's).

    Raises:
        ValueError: If even `upper * 1e-10` is infeasible.
    """
    if feasible(upper):
        return upper
    lo = upper * _MIN_RELATIVE_LEVEL
    if not feasible(lo):
        advice = advice or (
            "increase `inflation` (the terminal weight is too close to the LQR one) or check the "
            "dynamics/goal"
        )
        raise ValueError(f"{failure} even at level {lo:.3g}: {advice}")
    log_lo, log_hi = math.log(lo), math.log(upper)
    while log_hi - log_lo > _BISECTION_LOG_WIDTH:
        mid = (log_lo + log_hi) / 2
        if feasible(math.exp(mid)):
            log_lo = mid
        else:
            log_hi = mid
    return math.exp(log_lo)


def check_design_options(
    samples: int, seed: int, inflation: float, backoff: float, alpha_v_gap: float
) -> None:
    """Check the options shared by the terminal designs (messages name the option and its range)."""
    if isinstance(samples, bool) or int(samples) != samples or samples < 2:
        raise ValueError(f"samples must be an integer >= 2, got {samples}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed}")
    if not (math.isfinite(inflation) and inflation > 1):
        raise ValueError(f"inflation must be finite and > 1 (P = inflation * P_lqr), got {inflation}")
    if not (0 < backoff <= 1):
        raise ValueError(f"backoff must be in (0, 1], got {backoff}")
    if not (0 <= alpha_v_gap < 1):
        raise ValueError(f"alpha_v_gap must be in [0, 1), got {alpha_v_gap}")


def alpha_v_level(v_max: float, alpha: float, gap: float) -> float:
    """`v_max + gap (alpha - v_max)`, in `(0, alpha]` (`alpha` if the samples do not decrease)."""
    if not (math.isfinite(v_max) and 0 < v_max < alpha):
        if math.isfinite(v_max) and v_max > alpha:
            warn(
                f"sampled max of V after one step ({v_max:.4g}) exceeds alpha ({alpha:.4g}): "
                "alpha_v set to alpha; the decrease check missed a direction",
                DesignWarning,
            )
        return alpha
    return v_max + gap * (alpha - v_max)


def decay_rate(prob: TightenedBoxes, P: np.ndarray, K: np.ndarray) -> float:
    """`c = min L(x, h(x)) / V(x) = lambda_min(P^-1/2 (Q + K'RK) P^-1/2)` (exact, > 0)."""
    S = inv_sqrt(P)
    return float(np.linalg.eigvalsh(S @ (prob.Q + prob.K_R(K)) @ S).min())


def stage_cost(prob: TightenedBoxes, dX: np.ndarray, dU: np.ndarray) -> np.ndarray:
    """`L = dx' Q dx + du' R du` for the columns of `dX (nx, n)`, `dU (nu, n)`."""
    return np.einsum("in,ij,jn->n", dX, prob.Q, dX) + np.einsum("in,ij,jn->n", dU, prob.R, dU)


def quad(P: np.ndarray, dX: np.ndarray) -> np.ndarray:
    """`dx' P dx` for the columns of `dX (nx, n)`."""
    return np.einsum("in,ij,jn->n", dX, P, dX)


class Batched:
    """Evaluate `fun(X, U)` on the columns of `X`, `U` with one `fun.map(n)` per batch size `n`."""

    def __init__(self, fun: ca.Function) -> None:
        self._fun = fun
        self._maps: dict[int, ca.Function] = {}

    def __call__(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """`fun` on the columns: `(nx, n)`."""
        n = X.shape[1]
        if n not in self._maps:
            # Two threads: every column runs the same code, so the values are a serial map's.
            self._maps[n] = self._fun.map(n, "thread", 2)
        return np.array(self._maps[n](X, U))


def _violations(decrease, P_is: np.ndarray, Z: np.ndarray, level: float) -> np.ndarray:
    """Relative violation `(decrease - tol) / stage` at `x_g + P^-1/2 z sqrt(level)`, `> 0` means violated."""
    value, stage = decrease(P_is @ Z * math.sqrt(level))
    ratio = (value - 1e-12 * level) / np.maximum(stage, 1e-300)
    return np.where(np.isfinite(ratio), ratio, np.inf)


def _hill_climb(
    decrease, P_is: np.ndarray, Z: np.ndarray, level: float, rng: np.random.Generator
) -> np.ndarray:
    """Search the unit sphere near the worst sampled directions for a violation of the decrease at `level`.

    Returns:
        The violating unit directions found `(nx, k)`, `k >= 0`.
    """
    nx = Z.shape[0]
    dirs = Z / np.linalg.norm(Z, axis=0, keepdims=True)
    score = _violations(decrease, P_is, dirs, level)
    order = np.argsort(score)[::-1][:_CLIMB_STARTS]
    best, best_score = dirs[:, order], score[order]
    for it in range(_CLIMB_STEPS):
        sigma = _CLIMB_SIGMA[0] * (_CLIMB_SIGMA[1] / _CLIMB_SIGMA[0]) ** (it / (_CLIMB_STEPS - 1))
        k = best.shape[1]
        cand = np.repeat(best, _CLIMB_PROPOSALS, axis=1) + sigma * rng.standard_normal(
            (nx, k * _CLIMB_PROPOSALS)
        )
        cand /= np.linalg.norm(cand, axis=0, keepdims=True)
        cand_score = _violations(decrease, P_is, cand, level).reshape(k, _CLIMB_PROPOSALS)
        pick = np.argmax(cand_score, axis=1)
        better = cand_score[np.arange(k), pick] > best_score
        cols = np.arange(k) * _CLIMB_PROPOSALS + pick
        best[:, better] = cand[:, cols[better]]
        best_score[better] = cand_score[np.arange(k), pick][better]
    found = np.concatenate([best[:, best_score > 0], dirs[:, score > 0]], axis=1)
    return found


def decrease_level(decrease, P: np.ndarray, upper: float, backoff: float, Z: np.ndarray, rng) -> float:
    """`min(upper, backoff * a)` with `a` the largest level where the decrease holds on the samples.

    `decrease(dX)` returns `(value, stage)` for the offsets `dX (nx, n)`, the condition being `value <= 0`.
    After each bisection a hill climb on the sphere searches for a violating direction near the worst
    samples at the candidate level; violating directions found are added to the samples and the bisection
    is repeated (at most `_CLIMB_ROUNDS` times).
    """
    P_is = inv_sqrt(P)
    alpha = upper
    for _ in range(_CLIMB_ROUNDS):

        def feasible(level: float, Z: np.ndarray = Z) -> bool:
            return bool(np.all(_violations(decrease, P_is, Z, level) <= 0))

        alpha = min(upper, backoff * largest_level(feasible, upper / backoff))
        found = _hill_climb(decrease, P_is, Z[:, : Z.shape[1] // 2 + 1], alpha, rng)
        if found.shape[1] == 0:
            return alpha
        Z = np.concatenate([Z, found], axis=1)
    warn(
        f"the decrease check still finds violations after {_CLIMB_ROUNDS} rounds; alpha={alpha:.4g} may be "
        "too large (raise `samples` or lower `backoff`)",
        DesignWarning,
    )
    return alpha
