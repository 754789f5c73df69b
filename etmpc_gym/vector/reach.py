"""`ReachTriggerVectorEnv`: `num_envs` goal-conditioned recompute-or-hold environments sharing one NMPC.

The native vector twin of `etmpc_gym.trigger.reach.ReachTriggerEnv` (whose class docstring is the spec of
every environment of the batch: a new start and goal every episode, goal switches, trajectory tracking,
the reference in the observation). It steps as `etmpc_gym.vector.trigger.TriggerVectorEnv` does (the
environments that recompute solve one after another, each from its own warm start, through the one
compiled NMPC; the `B` plants advance in one compiled call; every environment's plan, prediction and rules
are its lane's), and besides gives every environment a task of its own:

- `LaneTask`: what a lane reads as its torque environment, the prototype's `ReachEnv` with the
  episode's task, reference (`cost`), time and goal switch of this environment. Tasks are drawn from the
  task sampler with the batch's generator (`TaskSampler.sample`, `next_goal`), the draws of one
  environment in the single environment's order: with `num_envs = 1` and the same seed the goals, the
  switches and the references are the single environment's.
- `TaskSlots`: the NMPC's task (its runtime parameter `p`, the terminal level, `terminal`, `cost`, the
  cold start's inputs) kept per environment and swapped in before each environment's phases, as
  `WarmStarts` swaps the warm start: a goal switch costs the single environment's `set_goal` (a few
  milliseconds, at the switch only), a step of any environment a few attribute writes.
- `LaneAnalyzer`: the plan analysis's reference per lane (written into the shared analysis before it
  analyses a plan of that lane).

The plant's compiled bookkeeping measures against one fixed goal, so the stage cost (on the reference at the
step's start) and `distance` (to the goal before a switch, or to the reference at the step's end when
tracking) are taken per environment, with `ReachEnv`'s formulas. Reaching without dual mode, the hold
steps are array operations (`HoldArrays` with a goal and `Phi` per environment, `set_goal_row`; the holds'
cost, distance and switch schedule on arrays of the references), and a hold whose goal switches goes
through its lane after the arrays' step; tracking and dual mode take every step through the lanes' own
code (`fast_holds=False` forces that).

With `num_envs = 1` and the same seed and actions, a trajectory equals the single environment's to
round-off (`tests/vector/test_reach_vector.py`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.tasks import Task
from etmpc_gym.trigger.reach import ReachTriggerEnv
from etmpc_gym.vector.hold_arrays import HoldArrays, applies_to
from etmpc_gym.vector.solves import check_solve_threads
from etmpc_gym.vector.trigger import DecisionColumns, TriggerVectorEnv

__all__ = ["LaneAnalyzer", "LaneTask", "ReachTriggerVectorEnv", "TaskSlots"]


class LaneTask:
    """One environment's task in a batch: the torque environment its lane reads (`ReachEnv`'s view).

    The prototype's `ReachEnv` is never stepped; this view holds what differs per environment (`task`,
    `cost` on the current reference, `time`, `state`, the next switch) and reads everything else (robot,
    `dt`, sampler, plant, disturbance bound, ...) from the prototype.

    Args:
        env: The prototype `ReachEnv`.
    """

    def __init__(self, env: Any) -> None:
        self._env = env
        self.task: Task = env.task
        self.cost: QuadraticCost = env.cost
        self._time = 0.0
        self._state = env.state
        self._next_switch = math.inf
        self._goal_values: list[float] = env.cost.x_goal.tolist()

    def __getattr__(self, name: str) -> Any:
        # Only for what this view does not hold itself: the prototype's fixed parts.
        if name.startswith("__") or name == "_env":
            raise AttributeError(name)
        return getattr(self._env, name)

    @property
    def time(self) -> float:
        """Time since the episode's start (s)."""
        return self._time

    @property
    def state(self) -> np.ndarray:
        """A copy of the state at the last reset or step."""
        return self._state.copy()

    @property
    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The current `(x_ref, u_ref)` (copies)."""
        return self.cost.x_goal.copy(), self.cost.u_goal.copy()

    def _set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        env = self._env
        self.cost = QuadraticCost(
            env.cost.Q, env.cost.R, np.array(x_ref, dtype=float), np.array(u_ref, dtype=float)
        )
        self._goal_values = self.cost.x_goal.tolist()

    def start(self, task: Task, x0: np.ndarray) -> float:
        """Start an episode of `task` from `x0` (`ReachEnv.reset` after its draw): the start's distance."""
        env = self._env
        self.task = task
        self._state = np.array(x0, dtype=float)
        self._time = 0.0
        self._next_switch = env.goal_period if env.goal_period is not None else math.inf
        self._set_reference(*task.reference(env.robot, 0.0))
        return self.distance(self._state)

    def distance(self, x: np.ndarray) -> float:
        """`||x - x_ref||` to the current reference, summed as `ReachEnv` sums it."""
        total = 0.0
        for a, b in zip(x.tolist(), self._goal_values):
            d = a - b
            total += d * d
        return math.sqrt(total)

    def advance(self, x_next: np.ndarray, time: float, rng: np.random.Generator) -> tuple[float, bool]:
        """After the plant's step to `x_next` at `time`: `ReachEnv.step`'s distance and goal switch.

        Reaching, `distance` is to the goal of the step (before a switch) and a switch draws the new goal
        from `rng`; tracking, the reference moves to `time` and `distance` is to it.

        Returns:
            `(distance, switched)`.
        """
        env = self._env
        self._state = x_next
        self._time = time
        if env.task_mode == "track":
            self._set_reference(*self.task.reference(env.robot, time))
            return self.distance(x_next), False
        distance = self.distance(x_next)
        due = time >= self._next_switch - 1e-9
        reached = env.goal_tolerance is not None and distance <= env.goal_tolerance
        if not (due or reached):
            return distance, False
        self.task = self.task.with_goal(env.sampler.next_goal(rng, self.task.goal))
        self._set_reference(*self.task.reference(env.robot, time))
        if env.goal_period is not None:
            self._next_switch = time + env.goal_period
        return distance, True


