"""`SelfTriggerVectorEnv`: `num_envs` self-triggered environments, their held plant steps batched.

The native vector twin of `etmpc_gym.trigger.self_env.SelfTriggerEnv` and `ReachSelfTriggerEnv` (whose
class docstrings are the spec of every environment of the batch). One step of a self-triggered environment
is one decision: its plan runs `k = action + 1` plant steps without a measurement, then the state is
measured and the NMPC solves. In a batch every environment asks for its own `k`, so one step of the batch
runs `max k` sub-steps of the batch's trigger environment (`TriggerVectorEnv` or `ReachTriggerVectorEnv`,
the plants in one call per sub-step), each on the environments whose hold still runs (the others are
masked out: a shorter hold, a hold ended early by a failed solve, the plan's end, a goal switch, the end
of the episode), and then solves for every environment whose episode goes on, each from its own warm start
(and task) through the shared NMPC.

Every decision solves, so the solves (and their Python around the solver) weigh more than in the trigger
batch; the held steps, which the single environment takes one `TriggerEnv.step` at a time, are the part
that batching cuts. Where the trigger batch takes its holds as arrays (`HoldArrays`: the default settings'
open-loop self-triggered holds, whose tube feedback is dropped at every measurement), so do the held
steps here, with the held input before the clipping (`info["violation_U"]`) from the arrays
(`HoldArrays.unclipped`); the lanes are written from the arrays before each measurement. The
goal-conditioned batch does so when reaching (not tracking).

The episode counts plant steps (`episode_steps`, truncation as the single environment's), not decisions;
autoreset, seeding and the `info` masks follow `etmpc_gym.vector.base`. `info` holds the single
environment's keys; the per-decision sequences (`states`, `inputs`, `stage_costs`, `distances`,
`violation_X`, `violation_U`) and `forced` are object arrays (one entry per environment, of its own length).
The keys of the trigger environment's last plant step are those of each environment's last sub-step.

With `num_envs = 1` and the same seed and actions, a trajectory equals the single environment's to
round-off (`tests/vector/test_self_trigger_vector.py`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from etmpc_gym.trigger.self_env import ReachSelfTriggerEnv, SelfTriggerEnv, decode_hold
from etmpc_gym.vector.base import BatchedVectorEnv, check_num_envs
from etmpc_gym.vector.reach import ReachTriggerVectorEnv
from etmpc_gym.vector.trigger import TriggerVectorEnv

__all__ = ["ReachSelfTriggerVectorEnv", "SelfTriggerVectorEnv"]

_SEQUENCES = ("states", "inputs", "stage_costs", "distances", "violation_X", "violation_U")


class _GivenTrigger:
    """A trigger batch over a trigger environment built elsewhere (the self-triggered prototype's)."""

    _given: Any

    def _prototype(self, robot: Any, trigger_kwargs: dict[str, Any]) -> Any:
        return self._given


class _TriggerBatch(_GivenTrigger, TriggerVectorEnv):
    def __init__(self, trigger: Any, num_envs: int, compile: bool, fast_holds: bool) -> None:
        self._given = trigger
        super().__init__(num_envs, "prototype", compile=compile, fast_holds=fast_holds)


class _ReachTriggerBatch(_GivenTrigger, ReachTriggerVectorEnv):
    def __init__(self, trigger: Any, num_envs: int, compile: bool, fast_holds: bool) -> None:
        self._given = trigger
        super().__init__(num_envs, "prototype", compile=compile, fast_holds=fast_holds)


class SelfTriggerVectorEnv(BatchedVectorEnv):
    """`num_envs` self-triggered environments of one arm (see the module docstring).

    Args:
        num_envs: The batch size `B` (>= 1).
        robot: As `SelfTriggerEnv` (the registered ids pass it).
        max_episode_steps: A limit on decisions besides `episode_steps` (default `None`, as the registered
            self-triggered ids).
        autoreset_mode: `"NextStep"` (default), `"SameStep"` or `"Disabled"` (or the `AutoresetMode`).
        compile: Compile the batched plant (default); `False`: CasADi's virtual machine.
        fast_holds: Take the held steps as array operations where the trigger batch can
            (`TriggerVectorEnv`'s and `ReachTriggerVectorEnv`'s `fast_holds`); `False`: through the lanes'
            own code.
        **kwargs: Every other argument of `SelfTriggerEnv` (`max_hold`, `measurement_penalty`,
            `solve_penalty`, `episode_steps`, `mpc_settings`, ...) and of its trigger and torque
            environments, the same for every environment. `env=` and a `render_mode` are refused.

    Attributes:
        prototype: The single self-triggered environment whose trigger environment the batch's lanes copy
            (never stepped).
        trigger_batch: The batch of trigger environments the held steps run on.
        lanes: Its lanes (`trigger_batch.lanes`).

    Raises:
        ValueError: A bad argument (as `SelfTriggerEnv`'s, or `num_envs`, `autoreset_mode`, ...).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    #: The single environment of every environment of the batch.
    single_class: ClassVar[type[SelfTriggerEnv]] = SelfTriggerEnv

    def __init__(
        self,
        num_envs: int = 1,
        robot: Any = None,
        *,
        max_episode_steps: int | None = None,
        autoreset_mode: Any = AutoresetMode.NEXT_STEP,
        compile: bool = True,
        fast_holds: bool = True,
        **kwargs: Any,
    ) -> None:
        if "env" in kwargs:
            raise ValueError(f"{type(self).__name__} builds its environments: pass robot=, not env=")
        if kwargs.get("render_mode") is not None:
            raise ValueError("the vector environment does not render: render_mode must be None")
        if robot is None:
            raise ValueError("pass robot= (a name or URDF path)")
        self.num_envs = n = check_num_envs(num_envs)
        prototype = self.single_class(robot, **kwargs)
        self.prototype = prototype
        batch_class = _ReachTriggerBatch if self.single_class is ReachSelfTriggerEnv else _TriggerBatch
        self.trigger_batch = batch_class(prototype.trigger, n, compile, bool(fast_holds))
        self.lanes = self.trigger_batch.lanes
        self.mpc = prototype.mpc
        self.max_hold, self.episode_steps = prototype.max_hold, prototype.episode_steps
        self.solve_penalty, self.measurement_penalty = prototype.solve_penalty, prototype.measurement_penalty
        self.render_mode = None
        self.single_observation_space = prototype.observation_space
        self.single_action_space = prototype.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.obs_slices = prototype.obs_slices
        robot_ = self.trigger_batch.robot
        self._nx, self._nu = robot_.nx, robot_.nu
        self._u_min, self._u_max = np.asarray(robot_.u_min, float), np.asarray(robot_.u_max, float)
        self._dt = self.trigger_batch.dt
        self._observations = np.zeros((n, self.single_observation_space.shape[0]))
        self._init_episodes(max_episode_steps, autoreset_mode)
        self._t = np.zeros(n, dtype=np.int64)
        #: Per environment, the single environment's decision logic over its lane (`_measure_and_solve`).
        self._twins = [_twin(prototype, lane) for lane in self.lanes]
        self._truncated = np.zeros(n, dtype=bool)

    @property
    def disturbance_bound(self) -> float:
        """The bound on `||w||` of every environment."""
        return self.trigger_batch.disturbance_bound

    def close(self, **kwargs: Any) -> None:
        """Close the trigger batch."""
        self.trigger_batch.close()
        super().close(**kwargs)

    # -- the decision point -------------------------------------------------------------------------
    def _measure_and_solve(self, i: int) -> None:
        """`SelfTriggerEnv`'s measurement and solve for environment `i`: its next decision's plan.

        The single environment's own code, on environment `i`'s twin (its lane as the trigger
        environment), with the environment's warm start (and task) in the shared NMPC.
        """
        batch = self.trigger_batch
        tasks = getattr(batch, "tasks", None)
        if tasks is not None:
            tasks.load(i)
        arrays, lane = batch.hold_arrays, self.lanes[i]
        if arrays is not None:  # the lane as the arrays left it
            arrays.push(i, lane, batch.batch.state[i])
        warm = batch.solves.warm
        warm.load(i)
        self._twins[i]._measure_and_solve()
        warm.store(i)
        if arrays is not None:
            arrays.pull(i, lane)

    @property
    def measurements(self) -> np.ndarray:
        """The measurements of every environment's episode so far (the decision at reset included)."""
        return np.array([twin.measurements for twin in self._twins], dtype=np.int64)

    # -- BatchedVectorEnv ------------------------------------------------------------------------------
    def _own_truncations(self) -> np.ndarray:
        return self._truncated

    def _reset_rows(self, rows: np.ndarray, states: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any]]:
        batch = self.trigger_batch
        batch._np_random = self.np_random  # one generator: the trigger batch draws from the batch's
        _, info = batch._reset_rows(rows, states)
        obs = np.empty((len(rows), self._observations.shape[1]))
        for j, i in enumerate(rows.tolist()):
            self._t[i] = 0
            self._twins[i].measurements = 0
            self._measure_and_solve(i)
            obs[j] = self.lanes[i].observe()
        info["measurements"] = self.measurements[rows].copy()
        info["n_solves"] = np.array([self.lanes[i].n_solves for i in rows.tolist()], dtype=np.int64)
        return obs, info

    def _step_rows(
        self, actions: Any, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        n, batch, lanes = self.num_envs, self.trigger_batch, self.lanes
        physics = batch.batch
        batch._np_random = self.np_random
        a = np.asarray(actions)
        if a.shape != (n,):
            raise ValueError(f"actions must have shape ({n},) (hold k = action + 1 steps), got {a.shape}")
        rows = np.flatnonzero(active).tolist()
        k = np.zeros(n, dtype=np.int64)
        values = a.tolist()
        for i in rows:
            k[i] = decode_hold(values[i], self.max_hold)  # raises, naming the range
        decisions = [twin._decision for twin in self._twins]
        failed = np.array([bool(d.get("failed", False)) for d in decisions])
        solves = np.array([int(d.get("solves", 0)) for d in decisions], dtype=np.int64)
        start_states = physics.state.copy()  # the decisions' measured states
        reward_cost = np.zeros(n)
        forced: list[str | None] = [None] * n
        terminated = np.zeros(n, dtype=bool)
        self._truncated = truncated = np.zeros(n, dtype=bool)
        running = active.copy()
        infos: list[dict[str, Any]] = []  # the sub-steps' info (fresh arrays every sub-step)
        zeros = np.zeros(n, dtype=np.int64)  # the held steps' action: hold
        asked = np.zeros(n, dtype=bool)
        dt, horizon, nu = self._dt, self.prototype.horizon, self._nu
        stepped: list[np.ndarray] = []  # per sub-step: the environments it stepped, and what they did
        record: dict[str, list[np.ndarray]] = {key: [] for key in ("x", "u", "cost", "distance", "vx", "vu")}
        for s in range(int(k.max(initial=0))):
            for i in np.flatnonzero(running).tolist():
                if failed[i] and s >= 1:
                    forced[i] = "solve_failed"  # the fallback acted on the decision's measurement
                    running[i] = False
                elif not failed[i] and not self._has_plan_left(i, horizon):
                    forced[i] = "plan_end"  # a guard: with K <= N a fresh plan never runs out
                    running[i] = False
            if not running.any():
                break
            raw, has_raw = self._unclipped(running & ~failed, asked)
            with np.errstate(all="ignore"):
                _, _, diverged, info = batch._step_rows(zeros, running)
            infos.append(info)
            applied, cost = info["applied_input"], info["reward_cost"]
            raw = np.where(has_raw[:, None], raw, applied)
            excess = np.maximum(raw - self._u_max, 0.0) + np.maximum(self._u_min - raw, 0.0)
            stepped.append(running.copy())
            record["x"].append(physics.state.copy())
            record["u"].append(np.array(applied, dtype=float).reshape(n, nu))
            record["cost"].append(-cost / dt)
            record["distance"].append(np.array(info["distance"], dtype=float))
            record["vx"].append(np.array(info["constraint_violation"], dtype=float))
            record["vu"].append(np.linalg.norm(excess, axis=1))
            run = np.flatnonzero(running)
            solves[run] += info["solved"][run]  # forced by the trigger environment after a failed solve
            reward_cost[run] += cost[run]
            self._t[run] += 1
            truncated[run] |= self._t[run] >= self.episode_steps
            terminated[run] = diverged[run]
            ended = running & (terminated | truncated)
            switched = info.get("goal_switched")
            cut = running & ~ended & (switched if switched is not None else False)
            for i in np.flatnonzero(cut).tolist():
                forced[i] = "goal_switch"  # also after the hold's last step
            running &= ~ended & ~cut & (s + 1 < k)
        reward_solve = -self.solve_penalty * solves
        reward_measurement = np.full(n, -self.measurement_penalty)
        status = np.array([d.get("status", "") for d in decisions], dtype=object)
        solve_time = np.array([float(d.get("solve_time", 0.0)) for d in decisions])
        for i in rows:
            if not (terminated[i] or truncated[i]):
                self._measure_and_solve(i)  # the twin's next decision (`decisions` keeps this one's)
        obs = self._observations.copy()
        arrays = batch.hold_arrays
        for i in rows:
            if arrays is not None:  # an episode's end has no measurement: the lane as the arrays left it
                arrays.push(i, lanes[i], physics.state[i])
            obs[i] = lanes[i].observe()
        info = _last_info(infos, stepped)
        info.update(self._sequences(rows, start_states, stepped, record))
        info.update(
            {
                "k": k,
                "measurements": self.measurements,
                "n_solves": np.array([lane.n_solves for lane in lanes], dtype=np.int64),
                "solves": solves,
                "forced": np.array(forced, dtype=object),
                "solve_failed": failed,
                "solver_status": status,
                "solve_time": solve_time,
                "reward_cost": reward_cost,
                "reward_solve": reward_solve,
                "reward_measurement": reward_measurement,
            }
        )
        rewards = reward_cost + reward_solve + reward_measurement
        return obs, rewards, terminated, info

    def _has_plan_left(self, i: int, horizon: int) -> bool:
        """Whether environment `i` holds a plan with inputs left (the arrays', which lead, or its lane's)."""
        arrays = self.trigger_batch.hold_arrays
        if arrays is not None:
            return bool(arrays.has_plan[i]) and int(arrays.age[i]) < horizon
        lane = self.lanes[i]
        return lane.plan is not None and lane.plan_age < horizon

    def _unclipped(self, rows: np.ndarray, asked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The held inputs before the clipping of the environments `rows` (a mask) that hold their plan.

        Returns:
            `(B, nu)` inputs and the mask of the environments that have one (`unclipped_hold_input`: the
            others solve, forced, and their applied input is their raw input).
        """
        n, nu = self.num_envs, self._nu
        arrays = self.trigger_batch.hold_arrays
        raw, has = np.zeros((n, nu)), np.zeros(n, dtype=bool)
        if arrays is not None:
            hold, _ = arrays.holding(asked, rows)
            held = np.flatnonzero(hold)
            if len(held):
                raw[held] = arrays.unclipped(held, self.trigger_batch.batch.state[held])
                has[held] = True
            return raw, has
        for i in np.flatnonzero(rows).tolist():
            u = self.lanes[i].unclipped_hold_input()
            if u is not None:
                raw[i], has[i] = u, True
        return raw, has

    def _sequences(
        self,
        rows: list[int],
        start: np.ndarray,
        stepped: list[np.ndarray],
        record: dict[str, list[np.ndarray]],
    ) -> dict[str, np.ndarray]:
        """Each environment's sequences of the decision (`states`, `inputs`, ...) from the sub-steps."""
        n, nu, nx = self.num_envs, self._nu, self._nx
        out = {key: np.empty(n, dtype=object) for key in _SEQUENCES}
        steps = np.zeros(n, dtype=np.int64)
        max_x, max_u = np.zeros(n), np.zeros(n)
        if stepped:
            mask = np.array(stepped)  # (S, B)
            arrays = {key: np.array(values) for key, values in record.items()}  # (S, B, ...)
        for i in rows:
            if stepped:
                sel = mask[:, i]
                x, u = arrays["x"][sel, i], arrays["u"][sel, i]
                cost, distance = arrays["cost"][sel, i], arrays["distance"][sel, i]
                vx, vu = arrays["vx"][sel, i], arrays["vu"][sel, i]
            else:
                x, u = np.zeros((0, nx)), np.zeros((0, nu))
                cost = distance = vx = vu = np.zeros(0)
            steps[i] = len(u)
            out["states"][i] = np.concatenate([start[i][None], x])
            out["inputs"][i], out["stage_costs"][i], out["distances"][i] = u, cost, distance
            out["violation_X"][i], out["violation_U"][i] = vx, vu
            max_x[i] = vx.max(initial=0.0)
            max_u[i] = vu.max(initial=0.0)
        return {"steps": steps, **out, "max_violation_X": max_x, "max_violation_U": max_u}


def _last_info(infos: list[dict[str, Any]], stepped: list[np.ndarray]) -> dict[str, Any]:
    """Every environment's info of its last sub-step (one gather per key over the stacked sub-steps)."""
    if not infos:
        return {}
    mask = np.array(stepped)  # (S, B)
    count = len(infos)
    last = count - 1 - np.argmax(mask[::-1], axis=0)  # an environment that never stepped: the last one
    envs = np.arange(mask.shape[1])
    out: dict[str, Any] = {}
    for key in infos[0]:
        if key.startswith("_"):
            continue
        if count == 1:
            out[key] = infos[0][key]
        else:
            out[key] = np.stack([info[key] for info in infos])[last, envs]
    return out


def _twin(prototype: SelfTriggerEnv, lane: Any) -> SelfTriggerEnv:
    """A self-triggered environment over `lane` (never stepped): its measurements and decisions."""
    twin = object.__new__(type(prototype))  # it holds solvers: no copy
    twin.__dict__.update(prototype.__dict__)
    twin.trigger = lane
    twin.measurements = 0
    twin._decision = {}
    return twin


class ReachSelfTriggerVectorEnv(SelfTriggerVectorEnv):
    """The goal-conditioned twin: `ReachSelfTriggerEnv`'s batch, over a `ReachTriggerVectorEnv`."""

    single_class: ClassVar[type[SelfTriggerEnv]] = ReachSelfTriggerEnv
