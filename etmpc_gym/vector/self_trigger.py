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
that batching cuts. The held steps run through the lanes' own code (`fast_holds=False`): a held input of a
self-triggered hold needs its value before the clipping (`info["violation_U"]`), which the array holds do
not keep.

The episode counts plant steps (`episode_steps`, truncation as the single environment's), not decisions;
autoreset, seeding and the `info` masks follow `etmpc_gym.vector.base`. `info` holds the single
environment's keys; the per-decision sequences (`states`, `inputs`, `stage_costs`, `distances`,
`violation_X`, `violation_U`) and `forced` are object arrays (one entry per environment, of its own length).
The keys of the trigger environment's last plant step are those of each environment's last sub-step.

With `num_envs = 1` and the same seed and actions, a trajectory equals the single environment's to
round-off (`tests/vector/test_self_trigger.py`).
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
    def __init__(self, trigger: Any, num_envs: int, compile: bool) -> None:
        self._given = trigger
        super().__init__(num_envs, "prototype", compile=compile, fast_holds=False)


class _ReachTriggerBatch(_GivenTrigger, ReachTriggerVectorEnv):
    def __init__(self, trigger: Any, num_envs: int, compile: bool) -> None:
        self._given = trigger
        super().__init__(num_envs, "prototype", compile=compile)


class SelfTriggerVectorEnv(BatchedVectorEnv):
    """`num_envs` self-triggered environments of one arm (see the module docstring).

    Args:
        num_envs: The batch size `B` (>= 1).
        robot: As `SelfTriggerEnv` (the registered ids pass it).
        max_episode_steps: A limit on decisions besides `episode_steps` (default `None`, as the registered
            self-triggered ids).
        autoreset_mode: `"NextStep"` (default), `"SameStep"` or `"Disabled"` (or the `AutoresetMode`).
        compile: Compile the batched plant (default); `False`: CasADi's virtual machine.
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
        self.trigger_batch = batch_class(prototype.trigger, n, compile)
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
        warm = batch.solves.warm
        warm.load(i)
        self._twins[i]._measure_and_solve()
        warm.store(i)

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
        solves = np.zeros(n, dtype=np.int64)
        for i in rows:
            solves[i] = decisions[i]["solves"]
        traces: dict[int, dict[str, list]] = {
            i: {"states": [lanes[i].measured_state.copy()], "inputs": [], "stage_costs": [], "distances": []}
            for i in rows
        }
        viol_x: dict[int, list[float]] = {i: [] for i in rows}
        viol_u: dict[int, list[float]] = {i: [] for i in rows}
        reward_cost = np.zeros(n)
        forced: list[str | None] = [None] * n
        terminated = np.zeros(n, dtype=bool)
        self._truncated = truncated = np.zeros(n, dtype=bool)
        running = active.copy()
        last: dict[str, np.ndarray] = {}
        zeros = np.zeros(n, dtype=np.int64)  # the held steps' action: hold
        dt, horizon = self._dt, self.prototype.horizon
        for s in range(int(k.max(initial=0))):
            unclipped: dict[int, np.ndarray | None] = {}
            for i in np.flatnonzero(running).tolist():
                lane, failed = lanes[i], decisions[i]["failed"]
                if failed and s >= 1:
                    forced[i] = "solve_failed"  # the fallback acted on the decision's measurement
                    running[i] = False
                elif not failed and (lane.plan is None or lane.plan_age >= horizon):
                    forced[i] = "plan_end"  # a guard: with K <= N a fresh plan never runs out
                    running[i] = False
                else:
                    unclipped[i] = None if failed else lane.unclipped_hold_input()
            if not running.any():
                break
            with np.errstate(all="ignore"):
                _, _, diverged, info = batch._step_rows(zeros, running)
            for key, value in info.items():
                if key not in last:
                    last[key] = np.array(value, copy=True)
                else:
                    last[key][running] = value[running]
            applied, cost, distance = info["applied_input"], info["reward_cost"], info["distance"]
            violation, solved = info["constraint_violation"], info["solved"]
            switched = info.get("goal_switched")
            for i in np.flatnonzero(running).tolist():
                trace = traces[i]
                if solved[i]:  # forced by the trigger environment after a failed solve
                    solves[i] += 1
                u = applied[i]
                raw = u if unclipped[i] is None else unclipped[i]
                excess = np.maximum(raw - self._u_max, 0.0) + np.maximum(self._u_min - raw, 0.0)
                trace["states"].append(lanes[i].measured_state.copy())
                trace["inputs"].append(np.array(u, dtype=float))
                trace["stage_costs"].append(-float(cost[i]) / dt)
                trace["distances"].append(float(distance[i]))
                viol_x[i].append(float(violation[i]))
                viol_u[i].append(float(np.linalg.norm(excess)))
                reward_cost[i] += float(cost[i])
                self._t[i] += 1
                if self._t[i] >= self.episode_steps:
                    truncated[i] = True
                terminated[i] = bool(diverged[i])
                if terminated[i] or truncated[i]:
                    running[i] = False
                elif switched is not None and switched[i]:  # also after the hold's last step
                    forced[i] = "goal_switch"
                    running[i] = False
                elif s + 1 >= k[i]:
                    running[i] = False
        reward_solve = -self.solve_penalty * solves
        reward_measurement = np.full(n, -self.measurement_penalty)
        failed = np.array([bool(decisions[i].get("failed", False)) for i in range(n)])
        status = np.array([decisions[i].get("status", "") for i in range(n)], dtype=object)
        solve_time = np.array([float(decisions[i].get("solve_time", 0.0)) for i in range(n)])
        for i in rows:
            if not (terminated[i] or truncated[i]):
                self._measure_and_solve(i)  # the twin's next decision (`decisions` keeps this one's)
        obs = self._observations.copy()
        for i in rows:
            obs[i] = lanes[i].observe()
        info = {key: value for key, value in last.items() if not key.startswith("_")}
        steps = np.zeros(n, dtype=np.int64)
        sequences = {key: np.empty(n, dtype=object) for key in _SEQUENCES}
        for i in rows:
            trace = traces[i]
            steps[i] = len(trace["inputs"])
            sequences["states"][i] = np.array(trace["states"])
            sequences["inputs"][i] = np.array(trace["inputs"]).reshape(len(trace["inputs"]), self._nu)
            sequences["stage_costs"][i] = np.array(trace["stage_costs"])
            sequences["distances"][i] = np.array(trace["distances"])
            sequences["violation_X"][i] = np.array(viol_x[i])
            sequences["violation_U"][i] = np.array(viol_u[i])
        info.update(
            {
                "k": k,
                "steps": steps,
                "measurements": self.measurements.copy(),
                "n_solves": np.array([lane.n_solves for lane in lanes], dtype=np.int64),
                "solves": solves,
                **sequences,
                "max_violation_X": np.array([max(viol_x.get(i, []), default=0.0) for i in range(n)]),
                "max_violation_U": np.array([max(viol_u.get(i, []), default=0.0) for i in range(n)]),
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