class LaneAnalyzer:
    """A lane's view of the shared plan analysis: its own reference, written in before each analysis.

    Args:
        shared: The `PlanAnalyzer` the lanes share.
    """

    def __init__(self, shared: Any) -> None:
        self._shared = shared
        self._reference: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "_shared":
            raise AttributeError(name)
        return getattr(self._shared, name)

    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray, P: np.ndarray) -> None:
        """Keep the lane's reference (`PlanAnalyzer.set_reference`'s arguments, checked there)."""
        self._shared.set_reference(x_ref, u_ref, P)
        self._reference = (
            np.array(x_ref, dtype=float),
            np.array(u_ref, dtype=float),
            np.array(P, dtype=float),
        )

    def analyse(self, x: np.ndarray, u: np.ndarray, feedback: bool = False) -> Any:
        """`PlanAnalyzer.analyse` on the lane's reference."""
        if self._reference is not None:
            self._shared.set_reference(*self._reference)
        return self._shared.analyse(x, u, feedback=feedback)


def task_state(mpc: Any) -> tuple:
    """The task of a parametric NMPC as it stands: what `set_goal` / `set_reference` write."""
    bounds = mpc._bounds
    level = float(bounds["ubg"][-1]) if mpc.settings.terminal == "set" else None
    return (mpc.terminal, mpc.cost, bounds["p"], level, mpc._ocp.u_guess)


def set_task_state(mpc: Any, state: tuple) -> None:
    """Make `state` (`task_state`'s value) the NMPC's task again."""
    terminal, cost, p, level, u_guess = state
    mpc.terminal, mpc.cost = terminal, cost
    bounds = mpc._bounds
    bounds["p"] = p
    if level is not None:
        bounds["ubg"][-1] = level
    mpc._ocp.u_guess = u_guess


