"""Torque-controlled manipulator environment over a Pinocchio model."""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from etmpc_gym._validation import (
    ArgumentTypeError,
    check_reset_options,
    choice,
    real_number,
    real_vector,
)
from etmpc_gym.cost import QuadraticCost
from etmpc_gym.disturbance_context import DisturbanceContext, is_state_aware
from etmpc_gym.disturbances import (
    DISTURBANCES,
    Disturbance,
    NoDisturbance,
    check_sample,
    make_disturbance,
)
from etmpc_gym.dynamics import Plant
from etmpc_gym.robots import Robot, load_robot, start_towards_goal
from etmpc_gym.viewer.env_view import Rendering
from etmpc_gym.viewer.options import MAX_FRAME_SIZE, RENDER_MODES, check_render_arguments

__all__ = [
    "DISTURBANCE_TARGETS",
    "MAX_FRAME_SIZE",
    "MAX_SAFETY_FACTOR",
    "ManipulatorEnv",
]

DISTURBANCE_TARGETS = ("velocity", "state")
#: The largest safety envelope, as a multiple of X: beyond it the envelope's corners are no longer a
#: meaningful stop (and an `inf` factor would never stop a diverging run).
MAX_SAFETY_FACTOR = 1e6
_FLOAT64, _FLOAT32 = np.dtype(np.float64), np.dtype(np.float32)  # native byte order: the fast path's


