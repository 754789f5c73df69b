"""Terminal ingredients at any goal in a few milliseconds: `GoalTerminalDesign` (goal-conditioned tasks).

The same construction as `etmpc_gym.mpc.terminal.discrete_terminal` with a fixed budget: compiled
Jacobians and one batched call of `F` on a grid of level shells instead of a bisection and hill climbs.
`RobustNMPC.goal_design` builds one per robot and `RobustNMPC.set_goal` calls it.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from etmpc_gym.mpc.levels import (
    alpha_v_level,
    check_design_options,
    decay_rate,
    inv_sqrt,
    linear_level,
    quad,
    stage_cost,
    tightened_boxes,
)
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.riccati import solve_dare
from etmpc_gym.mpc.terminal import TerminalIngredients

__all__ = ["GoalTerminalDesign"]

#: Shells of the per-goal decrease check: a coarse grid of levels `upper * COARSE_RATIO^-i`, then a fine one
#: between the last coarse level that passed and the first that failed.
_COARSE_LEVELS = 10
_COARSE_RATIO = 4.0
_FINE_LEVELS = 6


class GoalTerminalDesign:
    """Terminal ingredients of the discrete-time NMPC at any goal, in a few milliseconds per goal.

    `discrete_terminal` spends about a second on a 6-DoF arm (2000 samples, bisection and hill climbs),
    fine for one fixed goal, far too slow for a new goal every episode. This class compiles, once per
    robot, the Jacobian of `F` and one batched call of `F` on `samples x levels` points, and then designs
    the ingredients at a goal `(x_g, u_g)` the same way with a fixed budget:

    1. `A, B` of `F` at `(x_g, u_g)` (one compiled call), `(P_lqr, K)` from `solve_dare` of
       `(A, B, cost_scale Q, cost_scale R)`, `P = inflation P_lqr` (as `discrete_terminal`);
    2. the linear level `upper` (tightened box and `h(x) in U`: exact, closed form);
    3. the decrease `V(F(x, h(x))) - V(x) <= -cost_scale L(x, h(x))` checked on `samples` seeded unit
       directions `z` (fixed for the object) at the points `x_g + P^-1/2 z sqrt(level)` of
       `_COARSE_LEVELS` shells `upper 4^-i` in one batched call, then `_FINE_LEVELS` shells
       between the largest coarse level whose shells all pass and the next one up in a second call;
       `alpha = backoff` times the largest level whose shells, and all smaller ones, pass;
    4. `alpha_v = min(v_max + alpha_v_gap (alpha - v_max), (1 - c) alpha)`, `v_max` the largest
       `V(F(x, h(x)))` on the samples of the shell at `alpha` (evaluated in the same batch) and `c`
       the exact decay rate of `discrete_terminal`.

    Fewer samples and no hill climb make `alpha` a coarser estimate than `discrete_terminal`'s (the tests
    compare both at the robots' fixed goals and check the decrease on fresh samples of `Phi`); the
    shells make it check the decrease inside `Phi` as well as on its boundary.

    Args:
        problem: The OCP; its `F` is the map designed for (an MX function through the small Jacobian of
            `f`, `etmpc_gym.mpc.symbolic.compact_rk4_step`, keeps the compiled code small on a 6-7 DoF
            arm), its `Q`, `R` and boxes those of every goal; its own goal is not used.
        tightening: Radius `r_{N-1}`: `Phi` must lie in `X` shrunk by it (>= 0).
        samples: Unit directions per shell (>= 2).
        seed: Seed of the directions.
        cost_scale: As in `discrete_terminal`.
        inflation: As in `discrete_terminal`.
        backoff: As in `discrete_terminal`.
        alpha_v_gap: As in `discrete_terminal`.
        compile: Compile the two CasADi functions to C (cached on disk) when a compiler is available.
    """

    def __init__(
        self,
        problem: OCPProblem,
        *,
        tightening: float = 0.0,
        samples: int = 48,
        seed: int = 0,
        cost_scale: float = 1.0,
        inflation: float = 1.5,
        backoff: float = 0.8,
        alpha_v_gap: float = 0.1,
        compile: bool = True,
    ) -> None:
        from etmpc_gym.mpc.compiled import BufferedFunction, compiled_function

        check_design_options(samples, seed, inflation, backoff, alpha_v_gap)
        if not (math.isfinite(cost_scale) and cost_scale > 0):
            raise ValueError(f"cost_scale must be finite and > 0, got {cost_scale}")
        nx, nu, F = problem.nx, problem.nu, problem.F
        # The goal only has to lie in the box here; `__call__` checks each goal.
        centre = (problem.x_max + problem.x_min) / 2
        u_centre = (problem.u_max + problem.u_min) / 2
        tightened_boxes(problem, tightening, goal=(centre, u_centre))
        self._problem, self._tightening = problem, tightening
        self.nx, self.nu = nx, nu
        self.samples = int(samples)
        self.cost_scale, self.inflation = float(cost_scale), float(inflation)
        self.backoff, self.alpha_v_gap = float(backoff), float(alpha_v_gap)
        rng = np.random.default_rng(seed)
        Z = rng.standard_normal((nx, self.samples))
        self._Z = Z / np.linalg.norm(Z, axis=0, keepdims=True)
        x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
        out = F(x, u)
        jac = ca.Function(
            "etmpc_goal_linearise",
            [x, u],
            [ca.densify(ca.jacobian(out, x)), ca.densify(ca.jacobian(out, u))],
            ["x", "u"],
            ["A", "B"],
        )
        batch = self.samples * max(_COARSE_LEVELS, _FINE_LEVELS)
        X, U = ca.MX.sym("X", nx, batch), ca.MX.sym("U", nu, batch)
        rollout = ca.Function("etmpc_goal_batch", [X, U], [F.map(batch)(X, U)], ["X", "U"], ["X_next"])
        self._jac = BufferedFunction(compiled_function(jac) if compile else jac)
        self._batch = BufferedFunction(compiled_function(rollout) if compile else rollout)
        self._batch_size = batch
        #: Factor in `(0, 1]` on every `alpha` (a calibration against `discrete_terminal`, see `RobustNMPC`).
        self.level_scale = 1.0

    def _step_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """`F` on the columns of `X (nx, n)`, `U (nu, n)`, `n <= batch` (padded with the first column)."""
        n = X.shape[1]
        fun, size = self._batch, self._batch_size
        Xp = np.empty((self.nx, size))
        Up = np.empty((self.nu, size))
        Xp[:, :n], Up[:, :n] = X, U
        Xp[:, n:], Up[:, n:] = X[:, :1], U[:, :1]
        fun.inputs["X"][:] = Xp.ravel(order="F")
        fun.inputs["U"][:] = Up.ravel(order="F")
        fun()
        return fun.outputs["X_next"].reshape(size, self.nx).T[:, :n]

    def linearise(self, x_goal: np.ndarray, u_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`A = dF/dx`, `B = dF/du` at `(x_goal, u_goal)`."""
        fun = self._jac
        fun.inputs["x"][:] = x_goal
        fun.inputs["u"][:] = u_goal
        fun()
        A = fun.outputs["A"].reshape(self.nx, self.nx, order="F").copy()
        B = fun.outputs["B"].reshape(self.nx, self.nu, order="F").copy()
        return A, B

    def __call__(self, x_goal: np.ndarray, u_goal: np.ndarray) -> TerminalIngredients:
        """The ingredients at the goal `(x_goal, u_goal)` (an equilibrium of `F`, not checked).

        Raises:
            ValueError: If the goal is not strictly inside the tightened box (or `u_goal` inside U), the
                linearisation is not stabilisable, or the decrease fails on every shell.
        """
        prob = tightened_boxes(self._problem, self._tightening, goal=(x_goal, u_goal))
        A, B = self.linearise(prob.x_goal, prob.u_goal)
        P_lqr, K = solve_dare(A, B, self.cost_scale * prob.Q, self.cost_scale * prob.R)
        P = self.inflation * P_lqr
        upper = linear_level(prob, P, K)
        S = inv_sqrt(P) @ self._Z
        xg, ug = prob.x_goal[:, None], prob.u_goal[:, None]
        n = self.samples

        def shells(levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """Per level: whether every sample passes, and the largest `V(F(x, h(x)))`."""
            dX = np.concatenate([S * math.sqrt(level) for level in levels], axis=1)
            dU = K @ dX
            dX_next = self._step_batch(xg + dX, ug + dU) - xg
            stage = self.cost_scale * stage_cost(prob, dX, dU)
            v_next = quad(P, dX_next)
            value = v_next - quad(P, dX) + stage - 1e-12 * np.repeat(levels, n)
            ok = np.isfinite(value) & (value <= 0)
            return ok.reshape(len(levels), n).all(axis=1), np.where(
                np.isfinite(v_next), v_next, np.inf
            ).reshape(len(levels), n).max(axis=1)

        def first_passing(ok: np.ndarray) -> int:
            """Index from which every shell of a decreasing grid passes (`len(ok)`: none does)."""
            failing = np.flatnonzero(~ok)
            return int(failing[-1]) + 1 if failing.size else 0

        top = upper / self.backoff
        coarse = top * _COARSE_RATIO ** -np.arange(_COARSE_LEVELS, dtype=float)
        start = first_passing(shells(coarse)[0])
        if start == _COARSE_LEVELS:
            raise ValueError(
                f"the decrease condition fails even at level {coarse[-1]:.3g}: increase `inflation` or "
                "check the dynamics/goal"
            )
        level = coarse[start]
        if start > 0:  # refine between the passing level and the failing one above it
            fine = level * _COARSE_RATIO ** (np.arange(_FINE_LEVELS, 0, -1) / (_FINE_LEVELS + 1))
            cut = first_passing(shells(fine)[0])
            if cut < _FINE_LEVELS:
                level = fine[cut]
        alpha = min(upper, self.backoff * level) * self.level_scale
        v_level = float(shells(np.array([alpha]))[1][0])
        decay = min(decay_rate(prob, P, K), 1.0)
        alpha_v = min(alpha_v_level(v_level, alpha, self.alpha_v_gap), (1 - decay) * alpha)
        alpha_v = alpha_v if alpha_v > 0 else alpha
        return TerminalIngredients(P, K, prob.x_goal, prob.u_goal, alpha, alpha_v, "discrete")
