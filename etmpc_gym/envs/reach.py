"""Goal-conditioned environments: a new start and goal every episode, goal switches, trajectory tracking."""

from __future__ import annotations

import dataclasses
import inspect
import math
from typing import Any

import numpy as np
from gymnasium import spaces

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.envs.trigger import TriggerEnv
from etmpc_gym.mpc.settings import MPCSettings, settings_or_default
from etmpc_gym.robots import Robot
from etmpc_gym.tasks import Task, TaskSampler

__all__ = ["TASK_DISTRIBUTION_ARGS", "TRIGGER_ARGS", "ReachEnv", "ReachTriggerEnv"]

#: The keyword arguments of `TaskSampler` after the robot and the mode: the task distribution.
TASK_DISTRIBUTION_ARGS = tuple(inspect.signature(TaskSampler).parameters)[2:]
#: The keyword arguments of `TriggerEnv` that `ReachTriggerEnv` passes on (all but the environment's).
TRIGGER_ARGS = tuple(
    name
    for name, parameter in inspect.signature(TriggerEnv).parameters.items()
    if parameter.kind is inspect.Parameter.KEYWORD_ONLY and name not in ("env", "mpc_settings")
)


class ReachEnv(ManipulatorEnv):
    """A manipulator that reaches a new goal every episode, or tracks a trajectory (`etmpc_gym/...Reach-v0`).

    ## Description
    The torque environment of `ManipulatorEnv` with a `Task` (`etmpc_gym.tasks`) drawn at every reset from
    `env.np_random` (same seed, same task): a start and a goal at rest (`task="reach"`), optionally a new
    goal every `goal_period` seconds or as soon as the goal is reached (`goal_tolerance`), or a sum of
    sinusoids to track (`task="track"`). The distributions are those of `etmpc_gym.tasks.TaskSampler`:
    per joint, start `q_0 ~ U(W)`, goal `q_g ~ U([q_0 - reach, q_0 + reach] ∩ W)` with the workspace box
    `W = [c - spread, c + spread] ∩ [q_min + margin, q_max - margin]` about the robot's own goal
    configuration `c`, velocities 0.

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
    `n_components=2`), and every argument of `ManipulatorEnv` except `reset_noise_scale`.

    ## Version History
    - v0: initial release.
    """

    def __init__(
        self,
        robot: str | Robot,
        *,
        task: str = "reach",
        goal_period: float | None = None,
        goal_tolerance: float | None = None,
        **kwargs: Any,
    ) -> None:
        if "reset_noise_scale" in kwargs:
            raise ValueError(
                "ReachEnv draws its starts from the task distribution; reset_noise_scale does not apply"
            )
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
        g = np.array(goal, dtype=float).ravel()
        if g.shape == (nq,):
            g = np.concatenate([g, np.zeros(nq)])
        if g.shape != (nx,) or not np.all(np.isfinite(g)):
            raise ValueError(f"options['goal'] must be a finite configuration ({nq},) or state ({nx},)")
        return g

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


