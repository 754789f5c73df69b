"""A worst-case disturbance within the bound: `Adversarial` (`disturbance="adversarial"`).

At every sample the adversary looks `lookahead` control periods ahead through the CasADi twin of the
plant (`etmpc_gym.mpc.symbolic`: the same RK4 step of the same articulated-body dynamics) and picks the
`w` with `||w|| <= bound` that does the most harm there, by a few Frank-Wolfe steps on the Euclidean ball
(a linearisation of the objective at the current `w`, whose maximiser on the ball is `bound g / ||g||`, then
a re-linearisation there; the best iterate is kept). The lookahead assumes that the input `u` the plant
applies now is held over it and, with `persistent=True` (default), that the adversary keeps pushing with the
same `w`: the worst case of a held plan, which the adversary cannot see. One compiled CasADi function (the
lookahead's states and their Jacobian in `w`, generated C cached on disk like the NMPC's) is evaluated
`1 + iterations` times per sample.

Objectives (`objective=`):

- `"constraint"` (default): towards the nearest constraint of X. Every bound of X (position and velocity
  limits, each side, at every state of the lookahead) is a candidate; its margin is measured in units of
  the box's half-width. The linear model says how far a full push lowers each margin; the adversary pushes
  towards the one that ends nearest (or deepest beyond), re-linearises, and keeps the `w` with the smallest
  true margin. This is the direct attack on the tightening: a tube that is too thin is crossed.
- `"lyapunov"`: against the decrease of the Lyapunov function, maximising `(x_H - x_g)' P (x_H - x_g)` at the
  end of the lookahead, with `P` the LQR cost-to-go of the goal's linearisation (the NMPC's terminal weight
  up to its inflation factor).
- `"deviation"`: against the held plan, maximising the deviation `||x_H(w) - x_H(0)||_P^2` from the
  undisturbed prediction: the direction the dynamics amplify most (a power iteration, started from the
  previous sample's `w`, so that the push is consistent from step to step and the prediction error of a
  held plan grows as fast as it can; the very first start is a random direction from `rng`). It attacks
  the feedback tube's input spread (`u + K (x - xhat)` leaving U) rather than X.

`w` enters the plant as the environment's disturbance does (`DisturbanceContext.target`): with
`"velocity"` (the default of the environments) it has `nv` components added to the joint velocities,
`x_{k+1} = F(x_k, u_k) + [0; w]`, and its Euclidean norm is bounded; with `"state"` it has `nx`
components added to the whole state. In continuous time `w` is an additive rate, `dx/dt = f + E w`, chosen
at every plant sub-step; the lookahead then integrates one RK4 step of `f + E w` per control period.

Deterministic: the only random draw is the deviation objective's first start (from the `rng` the
environment hands over, `env.np_random`), so the same seed gives the same trajectory. Every sample is
projected onto the ball (`||w|| <= bound` holds for any state, input and bound); a non-finite state or
input gives `w = 0`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etmpc_gym.cache_keys import content_key, model_content
from etmpc_gym.disturbance_context import DisturbanceContext, StateAwareDisturbance
from etmpc_gym.disturbances import _into_ball, safe_norm

__all__ = ["ADVERSARY_OBJECTIVES", "Adversarial"]

#: The harms an `Adversarial` disturbance can maximise (see the module docstring).
ADVERSARY_OBJECTIVES = ("constraint", "lyapunov", "deviation")

# The compiled lookahead per (model, time step, time model, target, lookahead, persistence), per process.
_ROLLOUTS: dict[str, Any] = {}
# A push whose gradient is below this (relative) does not define a direction: keep the previous one.
_TINY = 1e-300


def _rollout_function(context: DisturbanceContext, lookahead: int, persistent: bool) -> Any:
    """`rollout(x, u, w) -> (X, J)`: the lookahead's states (`nx x H`) and `J = d vec(X) / dw`, compiled."""
    key = content_key(
        "adversary-rollout",
        model_content(context.model),
        context.dt,
        context.time_model,
        context.target,
        lookahead,
        persistent,
    )
    if key in _ROLLOUTS:
        return _ROLLOUTS[key]
    import casadi as ca

    from etmpc_gym.mpc.compiled import compiled_function
    from etmpc_gym.mpc.symbolic import compact_rk4_step, continuous_dynamics

    nv = context.nv
    nx, nw = 2 * nv, context.dim
    f = continuous_dynamics(context.model)
    x0, u, w = ca.MX.sym("x", nx), ca.MX.sym("u", nv), ca.MX.sym("w", nw)
    push = ca.vertcat(ca.MX.zeros(nv), w) if context.target == "velocity" else w
    dt = float(context.dt)
    states = []
    x = x0
    if context.time_model == "discrete":
        F = compact_rk4_step(f, dt)
        for j in range(lookahead):
            x = F(x, u) + (push if (j == 0 or persistent) else 0)
            states.append(x)
    else:
        # dx/dt = f(x, u) + E w, one RK4 step per control period; w is held (a rate acts over time).
        xs, us, ws = ca.SX.sym("x", nx), ca.SX.sym("u", nv), ca.SX.sym("e", nx)
        g = ca.Function("f_w", [xs, us, ws], [f(xs, us) + ws], {"jac_penalty": 0})
        for _ in range(lookahead):
            k1 = g(x, u, push)
            k2 = g(x + dt / 2 * k1, u, push)
            k3 = g(x + dt / 2 * k2, u, push)
            k4 = g(x + dt * k3, u, push)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            states.append(x)
    X = ca.densify(ca.horzcat(*states))
    J = ca.densify(ca.jacobian(ca.vec(X), w))  # dense: the buffer then holds every entry
    name = f"adversary_rollout_{key[:12]}"
    fun = compiled_function(ca.Function(name, [x0, u, w], [X, J], ["x", "u", "w"], ["X", "J"]))
    _ROLLOUTS[key] = fun
    return fun


