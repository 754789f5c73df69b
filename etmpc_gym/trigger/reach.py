"""The recompute-or-hold environment on a goal-conditioned task: its NMPC follows the task's goal."""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from etmpc_gym._validation import choice
from etmpc_gym.envs.reach import ReachEnv
from etmpc_gym.errors import GuaranteeWarning, warn
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.arguments import torque_env_of
from etmpc_gym.trigger.env import TriggerEnv, trigger_settings

__all__ = ["TRACK_TERMINALS", "TRIGGER_ARGS", "ReachTriggerEnv"]

#: The terminal ingredients of the tracking OCP: `"cost"`, the terminal cost of the LQR at the trajectory's
#: centre and no terminal set; `"moving"`, the time-varying LQR along the reference with the terminal set
#: that moves with it (`etmpc_gym.mpc.tracking`).
TRACK_TERMINALS = ("cost", "moving")

#: The keyword arguments of `TriggerEnv` that `ReachTriggerEnv` passes on (all but the environment's).
TRIGGER_ARGS = tuple(
    name
    for name, parameter in inspect.signature(TriggerEnv).parameters.items()
    if parameter.kind is inspect.Parameter.KEYWORD_ONLY and name not in ("env", "mpc_settings")
)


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
    radius (plus the task's `margin`). With the feedback tube (`tightening="feedback"` or `"auto"`) on a
    reaching task the tube is designed over the sampler's whole goal box (`feedback_goal_region`, unless
    given: `etmpc_gym.mpc.tube_goal_set.goal_region`), and the sampler then draws only the starts and
    goals its guarantee covers (`goal_guard`: inside `X_R` and with their gravity torque inside `U_R`, both
    shrunk by the tube); a tube about the robot's own goal would exclude every sampled goal. Tracking, the
    tube is designed over the region the sampler's references sweep (`sweep_region`: the box of their
    positions, their largest speeds, and the range of their torques, known from the sampler's bounds
    before any episode), and the sampler draws only the trajectories its guarantee covers
    (`reference_guard`: states in `X_R` and torques in `U_R`, shrunk by the tube); every window the NMPC
    takes is checked again (`reference_covered`, a `GuaranteeWarning` the first time one leaves).

    The paper's global constants (`rule_constants="box"`/`"terminal"`) and, reaching, the dual-mode
    invariance bound stay those of the robot's own goal. With `cost_check=True` the candidate is
    simulated and costed on the NMPC's current runtime parameter (the goal, or the reference window from
    now, and `P`; the terminal constraint as the OCP has it), with the local controller about the goal
    or, tracking, about the window's point at each step.

    ## Tracking with a moving terminal set (`track_terminal="moving"`)
    The default with `task="track"` when `dual_mode` or `cost_check` is on (`track_terminal=None`;
    `"cost"` keeps the terminal cost only). At every reset the episode's reference gets the terminal
    ingredients of `etmpc_gym.mpc.tracking` (a time-varying LQR along it, `P_s`, `K_s`, the centres `c_s`
    and one pair of levels `alpha`, `alpha_v`, designed by sampling and hill climbs: a falsified
    certificate, `track_certificate`). At step `k` the OCP's terminal cost and set are those of index `k +
    N`, `(x_N - c_{k+N})' P_{k+N} (x_N - c_{k+N}) <= alpha_v`, the local controller and `Phi` those of
    index `k` (`mpc.terminal`), and the cost check's candidate applies the local controllers of the
    indices it passes through. An index whose centre leaves the OCP's boxes has no terminal set (the
    OCP keeps the terminal cost there, `Phi` is empty). Dual mode's invariance bound and
    `info["dual_mode_invariant"]` are the moving set's (`invariance_bound`, per episode).

    ## Observation Space
    That of `TriggerEnv` (`2 nx + 12`) followed by the current reference state (`nx`): `obs_slices["goal"]`.
    `distance` and the rules' sums measure the state against the current reference.

    ## Everything else
    As in `TriggerEnv` (actions, reward, info) and `ReachEnv` (tasks, options, `info["goal"]`,
    `info["goal_switched"]`).

    ## Arguments
    `robot` (or `env=` a `ReachEnv`), `track_terminal` (one of `TRACK_TERMINALS` or `None`, see above),
    the arguments of `TriggerEnv` and of `ReachEnv`.

    ## Version History
    - v0: initial release.
    """

    follows_goal: ClassVar[bool] = True

    def __init__(
        self,
        robot: str | None = None,
        *,
        env: ReachEnv | None = None,
        mpc_settings: MPCSettings | Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        # TriggerEnv's own arguments (and their defaults) stay TriggerEnv's; the rest are the task's.
        trigger_kwargs = {k: kwargs.pop(k) for k in TRIGGER_ARGS if k in kwargs}
        track_terminal = kwargs.pop("track_terminal", None)
        env = torque_env_of(robot, env, kwargs, ReachEnv, "task")
        if track_terminal is not None:
            track_terminal = choice(track_terminal, TRACK_TERMINALS, "track_terminal")
            if track_terminal == "moving" and env.task_mode != "track":
                raise ValueError("track_terminal='moving' needs task='track' (a reference to move with)")
        elif env.task_mode == "track":
            certified = trigger_kwargs.get("dual_mode") or trigger_kwargs.get("cost_check")
            track_terminal = "moving" if certified else "cost"
        settings = dataclasses.replace(trigger_settings(mpc_settings), parametric=True)
        tube = settings.tightening in ("feedback", "auto") and settings.feedback_goal_region is None
        if tube and env.task_mode == "reach":  # the tube must hold at every goal the task draws, not one
            from etmpc_gym.mpc.tube_goal_set import goal_region

            settings = dataclasses.replace(settings, feedback_goal_region=goal_region(env.sampler))
        elif tube and env.task_mode == "track":  # ... and at every state and torque of every reference
            from etmpc_gym.mpc.tube_goal_set import sweep_region

            settings = dataclasses.replace(settings, feedback_goal_region=sweep_region(env.sampler))
        super().__init__(env=env, mpc_settings=settings, **trigger_kwargs)
        reaching = tube and env.task_mode == "reach" and self.mpc.settings.covers_disturbance
        if reaching and self.mpc.tightening_used != "feedback":
            sampler = env.sampler
            warn(
                f"no feedback tube covers this reaching task's goal box (spread={_sizes(sampler.spread)}, "
                f"reach={sampler.reach:g} rad): a smaller box may admit one (on UR5, spread=0.25 and "
                "reach=0.25 design a tube for 0.01), or a smaller disturbance_bound",
                GuaranteeWarning,
            )
        #: The tracking OCP's terminal ingredients (`TRACK_TERMINALS`), `None` when reaching.
        self.track_terminal = track_terminal
        self._tracking: Any = None
        self._moving: Any = None
        if track_terminal == "moving":
            from etmpc_gym.mpc.tracking import TrackingDesign
            from etmpc_gym.trigger.cost_check import CandidateInputs

            s = self.mpc.settings
            self._tracking = TrackingDesign(self.mpc, seed=s.seed, compile=s.compile)
            self._moving_inputs = CandidateInputs(self.horizon, env.robot.nu, env.robot.nx)
            self._laid_plan: tuple = ()
            self._window_gains: np.ndarray | None = None
        self.reach_env = env
        env.observe_goal = False
        env.sampler.set_tightening(float(np.max(self.mpc.radii)))
        #: Tracking with a feedback tube: the check of the references against its guarantee
        #: (`etmpc_gym.mpc.tube_goal_set.ReferenceGuard`), else `None`.
        self.reference_guard: Any = None
        #: Whether every reference window of the episode so far lay where the tube's guarantee holds
        #: (always `True` without a `reference_guard`).
        self.reference_covered = True
        if self.mpc.settings.feedback_goal_region is not None:
            from etmpc_gym.mpc.tube_goal_set import goal_guard, reference_guard

            if env.task_mode == "track":
                self.reference_guard = guard = reference_guard(self.mpc)
            else:
                guard = goal_guard(self.mpc)  # None where the tube fell back (tightening="auto")
            if guard is not None:
                env.sampler.set_admissible(guard)  # draw only the tasks the guarantee covers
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
        if self._tracking is not None:  # the episode's moving terminal ingredients, then its first window
            task, robot = env.task, env.robot
            self._moving = self._tracking.episode(lambda times: task.reference(robot, times))
            self._apply_moving_window()
            self._moving_invariance()
        elif env.task_mode == "track":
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
        self._check_reference(x_ref, u_ref)
        self.mpc.set_reference(x_ref, u_ref, self._track_terminal)
        if self.analyzer is not None:
            self.analyzer.set_reference(x_ref, u_ref, self._track_terminal.P)
        self.rules.x_goal = x_ref[0]
        self._window = (x_ref[: self.horizon], u_ref)

    def _apply_moving_window(self) -> None:
        """Tracking with the moving terminal set: the window from now, its terminal set and `Phi` now."""
        env, moving, n = self.reach_env, self._moving, self.horizon
        k = round(env.time / env.dt)
        x_ref, u_ref = env.task.window(env.robot, env.time, n, env.dt)
        self._check_reference(x_ref, u_ref)
        x_ref[n] = moving.centre(k + n)
        weight = moving.weight(k + n)
        level = moving.alpha_v if moving.certified(k + n) else np.inf
        self.mpc.set_moving_reference(x_ref, u_ref, weight, level, moving.at(k))
        if self.analyzer is not None:
            self.analyzer.set_reference(x_ref, u_ref, weight)
        self.rules.x_goal = x_ref[0]
        centres, inputs, gains = moving.window(k, n)
        self._window = (centres, inputs)
        self._window_gains = gains
        self._moving_index = k

    def _check_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """Tracking with a tube: warn (once per episode) when a reference window leaves its guarantee."""
        guard = getattr(self, "reference_guard", None)
        if guard is None or not self.reference_covered or guard.covers(x_ref, u_ref):
            return
        self.reference_covered = False
        warn(
            f"the tracked reference leaves the region the feedback tube's guarantee covers at t = "
            f"{self.reach_env.time:.3g} s (X_R and U_R shrunk by the tube): the robust bound does not hold "
            "for it",
            GuaranteeWarning,
        )

    def _moving_invariance(self) -> None:
        """Dual mode's invariance bound of the episode's moving set (and the warning when it is exceeded)."""
        env, robot = self.reach_env, self.reach_env.robot
        target = "state" if self.continuous else env.disturbance_target
        disturbed = np.arange(robot.nx) if target == "state" else np.arange(robot.nv, robot.nx)
        self.invariance_bound = self._moving.invariance_bound(disturbed)
        self.dual_mode_invariant = env.disturbance_bound <= self.invariance_bound
        if self.dual_mode and not self.dual_mode_invariant:
            warn(
                f"dual mode while tracking: the disturbance bound {env.disturbance_bound:g} exceeds "
                f"{self.invariance_bound:.3g}, the bound under which the moving terminal region is robustly "
                "invariant under the time-varying LQR: the state may leave it (it then solves again)",
                GuaranteeWarning,
            )

    @property
    def moving_terminal(self) -> Any:
        """The episode's moving terminal ingredients (`etmpc_gym.mpc.tracking.MovingTerminal`), or `None`."""
        return self._moving

    @property
    def track_certificate(self) -> str | None:
        """The kind of the moving terminal set's certificate (`"falsified"`), `None` without one."""
        return None if self._moving is None else self._moving.certificate

    def in_terminal_set(self, x: np.ndarray, values: list[float] | None = None) -> bool:
        """As `TriggerEnv`'s; tracking with the moving set: `x` in `Phi_k`, empty where `k` is uncertified."""
        moving = getattr(self, "_moving", None)
        if moving is not None and not moving.certified(self._moving_index):
            return False
        return super().in_terminal_set(x, values)

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the task environment, write its goal into the NMPC, forget the plan."""
        super(TriggerEnv, self).reset(seed=seed)
        x, info = self.torque_env.reset(seed=seed, options=options)
        self.reference_covered = True
        self._apply_goal()
        self.mpc.reset()
        obs = self.start_episode(x)
        info.update(n_solves=0, plan_age=0, prediction_error=0.0)
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """As `TriggerEnv.step`, on the current reference; a goal switch drops the plan."""
        obs, reward, terminated, truncated, info = super().step(action)
        if self._moving is not None:  # the window, Phi and the check moved with the step (`_advance`)
            return obs, reward, terminated, truncated, info
        switched = bool(info.get("goal_switched"))
        if switched:
            self._apply_goal()
            self._drop_plan()  # the next step solves for the new goal
        elif self.reach_env.task_mode == "track":
            self._apply_window()  # the reference from the new time: for the next solve and the check
        if switched or self.reach_env.task_mode == "track":
            self._update_check()  # the candidate of the next decision, on the new reference
            if switched:
                # The old goal's J* and the stage costs measured against it certify nothing about the new
                # goal: the local controller's candidate from here is the reference (as when it takes
                # over inside Phi); outside Phi the next step solves and its J* replaces it.
                self._restart_reference_from_check()
            obs = self._observation()
        return obs, reward, terminated, truncated, info

    def _advance(
        self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, source: str, substates: np.ndarray | None
    ) -> None:
        """As `TriggerEnv`'s; tracking: the rules measure `x_next` against the reference at its own time.

        The torque environment has moved its reference to the step's end (`ReachEnv.step`); without
        this the rules' sums would measure every state against the reference one step earlier.
        """
        if self._moving is not None:  # the window, Phi and the local controller of the step's end
            self._apply_moving_window()
        if self.reach_env.task_mode == "track":
            self.rules.x_goal = self.reach_env.cost.x_goal
        super()._advance(x, u, x_next, source, substates)

    def _update_check(self) -> None:
        """As `TriggerEnv`'s; with the moving set the local controllers are those of the indices passed."""
        if self.candidate is None or getattr(self, "_moving", None) is None:
            super()._update_check()
            return
        n = self.horizon
        local = (self.dual_mode and self._in_phi) or self._plan is None or self._age >= n
        inputs = self._moving_inputs
        if not local:
            plan = (self._plan.u, self._xhat, self._gains)
            if len(self._laid_plan) != 3 or any(a is not b for a, b in zip(self._laid_plan, plan)):
                inputs.set_plan(plan)
                self._laid_plan = plan
        centres, feedforward = self._window
        inputs.set_reference(feedforward, centres, self._window_gains)
        self._check = self.candidate.decide(self._x, *inputs.window(n if local else self._age))

    def _local_reference(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracking: the reference window, one point per candidate step; reaching: the goal."""
        if self.reach_env.task_mode == "track" and self._window is not None:
            return self._window
        return super()._local_reference()

    def _observation(self) -> np.ndarray:
        return np.concatenate([super()._observation(), self.reach_env.cost.x_goal])


def _sizes(values: np.ndarray) -> str:
    """`0.8` when every joint has the same size, else the list."""
    values = np.asarray(values, dtype=float)
    return f"{values[0]:g}" if np.all(values == values[0]) else str([float(v) for v in values])