class TaskSlots:
    """One NMPC task per environment for an NMPC that solves for several (it holds one).

    `store(i)` after environment `i`'s code moved the task (a reset, a switch, a tracking step), `load(i)`
    before its code reads it (its decision, solve, input, prediction, rules and cost check). The
    values are kept, not copied: `set_goal` and the reference setters replace them, never write into them.
    """

    def __init__(self, mpc: Any, num_envs: int) -> None:
        self.mpc = mpc
        initial = task_state(mpc)
        self._slots: list[tuple] = [initial] * num_envs
        self._loaded: int | None = None

    def load(self, i: int) -> None:
        """Put environment `i`'s task into the NMPC."""
        if self._loaded != i:
            set_task_state(self.mpc, self._slots[i])
            self._loaded = i

    def store(self, i: int) -> None:
        """Keep the NMPC's task as environment `i`'s (it is then loaded)."""
        self._slots[i] = task_state(self.mpc)
        self._loaded = i


def follow_task(lane: ReachTriggerEnv, switched: bool) -> np.ndarray:
    """`ReachTriggerEnv.step`'s end on a lane after `finish_step`: the task into the NMPC, the observation.

    A goal switch writes the new goal and drops the plan; tracking writes the window from the new time;
    either updates the cost check and, after a switch, restarts its reference. With the moving terminal
    set `finish_step` moved the window already.
    """
    if lane.moving_terminal is not None:
        return lane.observe()
    track = lane.reach_env.task_mode == "track"
    if switched:
        lane._apply_goal()
        lane._drop_plan()
    elif track:
        lane._apply_window()
    if switched or track:
        lane._update_check()
        if switched:
            lane._restart_reference_from_check()
    return lane.observe()