def _lqr_weight(context: DisturbanceContext, x_goal: np.ndarray, u_goal: np.ndarray) -> np.ndarray:
    """`P` of the discrete LQR at the goal (the RK4 map over `dt`, the stage cost's `Q`, `R`)."""
    from etmpc_gym.mpc.levels import linearise
    from etmpc_gym.mpc.riccati import solve_dare
    from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step

    F = rk4_step(continuous_dynamics(context.model), float(context.dt))
    A, B = linearise(F, x_goal, u_goal)
    P, _ = solve_dare(A, B, context.Q, context.R)
    return P


class Adversarial(StateAwareDisturbance):
    """The worst `w` within the bound, a few steps ahead, through the plant's CasADi model.

    See the module docstring (`etmpc_gym.adversary`) for the objectives, the model and the guarantees.
    Bound to an environment by the environment itself (`make(..., disturbance="adversarial",
    disturbance_bound=g)`); a copy (`copy.deepcopy`, pickling) is unbound and must be bound again.

    Args:
        bound: The bound on `||w||` (Euclidean, over the components the disturbance acts on).
        objective: One of `ADVERSARY_OBJECTIVES`; default `"constraint"`.
        lookahead: Control periods looked ahead (`1..50`); default 3.
        iterations: Frank-Wolfe re-linearisations after the first push (`0..50`); default 2.
        persistent: Whether the lookahead assumes the same `w` at every step of it (default `True`) or
            only at the first (discrete time; in continuous time `w` is a rate and always held).

    Raises:
        ValueError: A bad bound, objective, lookahead or iteration count.
    """

    def __init__(
        self,
        bound: float,
        objective: str = "constraint",
        lookahead: int = 3,
        iterations: int = 2,
        persistent: bool = True,
    ) -> None:
        super().__init__(bound)
        if objective not in ADVERSARY_OBJECTIVES:
            raise ValueError(f"adversary objective must be one of {ADVERSARY_OBJECTIVES}, got {objective!r}")
        for name, value, low in (("lookahead", lookahead, 1), ("iterations", iterations, 0)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not low <= value <= 50:
                raise ValueError(f"adversary {name} must be an integer in [{low}, 50], got {value!r}")
        if not isinstance(persistent, bool | np.bool_):
            raise TypeError(f"adversary persistent must be True or False, got {persistent!r}")
        self.objective = objective
        self.lookahead = int(lookahead)
        self.iterations = int(iterations)
        self.persistent = bool(persistent)
        self._unbind()

    def _unbind(self) -> None:
        self.context = None
        self._fun = None
        self._P: np.ndarray | None = None
        self._P_goal: tuple[float, ...] | None = None
        self._previous: np.ndarray | None = None

    def __getstate__(self) -> dict[str, Any]:
        """A copy is unbound: the compiled lookahead and the environment's context stay behind."""
        state = self.__dict__.copy()
        state.update(context=None, _fun=None, _P=None, _P_goal=None, _previous=None)
        return state

    def __repr__(self) -> str:
        return (
            f"Adversarial(bound={self._bound:g}, objective={self.objective!r}, lookahead={self.lookahead}, "
            f"iterations={self.iterations}, persistent={self.persistent})"
        )

    def bind(self, context: DisturbanceContext) -> None:
        """Build (or load) the compiled lookahead for the environment's plant and the boxes' scales."""
        if context.target not in ("velocity", "state"):
            raise ValueError(f"the adversary acts on 'velocity' or 'state', got target {context.target!r}")
        from etmpc_gym.mpc.compiled import BufferedFunction

        self.context = context
        self._fun = BufferedFunction(_rollout_function(context, self.lookahead, self.persistent))
        nx = 2 * context.nv
        lo, hi = np.asarray(context.x_min, float), np.asarray(context.x_max, float)
        finite = np.isfinite(lo) & np.isfinite(hi)
        scale = np.where(finite, (hi - lo) / 2, 1.0)
        scale = np.where(scale > 0, scale, 1.0)
        # Margins of every state of the lookahead, upper sides then lower sides: m = s * x + c >= 0 inside.
        H = self.lookahead
        upper, lower = np.isfinite(hi), np.isfinite(lo)
        self._sign = np.concatenate([np.tile(-1.0 / scale, H), np.tile(1.0 / scale, H)])
        high = np.tile(np.where(upper, hi, 0.0) / scale, H)
        low = np.tile(-np.where(lower, lo, 0.0) / scale, H)
        self._offset = np.concatenate([high, low])
        self._active = np.concatenate([np.tile(upper, H), np.tile(lower, H)])
        self._nx = nx
        self._P, self._P_goal = None, None

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        """Start an episode (forgets the previous push); `dim` must be the bound environment's."""
        super().reset(rng, dim)
        if self.context is not None and dim != self.context.dim:
            raise ValueError(f"the adversary was bound to {self.context.dim} components, reset with {dim}")
        self._previous = None

    # -- the search ---------------------------------------------------------------------------------
    def _evaluate(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fun = self._fun
        fun.inputs["x"][:] = x
        fun.inputs["u"][:] = u
        fun.inputs["w"][:] = w
        fun()
        nw = w.size
        # Column-major outputs: vec(X) stacks x_1, x_2, ...; J is (nx H) x nw.
        # Copies: the next call overwrites the buffers.
        return fun.outputs["X"].copy(), fun.outputs["J"].reshape(nw, -1).T.copy()

    def _weight(self) -> np.ndarray:
        x_goal, u_goal = self.context.goal()
        key = tuple(np.asarray(x_goal, float).tolist()) + tuple(np.asarray(u_goal, float).tolist())
        if self._P is None or key != self._P_goal:
            self._P = _lqr_weight(self.context, np.asarray(x_goal, float), np.asarray(u_goal, float))
            self._P_goal = key
        return self._P

    def sample(self, rng: np.random.Generator, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The most harmful `w` from `x` under `u` (see the class docstring), with `||w|| <= bound`."""
        if self._fun is None:
            raise RuntimeError(
                "the adversary is not bound to a plant: pass disturbance='adversarial' (or this object) to "
                "an environment, which binds it"
            )
        dim, bound = self.dim, self._bound
        zero = np.zeros(dim)
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if bound == 0.0 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            return zero
        # A huge (diverging) state may overflow the lookahead: such a push is dropped below, quietly.
        with np.errstate(over="ignore", invalid="ignore"):
            if self.objective == "constraint":
                w = self._nearest_constraint(x, u)
            elif self.objective == "lyapunov":
                w = self._ascent(x, u, rng, deviation=False)
            else:
                w = self._ascent(x, u, rng, deviation=True)
        if not np.all(np.isfinite(w)):
            w = zero
        w = _into_ball(w, bound)
        self._previous = w
        return w

    def _margins(self, X: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Margins `m` of every side of X at every lookahead state (inactive sides `+inf`) and `dm/dw`."""
        stacked = np.concatenate([X, X])
        m = np.where(self._active, self._sign * stacked + self._offset, np.inf)
        G = self._sign[:, None] * np.concatenate([J, J])
        return m, G

    def _push(self, g: np.ndarray) -> np.ndarray | None:
        norm = safe_norm(g)
        return None if not norm > _TINY else g * (self._bound / norm)

    def _nearest_constraint(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        bound = self._bound
        w = np.zeros(self.dim)
        X, J = self._evaluate(x, u, w)
        best_w, best_m = None, math.inf
        for _ in range(self.iterations + 1):
            m, G = self._margins(X, J)
            norms = np.linalg.norm(G, axis=1)
            # The linear model of each margin under its own best push from w: m + g.(w' - w), w' = -b g/|g|.
            predicted = m - bound * norms - G @ w
            predicted[~np.isfinite(m)] = np.inf
            side = int(np.argmin(predicted))
            if not math.isfinite(predicted[side]):
                break
            step = self._push(-G[side])
            if step is None:
                break
            w = step
            X, J = self._evaluate(x, u, w)
            m_true = float(np.min(self._margins(X, J)[0]))
            if not math.isfinite(m_true):  # the push overflows the lookahead: as harmful as it gets
                m_true = -math.inf
            if m_true < best_m or best_w is None:
                best_w, best_m = w, m_true
        return best_w if best_w is not None else np.zeros(self.dim)

    def _ascent(self, x: np.ndarray, u: np.ndarray, rng: np.random.Generator, deviation: bool) -> np.ndarray:
        nx, H = self._nx, self.lookahead
        P = self._weight()
        zero = np.zeros(self.dim)
        X0, J0 = self._evaluate(x, u, zero)
        end0 = X0[(H - 1) * nx :]
        if deviation:
            reference = end0
            w = self._previous
            if w is None or not safe_norm(w) > 0:
                w = self._push(rng.standard_normal(self.dim))
                if w is None:
                    return zero
            X, J = self._evaluate(x, u, w)
        else:
            reference, _ = self.context.goal()
            reference = np.asarray(reference, float)
            w, X, J = zero, X0, J0
        best_w, best_value = None, -math.inf
        for _ in range(self.iterations + 1):
            end, J_end = X[(H - 1) * nx :], J[(H - 1) * nx :]
            d = end - reference
            step = self._push(J_end.T @ (P @ d))
            if step is None:
                # At a stationary point (the goal, for the Lyapunov objective) any direction is as good.
                step = self._previous
                if step is None:
                    step = self._push(rng.standard_normal(self.dim))
                if step is None:
                    break
            w = step
            X, J = self._evaluate(x, u, w)
            d = X[(H - 1) * nx :] - reference
            value = float(d @ P @ d)
            if not math.isfinite(value):  # the push overflows the lookahead: as harmful as it gets
                value = math.inf
            if value > best_value or best_w is None:
                best_w, best_value = w, value
        return best_w if best_w is not None else zero
