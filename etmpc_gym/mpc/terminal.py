"""Terminal ingredients of the robust NMPC: terminal cost, local controller and the two level sets.

The paper (Assumption 2 ii for discrete time, Assumption 1 ii-iii for continuous time) needs

- a local controller `h(x)` and a Lyapunov function `V` (continuous time: `E`) with the decrease
  `V(F(x, h(x))) - V(x) <= -L(x, h(x))` (continuous: `dE/dx f(x, h(x)) + L(x, h(x)) <= 0`) on
  `Phi = {V <= alpha}`, where `Phi` lies in the tightened state box `X_{N-1}` and `h(Phi)` in `U`;
- a terminal set `X_f = {V <= alpha_v}`, `alpha_v <= alpha`, with `F(x, h(x)) in X_f` for all `x in Phi`.

The construction here is the usual one (see docs/theory.md):

1. Linearise at the goal `(x_g, u_g)` with CasADi Jacobians: `A = dF/dx`, `B = dF/du` (continuous time:
   of `f`).
2. Solve the DARE (continuous: CARE) of `(A, B, Q, R)` in numpy (no scipy, `etmpc_gym.mpc.riccati`):
   structured doubling for the DARE, the matrix-sign function for the CARE, each refined by Newton (Hewer /
   Kleinman) steps and checked by its residual. `K` is the LQR gain, `h(x) = K (x - x_g) + u_g`.
3. The LQR matrix `P_lqr` satisfies the decrease only to first order: the nonlinear remainder eats into
   it. We therefore use `P = inflation * P_lqr` (default `inflation = 1.5`), i.e. the DARE/CARE of
   `(inflation Q, inflation R)`, which has the same gain `K`. For the linearisation the decrease then holds
   with slack `(inflation - 1) L(x, h(x))`, a quadratic margin that absorbs the (cubic) nonlinear remainder
   on a neighbourhood of the goal.
4. `alpha` is the largest level with the three conditions. The two linear ones (tightened box and `h(x) in
   U`) are computed exactly from the support function of the ellipsoid, `max_{V <= a} c'(x - x_g) =
   sqrt(a c' P^{-1} c)`; the nonlinear decrease by a bisection on the (log) level, checking a fixed set of
   seeded samples `x = x_g + P^{-1/2} z sqrt(level)` with `z` on the unit sphere (half of them) and
   uniform in the unit ball (the other half). Violations can hide in narrow cones of directions, so after
   each bisection a hill climb on the unit sphere (from the 32 worst sampled directions, shrinking random
   steps) looks for a violation at the candidate level; directions it finds join the samples and the
   bisection is repeated. The decrease level found is multiplied by `backoff` (default 0.8) before taking
   the minimum, a margin for what the search still missed.
5. `alpha_v` is the sampled maximum `v_max` of `V(F(x, h(x)))` over `Phi` (fresh samples of the same kind
   at the level `alpha`) plus a share of the remaining gap, `v_max + alpha_v_gap (alpha - v_max)` (default
   `alpha_v_gap = 0.1`; a margin proportional to the gap keeps most of `alpha - alpha_v`, which the robust
   bound is proportional to), and at most `(1 - c) alpha` with `c = min_x L(x, h(x)) / V(x) =
   lambda_min(P^-1/2 (Q + K'RK) P^-1/2)`, which the decrease on `Phi` implies exactly
   (`V(F) <= V - L <= (1 - c) V`).

Continuous time: `alpha_E` as above with the derivative condition `2 (x - x_g)' P f(x, h(x)) + L(x, h(x))
<= 0`. The paper's `alpha_Ef` ("`f(x, h(x)) in E_f` for all `x in E`" is literally a discrete-time
statement) is read as one step `dt` of the closed-loop flow `xdot = f(x, h(x))`: on `Phi`, `dE/dt <= -L <=
-c E`, so by Gronwall `E(phi_dt(x)) <= alpha_E exp(-c dt)`, and `alpha_Ef = alpha_E exp(-c dt)` (exact given
the decrease; no simulation of the flow, which is stiff for the aggressive continuous LQR gains of a small
`R`).

Every number here is an estimate from samples, deterministic given `seed`. This module holds the
ingredients (`TerminalIngredients`) and the two designs at the problem's goal (`discrete_terminal`,
`continuous_terminal`, both on an `etmpc_gym.mpc.problem.OCPProblem`); the level-set geometry and the
sampled search of step 4 live in `etmpc_gym.mpc.levels`, the fast design at any goal in
`etmpc_gym.mpc.goal_design`. The Riccati solvers stay importable from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from etmpc_gym.dynamics import TIME_MODELS
from etmpc_gym.mpc.levels import (
    Batched,
    alpha_v_level,
    check_design_options,
    decay_rate,
    decrease_level,
    inv_sqrt,
    linear_level,
    linearise,
    quad,
    stage_cost,
    tightened_boxes,
    unit_samples,
)
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.riccati import care_residual, dare_residual, solve_care, solve_dare

__all__ = [
    "TerminalIngredients",
    "care_residual",
    "continuous_terminal",
    "dare_residual",
    "discrete_terminal",
    "solve_care",
    "solve_dare",
]


@dataclass(frozen=True, eq=False)
class TerminalIngredients:
    """Terminal cost, local controller and level sets of the (discrete or continuous) robust NMPC.

    Attributes:
        P: Terminal weight, symmetric positive definite `(nx, nx)`: `V(x) = (x - x_g)' P (x - x_g)`
            (continuous time: the paper's `E`).
        K: Local controller gain `(nu, nx)`: `h(x) = K (x - x_g) + u_g`.
        x_goal: Goal state `(nx,)`.
        u_goal: Goal input `(nu,)`.
        alpha: Level of `Phi = {V <= alpha}` (continuous: `alpha_E`), > 0.
        alpha_v: Level of the terminal set `X_f = {V <= alpha_v}` (continuous: `alpha_Ef`),
            `0 < alpha_v <= alpha`.
        time_model: `"discrete"` or `"continuous"`.
    """

    P: np.ndarray
    K: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray
    alpha: float
    alpha_v: float
    time_model: str

    def __post_init__(self) -> None:
        P = np.array(self.P, dtype=float)
        K = np.array(self.K, dtype=float)
        x_goal = np.array(self.x_goal, dtype=float).reshape(-1)
        u_goal = np.array(self.u_goal, dtype=float).reshape(-1)
        nx, nu = x_goal.size, u_goal.size
        if P.shape != (nx, nx):
            raise ValueError(f"P must have shape ({nx}, {nx}) to match x_goal, got {P.shape}")
        if not np.all(np.isfinite(P)) or not np.allclose(P, P.T, rtol=1e-9, atol=1e-12 * np.abs(P).max()):
            raise ValueError("P must be finite and symmetric")
        if np.linalg.eigvalsh(P).min() <= 0:
            raise ValueError("P must be positive definite (smallest eigenvalue > 0)")
        if K.shape != (nu, nx):
            raise ValueError(f"K must have shape ({nu}, {nx}) (from u_goal, x_goal), got {K.shape}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(x_goal)) and np.all(np.isfinite(u_goal))):
            raise ValueError("K, x_goal and u_goal must be finite")
        if not (math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha must be finite and > 0, got {self.alpha}")
        if not (math.isfinite(self.alpha_v) and 0 < self.alpha_v <= self.alpha):
            raise ValueError(f"alpha_v must be in (0, alpha] = (0, {self.alpha}], got {self.alpha_v}")
        if self.time_model not in TIME_MODELS:
            raise ValueError(f"time_model must be one of {TIME_MODELS}, got {self.time_model!r}")
        P = (P + P.T) / 2
        for name, value in (("P", P), ("K", K), ("x_goal", x_goal), ("u_goal", u_goal)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "alpha", float(self.alpha))
        object.__setattr__(self, "alpha_v", float(self.alpha_v))

    @property
    def nx(self) -> int:
        """State dimension."""
        return int(self.x_goal.size)

    @property
    def nu(self) -> int:
        """Input dimension."""
        return int(self.u_goal.size)

    @property
    def lipschitz(self) -> float:
        """Lipschitz constant of `V` on `Phi`: `max ||grad V|| = 2 sqrt(alpha lambda_max(P))` (exact)."""
        return 2.0 * math.sqrt(self.alpha * float(np.linalg.eigvalsh(self.P).max()))

    def V(self, x: np.ndarray) -> float | np.ndarray:
        """Terminal cost `(x - x_g)' P (x - x_g)`.

        Args:
            x: A state `(nx,)` or a batch `(n, nx)`.

        Returns:
            A float for one state, an array `(n,)` for a batch.
        """
        dx = np.asarray(x, dtype=float) - self.x_goal
        if dx.ndim == 1:
            return float(dx @ self.P @ dx)
        return np.einsum("ni,ij,nj->n", dx, self.P, dx)

    def h(self, x: np.ndarray) -> np.ndarray:
        """Local controller `K (x - x_g) + u_g` for a state `(nx,)` or a batch `(n, nx)`."""
        dx = np.asarray(x, dtype=float) - self.x_goal
        return dx @ self.K.T + self.u_goal

    def contains(self, x: np.ndarray, level: float | None = None) -> bool | np.ndarray:
        """Whether `V(x) <= level` (default: `alpha_v`, the terminal set), for one state or a batch."""
        value = self.V(x)
        bound = self.alpha_v if level is None else level
        return value <= bound if np.ndim(value) else bool(value <= bound)

    def to_dict(self) -> dict:
        """JSON-serialisable form (lists of floats), inverse of `from_dict`."""
        return {
            "P": self.P.tolist(),
            "K": self.K.tolist(),
            "x_goal": self.x_goal.tolist(),
            "u_goal": self.u_goal.tolist(),
            "alpha": self.alpha,
            "alpha_v": self.alpha_v,
            "time_model": self.time_model,
        }

    @classmethod
    def from_dict(cls, data: dict) -> TerminalIngredients:
        """Rebuild from `to_dict` output (validated)."""
        return cls(
            P=np.asarray(data["P"], dtype=float),
            K=np.asarray(data["K"], dtype=float),
            x_goal=np.asarray(data["x_goal"], dtype=float),
            u_goal=np.asarray(data["u_goal"], dtype=float),
            alpha=float(data["alpha"]),
            alpha_v=float(data["alpha_v"]),
            time_model=str(data["time_model"]),
        )


def discrete_terminal(
    problem: OCPProblem,
    *,
    tightening: float | np.ndarray = 0.0,
    input_tightening: float | np.ndarray = 0.0,
    samples: int = 2000,
    seed: int = 0,
    cost_scale: float = 1.0,
    inflation: float = 1.5,
    backoff: float = 0.8,
    alpha_v_gap: float = 0.1,
) -> TerminalIngredients:
    """Terminal ingredients of the discrete-time robust NMPC (Assumption 2 ii; module docstring).

    Args:
        problem: The OCP: its prediction map `F`, weights, goal and boxes.
        tightening: Radius `r_{N-1}` of the tightening ball: `Phi` must lie in `X` shrunk by it (>= 0); or
            one shrink per state coordinate.
        input_tightening: Shrink of `U` (a number or one per input) that `h(Phi)` must lie in (>= 0).
        samples: Number of seeded samples of the level sets (>= 2).
        seed: Seed of the samples.
        cost_scale: Factor `c > 0` of the stage cost in the OCP (e.g. `dt` if the OCP sums `L dt`): the
            Riccati equation uses `c Q, c R` and the decrease is `V(F) - V <= -c L`.
        inflation: `P = inflation * P_lqr` (> 1), see the module docstring.
        backoff: Factor in `(0, 1]` applied to the level found by the sampled decrease check.
        alpha_v_gap: Share in `[0, 1)` of the gap added to the sampled maximum: `alpha_v = v_max +
            alpha_v_gap (alpha - v_max)`, `v_max = max_{samples of Phi} V(F(x, h(x)))`.

    Returns:
        The ingredients with `time_model = "discrete"`.

    Raises:
        ValueError: On invalid input, a non-stabilisable linearisation, a Riccati failure, or when the
            decrease fails at every level tried.
    """
    nx, F = problem.nx, problem.F
    prob = tightened_boxes(problem, tightening, input_tightening)
    check_design_options(samples, seed, inflation, backoff, alpha_v_gap)
    if not (math.isfinite(cost_scale) and cost_scale > 0):
        raise ValueError(f"cost_scale must be finite and > 0, got {cost_scale}")
    A, B = linearise(F, prob.x_goal, prob.u_goal)
    P_lqr, K = solve_dare(A, B, cost_scale * prob.Q, cost_scale * prob.R)
    P = inflation * P_lqr
    Fm = Batched(F)
    rng = np.random.default_rng(seed)
    xg, ug = prob.x_goal[:, None], prob.u_goal[:, None]

    def decrease(dX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dU = K @ dX
        dX_next = Fm(xg + dX, ug + dU) - xg
        stage = cost_scale * stage_cost(prob, dX, dU)
        return quad(P, dX_next) - quad(P, dX) + stage, stage

    upper = linear_level(prob, P, K)
    alpha = decrease_level(decrease, P, upper, backoff, unit_samples(rng, nx, int(samples)), rng)
    # alpha_v from fresh samples of Phi (same generator, next draw).
    S_v = inv_sqrt(P) @ unit_samples(rng, nx, int(samples))
    dX = S_v * math.sqrt(alpha)
    X_next = Fm(xg + dX, ug + K @ dX)
    v_next = float(np.max(quad(P, X_next - xg)))
    # The decrease on Phi also gives V(F) <= V - c V <= (1 - c) alpha, c as in `decay_rate`.
    alpha_v = min(alpha_v_level(v_next, alpha, alpha_v_gap), (1 - min(decay_rate(prob, P, K), 1.0)) * alpha)
    alpha_v = alpha_v if alpha_v > 0 else alpha
    return TerminalIngredients(P, K, prob.x_goal, prob.u_goal, alpha, alpha_v, "discrete")


def continuous_terminal(
    problem: OCPProblem,
    *,
    tightening: float = 0.0,
    samples: int = 2000,
    seed: int = 0,
    inflation: float = 1.5,
    backoff: float = 0.8,
) -> TerminalIngredients:
    """Terminal ingredients of the continuous-time robust NMPC (Assumption 1 ii-iii; module docstring).

    `E(x) = (x - x_g)' P (x - x_g)` with `P = inflation * P_care`; `alpha` (the paper's `alpha_E`) is the
    largest level with the tightened box, `h(x) in U` and `2 (x - x_g)' P f(x, h(x)) + L(x, h(x)) <= 0` on
    the samples; `alpha_v` (`alpha_Ef`) `= alpha_E exp(-c dt)` bounds `E` after the closed-loop flow over `dt`
    (module docstring).

    Args:
        problem: The OCP: its continuous dynamics `f`, weights, goal, boxes and `dt`, the time of
            closed-loop flow that defines `alpha_v` (the sampling time of the plant).
        tightening: Radius by which `X` is shrunk (the paper's `X_{T_p}`: `gamma(T_p)`), >= 0.
        samples: Number of seeded samples (>= 2).
        seed: Seed of the samples.
        inflation: `P = inflation * P_care` (> 1).
        backoff: Factor in `(0, 1]` applied to the level found by the sampled decrease check.

    Returns:
        The ingredients with `time_model = "continuous"`.

    Raises:
        ValueError: As `discrete_terminal`.
    """
    nx, f, dt = problem.nx, problem.f, problem.dt
    prob = tightened_boxes(problem, tightening)
    check_design_options(samples, seed, inflation, backoff, 0.0)
    A, B = linearise(f, prob.x_goal, prob.u_goal)
    P_lqr, K = solve_care(A, B, prob.Q, prob.R)
    P = inflation * P_lqr
    fm = Batched(f)
    rng = np.random.default_rng(seed)
    xg, ug = prob.x_goal[:, None], prob.u_goal[:, None]

    def decrease(dX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dU = K @ dX
        stage = stage_cost(prob, dX, dU)
        return 2 * np.einsum("in,ij,jn->n", dX, P, fm(xg + dX, ug + dU)) + stage, stage

    upper = linear_level(prob, P, K)
    alpha = decrease_level(decrease, P, upper, backoff, unit_samples(rng, nx, int(samples)), rng)
    # On Phi, dE/dt <= -L(x, h(x)) <= -c E with c = lambda_min(P^-1/2 (Q + K'RK) P^-1/2), so by Gronwall
    # E(phi_dt(x)) <= alpha exp(-c dt) for every x in Phi.
    alpha_v = alpha * math.exp(-decay_rate(prob, P, K) * dt)
    return TerminalIngredients(P, K, prob.x_goal, prob.u_goal, alpha, alpha_v, "continuous")