class ManipulatorEnv(Rendering, gym.Env[np.ndarray, np.ndarray]):
    """A fixed-base manipulator driven by joint torques, with a bounded additive disturbance.

    ## Description
    The robot is any `example-robot-data` arm (or URDF) accepted by `etmpc_gym.robots.load_robot`. The task
    is to bring the state `x = [q, v]` from the robot's start state to its goal state and hold it there,
    within the state constraint box `X` (position and velocity limits) and the input box `U` (torque
    limits). The robust NMPC of `etmpc_gym.mpc` is built from the same model and the same weights.

    ## Dynamics
    `time_model="discrete"` (default): `x_{k+1} = F(x_k, u_k) + w_k`, `F` one RK4 step of
    `dx/dt = [v, aba(q, v, u)]` over `dt` (`pin.aba`). `time_model="continuous"`:
    `dx/dt = f(x, u) + w(t)` integrated with `substeps` RK4 steps per control period, `w` drawn per
    sub-step. See `etmpc_gym.dynamics`.

    ## Disturbances
    `disturbance=` a name of `etmpc_gym.disturbances.DISTURBANCES` (`"none"`, `"uniform"` (ball), `"box"`,
    `"sinusoidal"`, `"bias"`, `"impulse"`, `"gaussian"`) with `disturbance_bound=` (the supremum of
    `||w||`), or a `Disturbance` object; `"corners"` (a random corner of the box each step) and
    `"adversarial"` (the worst case within the bound, `etmpc_gym.adversary`) too. A disturbance that
    declares `state_aware = True` is bound to the plant (`bind(DisturbanceContext)`) and sampled as
    `sample(rng, t, x, u)` with the state and the applied input (`etmpc_gym.disturbances`). It acts on
    the joint velocities (`disturbance_target="velocity"`, torque-like; `w = [0, w_v]`) or on the whole
    state (`"state"`). Its bound is
    `env.unwrapped.disturbance_bound`; the applied `w` is `info["disturbance"]` (shape `(nx,)` in discrete
    time, `(substeps, nx)` in continuous time). All randomness comes from `env.np_random`. A `Disturbance`
    object is copied (`copy.deepcopy`; `env.unwrapped.disturbance` is the copy), so that one object can
    configure several environments (`gym.make_vec` hands the same arguments to each) without one's reset
    overwriting the per-episode state (phases, bias) of another. Every sample of
    a user object is checked: a wrong shape, a non-finite entry or a norm above its `bound` raises
    `ValueError` naming the disturbance and what it returned (it is never clipped silently).

    ## Action Space
    `Box(-tau_max, tau_max, (nv,), float64)` = U. A torque outside U saturates like a real actuator: it is
    clipped and `info["action_clipped"]` is `True`. A wrong shape or a non-finite entry raises
    `ValueError`.

    ## Observation Space
    `Box(-inf, inf, (2 nv,), float64)`: the state `[q, v]` (rad or m, rad/s or m/s), never clipped.

    ## Rewards
    `r = -L(x_k, u_k) dt` with `L` the quadratic stage cost of `etmpc_gym.cost.QuadraticCost` on the error to
    the goal (`x_k` the state before the step, `u_k` the applied torque, `u_g` the goal's gravity torque).
    Default `Q = diag(1 per position, 0.1 per velocity)`, `R = diag(0.1 / tau_max^2)`. `info` holds
    `reward_state` and `reward_control` (each `-term dt`).

    ## Starting State
    The start state `x_s = x_goal + start_fraction (robot.x_start - x_goal)`: the robot's own start with the
    default `start_fraction=1` (the paper's arm: `[pi/2, 0, 0, 0]`), the goal with 0, in between on the
    segment. `env.unwrapped.robot` is the robot with `x_start = x_s`, so an NMPC built for the environment
    (`RobustNMPC.for_env`, the trigger environments) designs its regions over that start too (an arm whose
    own start lies outside the robust OCP's feasible set, e.g. Panda at a small disturbance, gets a start
    inside it). Plus `U(-reset_noise_scale, reset_noise_scale)` on every coordinate (default 0: a
    deterministic start). `reset(options={"state": x0})` starts at `x0`.

    ## Episode End
    `terminated` when the state becomes non-finite (a huge but finite state overflows to `inf`, it never
    raises) or leaves the safety envelope: `X` scaled by
    `safety_factor` about its centre (`info["diverged"]` is `True`). Truncation comes from the registration's
    `max_episode_steps` (200 steps, 10 s at the default `dt`).

    ## Info
    Every step: `distance` (`||x - x_goal||`), `constraint_violation` (Euclidean distance from `x` to `X`,
    0 inside), `disturbance`, `action_clipped`, `diverged`, `reward_state`, `reward_control`, `time`.

    ## Arguments
    `robot` (name, URDF path or `Robot`), `dt=0.05`, `time_model="discrete"`, `substeps=None`,
    `disturbance="none"`, `disturbance_bound=None`, `disturbance_target="velocity"`,
    `disturbance_kwargs=None`, `Q=None`, `R=None`, `start_fraction=1.0` (in `[0, 1]`),
    `reset_noise_scale=0.0`, `safety_factor=10.0`,
    `render_mode=None` (or `"rgb_array"`, `"human"`), `width=480`, `height=480`, `renderer="stick"` (or
    `"mesh"`); rendering is `etmpc_gym.viewer.env_view`'s.

    ## Version History
    - v0: initial release.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": list(RENDER_MODES), "render_fps": 20}
    #: Whether the goal moves within or between episodes (a task environment): a controller of it must follow.
    goal_conditioned: ClassVar[bool] = False
    #: The keys `reset(options=...)` takes; any other key is refused (a subclass that takes more, e.g. a
    #: goal, pops its own before calling this `reset`, or extends the tuple).
    RESET_OPTIONS: ClassVar[tuple[str, ...]] = ("state",)

    def __init__(
        self,
        robot: str | Robot,
        *,
        dt: float = 0.05,
        time_model: str = "discrete",
        substeps: int | None = None,
        disturbance: str | Disturbance | None = "none",
        disturbance_bound: float | None = None,
        disturbance_target: str = "velocity",
        disturbance_kwargs: dict[str, Any] | None = None,
        Q: np.ndarray | list | None = None,
        R: np.ndarray | list | None = None,
        start_fraction: float = 1.0,
        reset_noise_scale: float = 0.0,
        safety_factor: float = 10.0,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        renderer: str = "stick",
    ) -> None:
        if not isinstance(robot, Robot | str | os.PathLike):
            raise ArgumentTypeError(
                f"robot must be a name (e.g. 'two_link'), a URDF path or a Robot, got {type(robot).__name__} "
                f"{robot!r:.60}"
            )
        start_fraction = real_number(start_fraction, "start_fraction", 0.0, 1.0)
        own = robot if isinstance(robot, Robot) else load_robot(robot)
        self.robot = start_towards_goal(own, start_fraction)
        self.start_fraction = start_fraction
        self.plant = Plant(self.robot.model, dt, time_model, substeps)
        self.dt = self.plant.dt
        self.time_model = time_model
        self.cost = QuadraticCost.for_robot(self.robot, Q, R)
        choice(disturbance_target, DISTURBANCE_TARGETS, "disturbance_target")
        if disturbance_kwargs is not None and not isinstance(disturbance_kwargs, Mapping):
            raise ArgumentTypeError(
                f"disturbance_kwargs must be a dict of the disturbance's arguments or None, got "
                f"{type(disturbance_kwargs).__name__} {disturbance_kwargs!r:.60}"
            )
        self.disturbance = _own_copy(
            make_disturbance(disturbance, disturbance_bound, **(disturbance_kwargs or {}))
        )
        self.disturbance_target = disturbance_target
        reset_noise_scale = real_number(reset_noise_scale, "reset_noise_scale", 0.0)
        safety_factor = real_number(safety_factor, "safety_factor", 1.0, MAX_SAFETY_FACTOR)
        self.reset_noise_scale = reset_noise_scale
        self.render_mode, self._width, self._height, self._renderer_kind = check_render_arguments(
            render_mode, self.metadata["render_modes"], width, height, renderer
        )
        self._renderer: Any = None

        nv, nx = self.robot.nv, self.robot.nx
        self.action_space = spaces.Box(self.robot.u_min, self.robot.u_max, (nv,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (nx,), np.float64)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}

        self.x_min, self.x_max = self.robot.x_min, self.robot.x_max
        centre, half = (self.x_max + self.x_min) / 2, (self.x_max - self.x_min) / 2
        self.envelope_min, self.envelope_max = centre - safety_factor * half, centre + safety_factor * half
        self._u_min, self._u_max = self.robot.u_min, self.robot.u_max
        self._u_bounds = (self._u_min.tolist(), self._u_max.tolist())
        self._x_bounds = (self.x_min.tolist(), self.x_max.tolist())
        self._x_goal = self.cost.x_goal.tolist()
        self._envelope_bounds = (self.envelope_min.tolist(), self.envelope_max.tolist())
        self._w_dim = nv if disturbance_target == "velocity" else nx
        self._nv = nv
        self._u_shape = (nv,)
        self._state = np.array(self.robot.x_start, dtype=float)
        self._time = 0.0
        #: `L(x, u)` of the last step (the input after saturation), for wrappers that accumulate it.
        self.stage_cost = 0.0
        #: Set to `True` to get `info["substep_states"]` (the state after every plant sub-step).
        self.record_substeps = False
        self._attach_disturbance()

    # -- public read-only views -------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """A copy of the current state `[q, v]`."""
        return self._state.copy()

    @property
    def time(self) -> float:
        """Time since reset, in seconds."""
        return self._time

    @property
    def disturbance_bound(self) -> float:
        """The bound on `||w||` (the paper's `gamma_d`, or `gamma_sup` in continuous time)."""
        return float(self.disturbance.bound)

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset to the start state (or `options["state"]`); see the class docstring."""
        super().reset(seed=seed)
        options = check_reset_options(options, self.RESET_OPTIONS)
        if "state" in options:
            x0 = real_vector(options["state"], self.robot.nx, "options['state']")
        else:
            x0 = np.array(self.robot.x_start, dtype=float)
            if self.reset_noise_scale > 0:
                x0 += self.np_random.uniform(-self.reset_noise_scale, self.reset_noise_scale, x0.shape)
        self._state = x0
        self._time = 0.0
        self.disturbance.reset(self.np_random, self._w_dim)
        if self.render_mode == "human":
            self.render()
        return self._state.copy(), {"distance": self._measure(x0)[0]}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply a torque for one control period; see the class docstring."""
        u, clipped = self._saturate(action)
        x = self._state
        state_cost, control_cost = self.cost.terms(x, u)
        path = np.empty((self.plant.substeps, 2 * self._nv)) if self.record_substeps else None
        x_next, w = self.plant.step(x, u, self._time, self._disturbance_fn, path, self._reads_state)
        self._state = x_next
        self._time += self.dt
        self.stage_cost = state_cost + control_cost
        distance, violation, diverged = self._measure(x_next)
        dt = self.dt
        info = {
            "distance": distance,
            "constraint_violation": violation,
            "diverged": diverged,
            "time": self._time,
            "disturbance": w,
            "action_clipped": clipped,
            "reward_state": -state_cost * dt,
            "reward_control": -control_cost * dt,
        }
        if path is not None:
            info["substep_states"] = path
        if self.render_mode == "human":
            self.render()
        return x_next.copy(), -(state_cost + control_cost) * dt, diverged, False, info

    # -- helpers shared with the trigger environments ----------------------------------------------
    def _saturate(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        # The usual action, a float64 or float32 array of the right shape (a policy's, a space's sample),
        # skips numpy's generic conversion; anything else goes through it and the shape check.
        dtype = getattr(action, "dtype", None)
        if type(action) is np.ndarray and action.shape == self._u_shape and dtype is _FLOAT64:
            u = action
        elif type(action) is np.ndarray and action.shape == self._u_shape and dtype is _FLOAT32:
            u = action.astype(np.float64)
        else:
            u = real_vector(action, self._nv, "action", shape_only=True)
            if u.shape != self._u_shape:
                raise ValueError(
                    f"action must be a torque vector of shape ({self._nv},), got shape {np.shape(action)}"
                )
        # Plain-Python comparisons in a loop (see `_measure`); NaN fails both, so it never passes.
        low, high = self._u_bounds
        for value, lo, hi in zip(u.tolist(), low, high):
            if not lo <= value <= hi:
                break
        else:
            return u, False
        if not np.isfinite(u).all():
            raise ValueError(f"action must be finite (shape ({self._nv},)), got {u}")
        return np.minimum(np.maximum(u, self._u_min), self._u_max), True

    def set_disturbance(
        self,
        disturbance: str | Disturbance | None,
        disturbance_bound: float | None = None,
        disturbance_kwargs: dict[str, Any] | None = None,
    ) -> None:
        """Replace the disturbance (same arguments as the constructor's); it applies from the next reset.

        For running a controller designed for one disturbance against another (a falsification at a
        bound above the design's, say): a trigger environment's NMPC keeps the bound it was designed for.
        """
        self.disturbance = _own_copy(
            make_disturbance(disturbance, disturbance_bound, **(disturbance_kwargs or {}))
        )
        self._attach_disturbance()

    def _attach_disturbance(self) -> None:
        nominal = isinstance(self.disturbance, NoDisturbance)
        # A user object's samples are checked at every call; the built-ins hold their bound by construction.
        self._check_samples = type(self.disturbance) not in DISTURBANCES.values()
        # A state-aware disturbance (`state_aware = True`, e.g. the adversary) is told about the plant once
        # and then sees the state and the input at every sample; the others are called as `sample(rng, t)`.
        self._reads_state = is_state_aware(self.disturbance)
        if self._reads_state:
            bind = getattr(self.disturbance, "bind", None)
            if bind is not None:
                bind(self._disturbance_context())
            self._disturbance_fn = self._sample_disturbance_state
        else:
            self._disturbance_fn = None if nominal else self._sample_disturbance

    def _sample_disturbance(self, t: float) -> np.ndarray:
        return self._as_state_disturbance(self.disturbance.sample(self.np_random, t), t)

    def _sample_disturbance_state(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._as_state_disturbance(self.disturbance.sample(self.np_random, t, x, u), t)

    def _as_state_disturbance(self, w: Any, t: float) -> np.ndarray:
        """A sample checked (where the disturbance is not built in) and placed on the state `(nx,)`."""
        if self._check_samples:
            w = check_sample(self.disturbance, w, self._w_dim, t)
        if self._w_dim == self._nv:
            full = np.zeros(2 * self._nv)
            full[self._nv :] = w
            return full
        return np.asarray(w, dtype=float)

    def _disturbance_context(self) -> DisturbanceContext:
        """The plant as a state-aware disturbance sees it (read live: a task may move the goal)."""
        return DisturbanceContext(
            model=self.robot.model,
            dt=self.dt,
            time_model=self.time_model,
            substeps=self.plant.substeps,
            target=self.disturbance_target,
            x_min=self.x_min.copy(),
            x_max=self.x_max.copy(),
            u_min=np.array(self._u_min),
            u_max=np.array(self._u_max),
            Q=self.cost.Q.copy(),
            R=self.cost.R.copy(),
            goal=lambda: (self.cost.x_goal, self.cost.u_goal),
        )

    def _measure(self, x: np.ndarray) -> tuple[float, float, bool]:
        """Distance to the goal, distance to X (0 inside) and whether `x` left the safety envelope.

        Plain-Python floats in `for` loops: for a handful of joints numpy's per-call overhead costs more
        than the arithmetic, and a loop is cheaper than a generator expression.
        """
        values = x.tolist()
        total = 0.0
        for a, b in zip(values, self._x_goal):
            d = a - b
            total += d * d  # d * d, not d ** 2: a huge but finite state overflows to inf, never raises
        distance = math.sqrt(total)
        low, high = self._x_bounds
        for a, lo, hi in zip(values, low, high):
            if not lo <= a <= hi:  # NaN fails every comparison: a non-finite state is never inside
                break
        else:
            return distance, 0.0, False
        if not math.isfinite(distance):
            return distance, math.inf, True
        total = 0.0
        for a, lo, hi in zip(values, low, high):
            if a < lo:
                total += (lo - a) * (lo - a)
            elif a > hi:
                total += (a - hi) * (a - hi)
        low, high = self._envelope_bounds
        for a, lo, hi in zip(values, low, high):
            if not lo <= a <= hi:
                return distance, math.sqrt(total), True
        return distance, math.sqrt(total), False


def _own_copy(disturbance: Disturbance) -> Disturbance:
    """A private copy of `disturbance`: its per-episode state (phases, bias) is this environment's alone.

    An object that cannot be copied (it holds a lock, a file, ...) is used as it is, as before.
    """
    try:
        return copy.deepcopy(disturbance)
    except Exception:  # deepcopy raises whatever the object's own __deepcopy__ or __reduce_ex__ raises
        return disturbance
