"""Tasks that keep the arm moving: random starts and goals, goal switches, trajectory tracking.

A `Task` is one episode's start and reference, drawn from the environment's `np_random` (same seed, same
task), and owned by the torque environment (`etmpc_gym.envs.reach.ReachEnv`). Its reference at time `t` is
a state `x_ref(t)` and an input `u_ref(t)`; the stage cost, the reward and the NMPC follow it.

- `"reach"`: a goal at rest `x_g = [q_g, 0]`, `u_ref = g(q_g)` (gravity compensation, which makes the goal
  an equilibrium). With `goal_period` (seconds) a new goal is drawn every `goal_period` s; with
  `goal_tolerance` a new goal is drawn as soon as `||x - x_g|| <= goal_tolerance`.
- `"track"`: a smooth joint-space trajectory, a sum of sinusoids
  `q_ref(t) = q_c + sum_i a_i sin(2 pi f_i t + phi_i)` (per joint), `v_ref = dq_ref/dt`,
  `u_ref = RNEA(q_ref, v_ref, dv_ref/dt)` (the torque that makes the model follow it exactly in
  continuous time).

Distributions (`TaskSampler`), per joint `i`, with `c` the robot's own goal configuration and the
workspace box `W = [c - spread, c + spread] ∩ [q_min + margin, q_max - margin]`:

- start `q_0 ~ U(W)`, at rest;
- goal `q_g ~ U([q - reach, q + reach] ∩ W)` about the start `q = q_0` (a switch: about the previous
  goal);
- tracking: centre `q_c ~ U(W shrunk by amplitude)`, `n_components` sinusoids with amplitudes
  `a_i ~ U(0, amplitude / n_components)`, frequencies `f_i ~ U(f_min, f_max)` Hz, phases
  `phi_i ~ U(0, 2 pi)`; the episode starts on the reference, `x_0 = x_ref(0)`.

With an `admissible` check (`TaskSampler.set_admissible`: of a start's or goal's positions when reaching,
of the whole trajectory when tracking) a draw it refuses is drawn again from the same generator (rejection
sampling: the accepted ones are uniform over the admissible part, and the same seed gives the same tasks).
An NMPC with a feedback tube guarantees its constraints only for goals inside its design region shrunk by
its tube (`etmpc_gym.mpc.tube_goal_set.goal_guard`); `etmpc_gym.mpc.tube_goal_set.goal_region(sampler)` is
the sampler's own box, for designing the tube over it (`MPCSettings(feedback_goal_region=...)`). Tracking,
`TaskSampler.sweep` is the region every reference stays in for all time, `sweep_region(sampler)` the tube's
design region made from it, and `reference_guard(mpc)` the check of a trajectory against its guarantee.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from etmpc_gym.robots import Robot

__all__ = ["MAX_DRAWS", "TASK_MODES", "Task", "TaskSampler"]

#: The task kinds: a goal at rest (optionally switching) or a trajectory to track.
TASK_MODES = ("reach", "track")
#: Draws of a start or goal before `TaskSampler` gives up on its `admissible` check.
MAX_DRAWS = 1000


def _gravity(robot: Robot, q: np.ndarray) -> np.ndarray:
    import pinocchio as pin

    return pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q).copy()


@dataclass(frozen=True, eq=False)
class Task:
    """One episode's task (see the module docstring).

    Attributes:
        mode: One of `TASK_MODES`.
        start: The start state `(nx,)`.
        goal: The current goal state (`"reach"`), or the centre of the trajectory at rest (`"track"`).
        amplitudes: `"track"`: `(n_components, nq)` amplitudes (rad); empty for `"reach"`.
        frequencies: `"track"`: `(n_components, nq)` frequencies (Hz).
        phases: `"track"`: `(n_components, nq)` phases (rad).
    """

    mode: str
    start: np.ndarray
    goal: np.ndarray
    amplitudes: np.ndarray
    frequencies: np.ndarray
    phases: np.ndarray

    def reference(self, robot: Robot, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`(x_ref, u_ref)` at time(s) `t`: `(nx,)`, `(nu,)` for a scalar `t`, `(n, nx)`, `(n, nu)` else."""
        times = np.atleast_1d(np.asarray(t, dtype=float))
        nq = robot.nq
        if self.mode == "reach":
            x = np.tile(self.goal, (times.size, 1))
            u = np.tile(_gravity(robot, self.goal[:nq]), (times.size, 1))
        else:
            import pinocchio as pin

            w = 2 * math.pi * self.frequencies  # (K, nq)
            arg = w[None] * times[:, None, None] + self.phases[None]  # (n, K, nq)
            q = self.goal[:nq] + np.sum(self.amplitudes * np.sin(arg), axis=1)
            v = np.sum(self.amplitudes * w * np.cos(arg), axis=1)
            a = -np.sum(self.amplitudes * w * w * np.sin(arg), axis=1)
            data = robot.model.createData()
            u = np.array([pin.rnea(robot.model, data, qi, vi, ai) for qi, vi, ai in zip(q, v, a)])
            x = np.concatenate([q, v], axis=1)
        if np.ndim(t) == 0:
            return x[0], u[0]
        return x, u

    def window(self, robot: Robot, t: float, horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The reference over an NMPC horizon from `t`: `x_ref (N + 1, nx)` and `u_ref (N, nu)`."""
        x, u = self.reference(robot, t + dt * np.arange(horizon + 1))
        return x, u[:horizon]

    def with_goal(self, goal: np.ndarray) -> Task:
        """The same task with another goal (a switch)."""
        return Task(
            self.mode,
            self.start,
            np.asarray(goal, dtype=float),
            self.amplitudes,
            self.frequencies,
            self.phases,
        )


class TaskSampler:
    """Draws tasks from the distributions of the module docstring.

    Args:
        robot: The robot.
        mode: One of `TASK_MODES`.
        spread: Half-width (rad, per joint; a scalar or `(nq,)`) of the workspace box about the robot's
            goal configuration.
        reach: Half-width (rad) of the box a goal is drawn from about the start (or the previous goal).
        margin: Inset (rad) of the workspace box from the position limits (the NMPC's tightening is added
            by the trigger environments).
        amplitude: `"track"`: the largest total amplitude (rad) of the sum of sinusoids, per joint.
        frequency_range: `"track"`: `(f_min, f_max)` in Hz.
        n_components: `"track"`: sinusoids per joint (>= 1).

    Raises:
        ValueError: On a bad mode, a negative or non-finite size, an empty workspace box.
    """

    def __init__(
        self,
        robot: Robot,
        mode: str = "reach",
        *,
        spread: float | np.ndarray = 0.8,
        reach: float = 0.8,
        margin: float = 0.1,
        amplitude: float = 0.3,
        frequency_range: tuple[float, float] = (0.1, 0.4),
        n_components: int = 2,
    ) -> None:
        if mode not in TASK_MODES:
            raise ValueError(f"task must be one of {TASK_MODES}, got {mode!r}")
        nq = robot.nq
        spread_a = np.broadcast_to(np.asarray(spread, dtype=float), (nq,)).copy()
        for name, value in (
            ("spread", spread_a),
            ("reach", reach),
            ("margin", margin),
            ("amplitude", amplitude),
        ):
            if not (np.all(np.isfinite(value)) and np.all(np.asarray(value) >= 0)):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        f_min, f_max = (float(f) for f in frequency_range)
        if not (math.isfinite(f_min) and math.isfinite(f_max) and 0 <= f_min <= f_max):
            raise ValueError(
                f"frequency_range must be (f_min, f_max) with 0 <= f_min <= f_max, got {frequency_range!r}"
            )
        if isinstance(n_components, bool) or int(n_components) != n_components or n_components < 1:
            raise ValueError(f"n_components must be an integer >= 1, got {n_components!r}")
        self.robot, self.mode = robot, mode
        self.spread, self.reach, self.margin = spread_a, float(reach), float(margin)
        self.amplitude, self.frequency_range = float(amplitude), (f_min, f_max)
        self.n_components = int(n_components)
        self.centre = np.array(robot.x_goal[:nq], dtype=float)
        self.set_tightening(0.0)
        self.admissible: Callable[[np.ndarray], bool] | None = None

    def workspace(self, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """The workspace box `W` with its positions `radius` further from the limits: `(low, high)`.

        Raises:
            ValueError: If the box is empty.
        """
        inset = self.margin + float(radius)
        lo = np.maximum(self.centre - self.spread, self.robot.q_min + inset)
        hi = np.minimum(self.centre + self.spread, self.robot.q_max - inset)
        if np.any(lo > hi):
            raise ValueError(self._empty_message(np.flatnonzero(lo > hi), float(radius)))
        return lo, hi

    def sweep(self, radius: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The region every tracked reference stays in, over all time: `(low, high, speed, acceleration)`.

        Per joint: the positions `[low, high]` (the centres' box, `W` shrunk by `amplitude` or its middle,
        widened by `amplitude`), and the largest speed `amplitude 2 pi f_max` and acceleration
        `amplitude (2 pi f_max)^2` of a sum of sinusoids whose amplitudes add up to at most `amplitude`.
        It is known before any episode (the sampler's bounds give it), and the tube of a tracking task is
        designed over it (`etmpc_gym.mpc.tube_goal_set.sweep_region`).

        Args:
            radius: As `workspace`'s (the positions `radius` further from the limits).

        Raises:
            ValueError: For a reaching sampler (its references are goals at rest: `workspace`), or an
                empty workspace box.
        """
        if self.mode != "track":
            raise ValueError(f"sweep() is the region of tracked references (task='track'), not {self.mode!r}")
        low, high = self.workspace(radius)
        lo, hi = self._centre_box(low, high)
        w = 2 * math.pi * self.frequency_range[1]
        nq = self.robot.nq
        speed = np.full(nq, self.amplitude * w)
        return lo - self.amplitude, hi + self.amplitude, speed, speed * w

    def _centre_box(self, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box the trajectories' centres are drawn from: `[low, high]` shrunk by `amplitude`."""
        middle = (low + high) / 2
        return np.minimum(low + self.amplitude, middle), np.maximum(high - self.amplitude, middle)

    def set_tightening(self, radius: float) -> None:
        """Keep every sampled position `radius` further from the limits (the NMPC's largest tightening).

        Raises:
            ValueError: If the workspace box becomes empty.
        """
        self.low, self.high = self.workspace(radius)

    def set_admissible(self, admissible: Callable[[Any], bool] | None) -> None:
        """Draw only the tasks `admissible` accepts (`None`: every draw).

        Reaching: `admissible(q)` checks a start's or a goal's positions `(nq,)`; tracking:
        `admissible(task)` checks a whole trajectory (a `Task`). A rejected draw is drawn again from the
        same generator, up to `MAX_DRAWS` times (same seed, same tasks). With a feedback tube,
        `etmpc_gym.mpc.tube_goal_set.goal_guard(mpc)` (reaching) and `reference_guard(mpc)`
        (tracking) are the checks of its guarantee.

        Raises:
            TypeError: If `admissible` is neither `None` nor callable.
        """
        if admissible is not None and not callable(admissible):
            what = "q -> bool" if self.mode == "reach" else "Task -> bool"
            raise TypeError(f"admissible must be None or a callable {what}, got {type(admissible).__name__}")
        self.admissible = admissible

    def _draw(self, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, what: str) -> np.ndarray:
        """A uniform point of `[lo, hi]` that `admissible` accepts (module docstring)."""
        q = rng.uniform(lo, hi)
        if self.admissible is None:
            return q
        for _ in range(MAX_DRAWS - 1):
            if self.admissible(q):
                return q
            q = rng.uniform(lo, hi)
        if self.admissible(q):
            return q
        raise ValueError(
            f"no admissible {what} in {MAX_DRAWS} draws from [{lo}, {hi}]: the NMPC's guarantee (its design "
            "region shrunk by its tube) covers too little of the task's box; design the tube over the task's "
            "goal set (MPCSettings(feedback_goal_region=...)) or draw from a smaller box (spread=, reach=)"
        )

    def _empty_message(self, joints: np.ndarray, radius: float) -> str:
        """Which joints have no room left, by name and limits, and what to change."""
        robot = self.robot
        names = robot.joint_names  # one 1-DoF joint per coordinate, in order
        rows = ", ".join(
            f"{names[i]} [{robot.q_min[i]:.4g}, {robot.q_max[i]:.4g}] (goal {self.centre[i]:.4g})"
            for i in joints
        )
        tightening = f" plus the NMPC's tightening {radius:.3g}" if radius > 0 else ""
        return (
            f"the workspace box is empty for joint(s) {rows}: their limits shrunk by margin={self.margin:g}"
            f"{tightening} leave no room (spread={self.spread[joints].max():g} about the goal); pass a "
            "smaller margin=, a spread= that reaches into the shrunk limits, or lock those joints"
        )

    def sample(self, rng: np.random.Generator) -> Task:
        """A task: start, goal, and (`"track"`) the trajectory."""
        nq = self.robot.nq
        zeros = np.zeros(nq)
        empty = np.zeros((0, nq))
        if self.mode == "reach":
            q0 = self._draw(rng, self.low, self.high, "start")
            start = np.concatenate([q0, zeros])
            return Task("reach", start, self.next_goal(rng, start), empty, empty, empty)
        for _ in range(MAX_DRAWS):
            task = self._trajectory(rng)
            if self.admissible is None or self.admissible(task):
                return task
        raise ValueError(
            f"no admissible trajectory in {MAX_DRAWS} draws: the NMPC's guarantee (its design region shrunk "
            "by its tube) covers too little of the task's sweep; design the tube over the sweep "
            "(etmpc_gym.mpc.tube_goal_set.sweep_region) or draw smaller trajectories (spread=, amplitude=)"
        )

    def _trajectory(self, rng: np.random.Generator) -> Task:
        """One tracking task, drawn from the module docstring's distribution."""
        nq, k = self.robot.nq, self.n_components
        lo, hi = self._centre_box(self.low, self.high)
        centre = rng.uniform(lo, hi)
        amplitudes = rng.uniform(0.0, self.amplitude / k, (k, nq))
        frequencies = rng.uniform(*self.frequency_range, (k, nq))
        phases = rng.uniform(0.0, 2 * math.pi, (k, nq))
        task = Task(
            "track", np.zeros(2 * nq), np.concatenate([centre, np.zeros(nq)]), amplitudes, frequencies, phases
        )
        x0, _ = task.reference(self.robot, 0.0)
        return Task("track", x0, task.goal, amplitudes, frequencies, phases)

    def next_goal(self, rng: np.random.Generator, about: np.ndarray) -> np.ndarray:
        """A goal at rest drawn about the state `about` (the start, or the previous goal)."""
        q = np.asarray(about, dtype=float)[: self.robot.nq]
        lo = np.clip(q - self.reach, self.low, self.high)
        hi = np.clip(q + self.reach, self.low, self.high)
        return np.concatenate([self._draw(rng, lo, hi, "goal"), np.zeros(self.robot.nq)])
