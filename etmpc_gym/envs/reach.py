"""Goal-conditioned environments: a new start and goal every episode, goal switches, trajectory tracking."""

from __future__ import annotations

import inspect
import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from etmpc_gym._validation import real_vector
from etmpc_gym.cost import QuadraticCost
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.robots import Robot
from etmpc_gym.tasks import Task, TaskSampler

__all__ = ["TASK_DISTRIBUTION_ARGS", "ReachEnv"]

#: The keyword arguments of `TaskSampler` after the robot and the mode: the task distribution.
TASK_DISTRIBUTION_ARGS = tuple(inspect.signature(TaskSampler).parameters)[2:]


class ReachEnv(ManipulatorEnv):
    """A manipulator that reaches a new goal every episode, or tracks a trajectory (`etmpc_gym/...Reach-v0`).

    ## Description
    The torque environment of `ManipulatorEnv` with a `Task` (`etmpc_gym.tasks`) drawn at every reset from
    `env.np_random` (same seed, same task): a start and a goal at rest (`task="reach"`), optionally a new
    goal every `goal_period` seconds or as soon as the goal is reached (`goal_tolerance`), or a sum of
    sinusoids to track (`task="track"`). The distributions are those of `etmpc_gym.tasks.TaskSampler`:
    per joint, start `q_0 ~ U(W)`, goal `q_g ~ U([q_0 - reach, q_0 + reach] ∩ W)` with the workspace box
    `W = [c - spread, c + spread] ∩ [q_min + margin, q_max - margin]` about the robot's own goal
    configuration `c`, velocities 0. `env.sampler.set_admissible(check)` restricts the draws to the
    configurations `check(q)` accepts (rejection from the same generator: same seed, same tasks); with an
    NMPC whose feedback tube covers the task's goal set, `etmpc_gym.mpc.tube_goal_set.goal_guard(mpc)` is
    the check of its guarantee and `goal_region(env.sampler)` the goal set to design it over.

    ## Dynamics, Disturbances, Action Space, Episode End
    As in `ManipulatorEnv`.

    ## Observation Space
    `Box(-inf, inf, (2 nx,), float64)`: `[x, x_ref]`, the state and the current reference state (the goal
    `[q_g, 0]`, or the trajectory's `[q_ref(t), v_ref(t)]`); `env.unwrapped.obs_slices` names them
    (`"x"`, `"goal"`).

    ## Rewards
    `r = -L(x_k, u_k) dt` on the error to the reference at the step's start: `x_ref(t_k)` and
    `u_ref(t_k)` (the goal's gravity torque, or the trajectory's inverse dynamics).

    ## Starting State
    The task's start (tracking: on the trajectory, `x_0 = x_ref(0)`). `reset(options=...)`: `"goal"` a
    goal state `(nx,)` or configuration `(nq,)` (at rest), `"state"` a start state; either replaces the
    sampled one (a given goal is not checked against `W`, only for shape and finiteness).

    ## Info
    The keys of `ManipulatorEnv` (`distance` to the current reference; tracking: to the reference at the
    step's end, the one `goal` holds), plus `goal` (the current reference state) and `goal_switched` (a
    new goal was drawn after this step).

    ## Arguments
    `robot`, `task="reach"` (or `"track"`), `goal_period=None` (seconds, > 0), `goal_tolerance=None` (> 0),
    the task distribution's arguments of `TaskSampler` (`TASK_DISTRIBUTION_ARGS`: `spread=0.8`,
    `reach=0.8`, `margin=0.1` (rad), `amplitude=0.3` (rad), `frequency_range=(0.1, 0.4)` (Hz),
    `n_components=2`), and every argument of `ManipulatorEnv`
    except `reset_noise_scale` and `start_fraction`.

    ## Version History
    - v0: initial release.
    """

    goal_conditioned: ClassVar[bool] = True
    RESET_OPTIONS: ClassVar[tuple[str, ...]] = ("state", "goal")

    def __init__(
        self,
        robot: str | Robot,
        *,
        task: str = "reach",
        goal_period: float | None = None,
        goal_tolerance: float | None = None,
        **kwargs: Any,
    ) -> None:
        for name in ("reset_noise_scale", "start_fraction"):
            if name in kwargs:
                raise ValueError(f"ReachEnv draws its starts from its tasks; {name} does not apply")
        # The task distribution's arguments (and their defaults) are TaskSampler's own, defined once there.
        distribution = {k: kwargs.pop(k) for k in TASK_DISTRIBUTION_ARGS if k in kwargs}
        super().__init__(robot, **kwargs)
        for name, value in (("goal_period", goal_period), ("goal_tolerance", goal_tolerance)):
            if value is not None and not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise ValueError(f"{name} must be None or a finite number > 0, got {value!r}")
        if task == "track" and (goal_period is not None or goal_tolerance is not None):
            raise ValueError("goal_period and goal_tolerance apply to task='reach' only")
        self.sampler = TaskSampler(self.robot, task, **distribution)
        self.task_mode = task
        self.goal_period = None if goal_period is None else float(goal_period)
        self.goal_tolerance = None if goal_tolerance is None else float(goal_tolerance)
        nx = self.robot.nx
        self.observation_space = spaces.Box(-np.inf, np.inf, (2 * nx,), np.float64)
        self.obs_slices: dict[str, slice] = {"x": slice(0, nx), "goal": slice(nx, 2 * nx)}
        #: `False` inside a `ReachTriggerEnv`: observations are the state alone (that environment's own
        #: observation carries the goal).
        self.observe_goal = True
        # Until the first reset: the robot's own goal, held (no randomness outside reset's np_random).
        nq, goal = self.robot.nq, np.array(self.robot.x_goal, dtype=float)
        still = np.zeros((1, nq))
        self.task: Task = Task(task, goal.copy(), goal, still, still, still)
        self._state = goal.copy()
        self._next_switch = math.inf
        self._set_reference(*self.task.reference(self.robot, 0.0))

    # -- the reference --------------------------------------------------------------------------------
    @property
    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The current `(x_ref, u_ref)` (copies)."""
        return self.cost.x_goal.copy(), self.cost.u_goal.copy()

    def _set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        self.cost = QuadraticCost(
            self.cost.Q, self.cost.R, np.array(x_ref, dtype=float), np.array(u_ref, dtype=float)
        )
        self._x_goal = self.cost.x_goal.tolist()

    def _goal_option(self, goal: Any) -> np.ndarray:
        nq, nx = self.robot.nq, self.robot.nx
        if np.ndim(goal) != 1 or np.shape(goal)[0] not in (nq, nx):  # a (2, 2) goal is not 4 numbers
            raise ValueError(
                f"options['goal'] must be a finite configuration ({nq},) or state ({nx},), got shape "
                f"{np.shape(goal)}"
            )
        g = real_vector(goal, len(goal), "options['goal']")
        return np.concatenate([g, np.zeros(nq)]) if g.shape == (nq,) else g

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw a task (or take `options["goal"]`, `options["state"]`) and start it (see the class doc)."""
        options = dict(options or {})
        goal = self._goal_option(options.pop("goal")) if "goal" in options else None
        if goal is not None and self.task_mode == "track":
            raise ValueError("options['goal'] applies to task='reach' only")
        super().reset(seed=seed, options=options)  # seeds np_random; the start is replaced below
        task = self.sampler.sample(self.np_random)
        if goal is not None:
            task = task.with_goal(goal)
        self.task = task
        if "state" not in options:
            self._state = task.start.copy()
        self._next_switch = self.goal_period if self.goal_period is not None else math.inf
        self._set_reference(*task.reference(self.robot, 0.0))
        x = self._state.copy()
        return self._obs(x), {"distance": self._measure(x)[0], "goal": self.cost.x_goal.copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step on the current reference, then the task's switch (if any); see the class docstring."""
        if self.task_mode == "track":
            self._set_reference(*self.task.reference(self.robot, self._time))
        x_next, reward, terminated, truncated, info = super().step(action)
        switched = self._update_task(x_next)
        if self.task_mode == "track":  # the observation shows the reference of the next step
            self._set_reference(*self.task.reference(self.robot, self._time))
            # The step measured `x_next` against the reference of its start; it is at the new time.
            info["distance"] = self._measure(x_next)[0]
        info["goal"] = self.cost.x_goal.copy()
        info["goal_switched"] = switched
        return self._obs(x_next), reward, terminated, truncated, info

    def _update_task(self, x: np.ndarray) -> bool:
        if self.task_mode != "reach":
            return False
        due = self._time >= self._next_switch - 1e-9
        reached = self.goal_tolerance is not None and self._measure(x)[0] <= self.goal_tolerance
        if not (due or reached):
            return False
        self.task = self.task.with_goal(self.sampler.next_goal(self.np_random, self.task.goal))
        self._set_reference(*self.task.reference(self.robot, self._time))
        if self.goal_period is not None:
            self._next_switch = self._time + self.goal_period
        return True

    def _obs(self, x: np.ndarray) -> np.ndarray:
        if not self.observe_goal:
            return x.copy()
        return np.concatenate([x, self.cost.x_goal])