class ReachTriggerVectorEnv(TriggerVectorEnv):
    """`num_envs` goal-conditioned recompute-or-hold environments of one arm (see the module docstring).

    Args:
        num_envs: The batch size `B` (>= 1).
        robot: As `ReachTriggerEnv` (the registered ids pass it).
        max_episode_steps: The time limit (`None`: none; `gym.make_vec` passes the registration's 200).
        autoreset_mode: `"NextStep"` (default), `"SameStep"` or `"Disabled"` (or the `AutoresetMode`).
        compile: Compile the batched plant (default); `False`: CasADi's virtual machine.
        solve_threads: 1 (the environments' tasks are swapped through the one NMPC).
        fast_holds: Take the hold steps as arrays where the configuration allows (default, see the module
            docstring); `False`: every step through the lanes' own code.
        **kwargs: Every other argument of `ReachTriggerEnv` (`task`, `goal_period`, `goal_tolerance`, the
            task distribution's, `track_terminal`, `mpc_settings`, `dual_mode`, `cost_check`, ...), the same
            for every environment. `env=` and a `render_mode` are refused.

    Attributes:
        lanes: The environments' `ReachTriggerEnv`s (never stepped), each over its `LaneTask`.
        tasks: The NMPC's task per environment (`TaskSlots`).
        batch: The physics (`TorqueBatch`).
        mpc: The shared NMPC.

    Raises:
        ValueError: A bad argument (as `ReachTriggerEnv`'s, or `num_envs`, `solve_threads != 1`, ...).
    """

    def __init__(
        self, num_envs: int = 1, robot: Any = None, *, solve_threads: int = 1, **kwargs: Any
    ) -> None:
        if check_solve_threads(solve_threads) != 1:
            raise ValueError(
                f"solve_threads must be 1 for the goal-conditioned vector environment, got {solve_threads!r}"
            )
        fast_holds = bool(kwargs.pop("fast_holds", True))
        super().__init__(num_envs, robot, fast_holds=False, **kwargs)
        n, prototype = self.num_envs, self.prototype
        self.tasks = TaskSlots(self.mpc, n)
        self._track = prototype.reach_env.task_mode == "track"
        #: The hold steps as arrays, each environment with its goal and `Phi` (reaching, see `applies_to`).
        self.hold_arrays = (
            HoldArrays(prototype, n) if fast_holds and applies_to(prototype, goals=True) else None
        )
        nx, nu = self.robot.nx, self.robot.nu
        # Every environment's reference and next switch as arrays (the cost and switches of the holds).
        self._x_ref, self._u_ref = np.zeros((n, nx)), np.zeros((n, nu))
        self._next_switch = np.full(n, np.inf)
        self._Q, self._R = prototype.reach_env.cost.Q, prototype.reach_env.cost.R

    def _prototype(self, robot: Any, trigger_kwargs: dict[str, Any]) -> ReachTriggerEnv:
        return ReachTriggerEnv(robot, **trigger_kwargs)

    def _make_lanes(self, prototype: Any, n: int) -> list[Any]:
        self.views = [LaneTask(prototype.reach_env) for _ in range(n)]
        return [_lane(prototype, view) for view in self.views]

    def _reset_rows(self, rows: np.ndarray, states: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any]]:
        rng, batch, tasks = self.np_random, self.batch, self.tasks
        batch.reset_rows(rng, rows, states)  # the disturbances' resets (a ReachEnv has no reset noise)
        sampler = self.prototype.reach_env.sampler
        obs = np.empty((len(rows), self._observations.shape[1]))
        distance = np.empty(len(rows))
        goals = np.empty((len(rows), self._nx))
        for j, i in enumerate(rows.tolist()):
            task = sampler.sample(rng)
            view, lane = self.views[i], self.lanes[i]
            x0 = task.start if states is None else states[j]
            distance[j] = view.start(task, x0)
            batch.state[i] = view._state
            goals[j] = view.cost.x_goal
            lane._apply_goal()  # ReachTriggerEnv.reset: the goal into the NMPC, then a cold solver
            tasks.store(i)
            self.solves.warm.forget(i)
            obs[j] = lane.start_episode(view.state)
            self._task_arrays(i)
            if self.hold_arrays is not None:
                self._pull(i, new_goal=True)
        zeros = np.zeros(len(rows))
        info = {
            "distance": distance,
            "goal": goals,
            "n_solves": zeros.astype(np.int64),
            "plan_age": zeros.astype(np.int64),
            "prediction_error": zeros,
        }
        return obs, info

    def _task_arrays(self, i: int) -> None:
        """Environment `i`'s reference and next switch into the arrays (after a reset or a switch)."""
        view = self.views[i]
        self._x_ref[i], self._u_ref[i] = view.cost.x_goal, view.cost.u_goal
        self._next_switch[i] = view._next_switch

    def _pull(self, i: int, new_goal: bool) -> None:
        """Lane `i` (its task loaded) into the hold arrays; `new_goal`: its goal and `Phi` too."""
        lane, arrays = self.lanes[i], self.hold_arrays
        if new_goal:
            arrays.set_goal_row(i, lane.rules.x_goal, self.mpc.terminal)
        arrays.pull(i, lane)

    def _step_rows(
        self, actions: Any, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        n, batch, lanes, views, tasks = self.num_envs, self.batch, self.lanes, self.views, self.tasks
        warm, rng, arrays = self.solves.warm, self.np_random, self.hold_arrays
        recompute = self._recompute(actions)
        if arrays is not None:
            hold, _ = arrays.holding(recompute, active)
        else:
            hold = np.zeros(n, dtype=bool)
        general = np.flatnonzero(active & ~hold).tolist()
        hold_rows = np.flatnonzero(hold)
        wants = recompute.astype(np.int64).tolist()
        U = np.zeros((n, self.robot.nu))
        decisions: list[Any] = [None] * n
        # 1. decide, solve where asked or forced, take the input: each lane on its own task and warm start
        for i in general:
            lane = lanes[i]
            if arrays is not None:
                arrays.push(i, lane, batch.state[i])
            tasks.load(i)
            d = lane.begin_step(wants[i])
            if d.solved:
                warm.load(i)
                lane.solve_now(d)
                warm.store(i)
            U[i] = lane.choose_input(d)
            decisions[i] = d
        if len(hold_rows):
            U[hold_rows] = arrays.inputs(hold_rows, batch.state[hold_rows])
        x_before = batch.state
        # 2. the plants in one call
        result = batch.step_batch(rng, U, active)
        x_next, u_sat, path = result["x_next"], result["u"], result.get("path")
        times = batch.time.tolist()
        state_cost, control_cost = np.zeros(n), np.zeros(n)
        distance = result["distance"]
        switched = np.zeros(n, dtype=bool)
        obs = self._observations.copy()
        columns = DecisionColumns(n, self._hold_source)
        # 3a. the holds on arrays: cost on the reference, distance, the prediction and rules, switches due
        switching: list[int] = []
        if len(hold_rows):
            h = hold_rows
            dx, du = x_before[h] - self._x_ref[h], u_sat[h] - self._u_ref[h]
            state_cost[h] = np.einsum("bi,ij,bj->b", dx, self._Q, dx)
            control_cost[h] = np.einsum("bi,ij,bj->b", du, self._R, du)
            dg = x_next[h] - self._x_ref[h]
            distance[h] = np.sqrt(np.einsum("bi,bi->b", dg, dg))
            advanced = arrays.advance(h, x_next[h], state_cost[h] + control_cost[h])
            obs[h, : advanced.shape[1]] = advanced
            obs[h, advanced.shape[1] :] = self._x_ref[h]
            env = self.prototype.reach_env
            due = batch.time[h] >= self._next_switch[h] - 1e-9
            if env.goal_tolerance is not None:
                due |= distance[h] <= env.goal_tolerance
            for i in h.tolist():
                view = views[i]
                view._state, view._time = x_next[i], times[i]
            switching = h[due].tolist()
        # 3b. each general lane's task (reference, switch), prediction, rules and observation, and the
        # holds whose goal switches (their lanes written from the arrays), in environment order: the
        # switches draw from the batch's generator in that order
        for i in sorted(general + switching):
            lane, view, d = lanes[i], views[i], decisions[i]
            xn = x_next[i].copy()
            if d is None:  # a hold on arrays whose goal switches
                _, switched[i] = view.advance(xn, times[i], rng)
                arrays.push(i, lane, xn)
                tasks.load(i)
                obs[i] = follow_task(lane, bool(switched[i]))
                tasks.store(i)
                self._task_arrays(i)
                self._pull(i, new_goal=bool(switched[i]))
                continue
            sc, cc = view.cost.terms(x_before[i], u_sat[i])  # on the reference at the step's start
            state_cost[i], control_cost[i] = sc, cc
            distance[i], switched[i] = view.advance(xn, times[i], rng)
            tasks.load(i)
            lane.finish_step(d, xn, sc + cc, None if path is None else path[i])
            obs[i] = follow_task(lane, bool(switched[i]))
            tasks.store(i)
            if switched[i] or self._track:
                self._task_arrays(i)
            if arrays is not None:
                self._pull(i, new_goal=bool(switched[i]))
            columns.record(i, d)
        result["state_cost"], result["control_cost"], result["distance"] = state_cost, control_cost, distance
        fields = columns.fields()
        if arrays is not None:
            counters = (arrays.n_solves.copy(), arrays.age.copy(), arrays.e.copy(), arrays.terms.T.copy())
        else:
            counters = self._lane_fields()
        rewards, info = self._step_info(result, fields, U, counters)
        info["dual_mode_invariant"] = np.array([lane.dual_mode_invariant for lane in lanes])
        info["goal"] = self._x_ref.copy() if not self._track else np.array([v.cost.x_goal for v in views])
        info["goal_switched"] = switched
        return obs, rewards, result["diverged"], info


def _lane(prototype: ReachTriggerEnv, view: LaneTask) -> ReachTriggerEnv:
    """A lane of `prototype` over the task `view` (what `TriggerEnv.lane()` builds, with a task of its own).

    It shares the prototype's NMPC, compiled functions, hold law, cost check and tracking design, and has
    its own episode, rules' monitor, analysis reference and (moving terminal set) candidate inputs.
    """
    import copy

    twin = object.__new__(type(prototype))  # a TriggerEnv refuses to be copied (it holds solvers)
    twin.__dict__.update(prototype.__dict__)
    twin.rules = copy.copy(prototype.rules)
    twin.torque_env = twin.reach_env = view
    if prototype.analyzer is not None:
        twin.analyzer = LaneAnalyzer(prototype.analyzer)
    if prototype.track_terminal == "moving":
        from etmpc_gym.trigger.cost_check import CandidateInputs

        robot = view.robot
        twin._moving_inputs = CandidateInputs(prototype.horizon, robot.nu, robot.nx)
        twin._laid_plan = ()
    twin._reset_episode_state(view.state)
    return twin