class ReachTriggerEnv(TriggerEnv):
    """The recompute-or-hold environment on a goal-conditioned task (`etmpc_gym/...ReachTrigger-v0`).

    ## Description
    `TriggerEnv` around a `ReachEnv`, with the NMPC built `parametric=True`: at every reset and goal switch
    the new goal is written into the compiled solver (`RobustNMPC.set_goal`: the stage cost, the LQR at
    the goal, `P`, `alpha`, `alpha_v`, the local controller; no rebuild), and with `task="track"` the
    reference over the horizon before every solve (`set_reference`, terminal cost only, with `P` and `K`
    of the LQR at the trajectory's centre). The plan analysis of the rules (`rule_constants="plan"`)
    takes the same reference. A goal switch drops the plan, so the next step solves (forced; in dual mode
    inside the new goal's `Phi` the local controller goes on), and restarts the cost check's reference:
    `cost_plan` becomes the cost of the local controller's candidate for the new goal and
    `cost_since_solve` starts from 0. Goals are drawn inside `X` shrunk by the NMPC's largest tightening
    radius (plus the task's `margin`).

    The paper's global constants (`rule_constants="box"`/`"terminal"`) and the dual-mode invariance bound
    stay those of the robot's own goal; `dual_mode` is not available with `task="track"` (`Phi` about a
    moving reference is not invariant). With `cost_check=True` the candidate is simulated and costed on
    the NMPC's current runtime parameter (the goal, or the reference window from now, and `P`; the
    terminal constraint as the OCP has it: none while tracking), with the local controller about the
    goal or, tracking, about the window's point at each step.

    ## Observation Space
    That of `TriggerEnv` (`2 nx + 12`) followed by the current reference state (`nx`): `obs_slices["goal"]`.
    `distance` and the rules' sums measure the state against the current reference.

    ## Everything else
    As in `TriggerEnv` (actions, reward, info) and `ReachEnv` (tasks, options, `info["goal"]`,
    `info["goal_switched"]`).

    ## Arguments
    `robot` (or `env=` a `ReachEnv`), the arguments of `TriggerEnv` and of `ReachEnv`.

    ## Version History
    - v0: initial release.
    """

    def __init__(
        self,
        robot: str | None = None,
        *,
        env: ReachEnv | None = None,
        mpc_settings: MPCSettings | None = None,
        **kwargs: Any,
    ) -> None:
        # TriggerEnv's own arguments (and their defaults) stay TriggerEnv's; the rest are the task's.
        trigger_kwargs = {k: kwargs.pop(k) for k in TRIGGER_ARGS if k in kwargs}
        if env is None:
            if robot is None:
                raise ValueError("pass robot= (a name or URDF path) or env= (a ReachEnv)")
            env = ReachEnv(robot, **kwargs)
        elif kwargs:
            raise ValueError(f"pass either env= or the task environment's arguments, not both: {kwargs}")
        env = env.unwrapped
        if not isinstance(env, ReachEnv):
            raise TypeError(f"env must be a ReachEnv (or wrap one), got {type(env).__name__}")
        if trigger_kwargs.get("dual_mode") and env.task_mode == "track":
            raise ValueError("dual_mode is not available with task='track' (Phi about a moving reference)")
        settings = dataclasses.replace(settings_or_default(mpc_settings), parametric=True)
        super().__init__(env=env, mpc_settings=settings, **trigger_kwargs)
        self.reach_env = env
        env.observe_goal = False
        env.sampler.set_tightening(float(np.max(self.mpc.radii)))
        nx = env.robot.nx
        base = self.observation_space.shape[0]
        self.observation_space = spaces.Box(-np.inf, np.inf, (base + nx,), np.float64)
        self.obs_slices["goal"] = slice(base, base + nx)
        self._track_terminal: Any = None
        self._window: tuple[np.ndarray, np.ndarray] | None = None

    # -- the task into the NMPC -------------------------------------------------------------------------
    def _apply_goal(self) -> None:
        """Write the torque environment's current goal into the NMPC and the analysis."""
        env, mpc, n = self.reach_env, self.mpc, self.horizon
        if env.task_mode == "track":
            self._track_terminal = mpc.set_goal(env.task.goal)
            self._apply_window()
        else:
            terminal = mpc.set_goal(env.task.goal)
            if self.analyzer is not None:
                self.analyzer.set_reference(
                    np.tile(mpc.cost.x_goal, (n + 1, 1)), np.tile(mpc.cost.u_goal, (n, 1)), terminal.P
                )
        self.rules.x_goal = mpc.cost.x_goal  # the rules and `distance` measure against the goal

    def _apply_window(self) -> None:
        """Tracking: the reference over the horizon from now into the NMPC and the analysis."""
        env = self.reach_env
        x_ref, u_ref = env.task.window(env.robot, env.time, self.horizon, env.dt)
        self.mpc.set_reference(x_ref, u_ref, self._track_terminal)
        if self.analyzer is not None:
            self.analyzer.set_reference(x_ref, u_ref, self._track_terminal.P)
        self.rules.x_goal = x_ref[0]
        self._window = (x_ref[: self.horizon], u_ref)

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the task environment, write its goal into the NMPC, forget the plan."""
        super(TriggerEnv, self).reset(seed=seed)
        x, info = self.torque_env.reset(seed=seed, options=options)
        self._apply_goal()
        self.mpc.reset()
        self._reset_episode_state(x)
        self._update_check()
        info.update(n_solves=0, plan_age=0, prediction_error=0.0)
        return self._observation(), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """As `TriggerEnv.step`, on the current reference; a goal switch drops the plan."""
        obs, reward, terminated, truncated, info = super().step(action)
        switched = bool(info.get("goal_switched"))
        if switched:
            self._apply_goal()
            self._plan = None  # the next step solves for the new goal
            self._in_phi = self.in_terminal_set(self._x)
        elif self.reach_env.task_mode == "track":
            self._apply_window()  # the reference from the new time: for the next solve and the check
        if switched or self.reach_env.task_mode == "track":
            self._update_check()  # the candidate of the next decision, on the new reference
            if switched:
                # The old goal's J* and the stage costs measured against it certify nothing about the new
                # goal: the local controller's candidate from here is the reference (as when it takes
                # over inside Phi); outside Phi the next step solves and its J* replaces it.
                cost = self._check[1] if self.candidate is not None else 0.0
                self._reference_cost = cost if math.isfinite(cost) else 0.0
                self._cost_since_solve = 0.0
            obs = self._observation()
        return obs, reward, terminated, truncated, info

    def _advance(
        self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, source: str, substates: np.ndarray | None
    ) -> None:
        """As `TriggerEnv`'s; tracking: the rules measure `x_next` against the reference at its own time.

        The torque environment has moved its reference to the step's end (`ReachEnv.step`); without
        this the rules' sums would measure every state against the reference one step earlier.
        """
        if self.reach_env.task_mode == "track":
            self.rules.x_goal = self.reach_env.cost.x_goal
        super()._advance(x, u, x_next, source, substates)

    def _local_reference(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracking: the reference window, one point per candidate step; reaching: the goal."""
        if self.reach_env.task_mode == "track" and self._window is not None:
            return self._window
        return super()._local_reference()

    def _observation(self) -> np.ndarray:
        return np.concatenate([super()._observation(), self.reach_env.cost.x_goal])
