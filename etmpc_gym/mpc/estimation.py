"""Estimating the constants of the paper from the model: `estimate_constants`.

The paper takes the Lipschitz constants and the cost bound of `etmpc_gym.mpc.constants.Constants` as
given; for a manipulator none has a closed form. `estimate_constants` estimates them over a region of an
`etmpc_gym.mpc.problem.OCPProblem` (estimates, not certified bounds):

- `L_f`, `L_fd`: `safety_factor` times the largest spectral norm of `df/dx` / `dF/dx` over the samples of
  the region (plus the goal). By the mean-value theorem the supremum of the Jacobian norm over a convex set
  is the Lipschitz constant in `x` (Euclidean) on that set; the sampled maximum can only underestimate it,
  hence the factor. `L_fd` is *not* clipped to 1: on the manipulators it is `>= 1` anyway (the RK4 map of a
  frictionless arm has `||dF/dx|| >= 1` near rest, e.g. 1.03 for `two_link` at the goal), and every formula
  of `Constants` also holds for `L < 1`.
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

The result is a `Constants`; `etmpc_gym.mpc.constants.cached_constants` keeps it on disk.
"""

from __future__ import annotations

import itertools
import math

import casadi as ca
import numpy as np

from etmpc_gym.mpc.constants import ESTIMATION_REGIONS, Constants, integer
from etmpc_gym.mpc.levels import inv_sqrt
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.terminal import TerminalIngredients

__all__ = ["estimate_constants"]

# Enumerate the vertices of X for L_c up to this state dimension (2^16 vertices).
_MAX_VERTEX_DIM = 16


def _jacobian_norms(fun: ca.Function, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Spectral norms of `d fun / dx` at the columns of `X (nx, n)`, `U (nu, n)`."""
    nx, n = X.shape
    sym = ca.SX if fun.is_a("SXFunction") else ca.MX
    x, u = sym.sym("x", nx), sym.sym("u", U.shape[0])
    # Two threads: every column is the same code, so the values are those of a serial map.
    jac = ca.Function("state_jacobian", [x, u], [ca.jacobian(fun(x, u), x)]).map(n, "thread", 2)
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
    seed = integer(seed, "seed", 0)
    samples = integer(samples, "samples", 1)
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
