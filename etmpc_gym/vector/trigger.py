"""`TriggerVectorEnv`: `num_envs` recompute-or-hold environments sharing one NMPC, plants stepped as arrays.

The native vector twin of `etmpc_gym.trigger.env.TriggerEnv` (whose class docstring is the spec of every
environment of the batch: the action `0` hold / `1` recompute, the observation, the reward, the forced
solves, the failure handling, `info`). One step of the batch:

1. every environment decides and, where it recomputes (asked or forced), solves: one loop over the
   solving environments, each from its own warm start, through the one compiled NMPC the batch shares
   (its warm start is swapped in and out around each solve, `RobustNMPC.warm_start()` /
   `set_warm_start`), then takes its input;
2. the `B` plants advance in one compiled call and the disturbances are drawn in one array operation
   (`etmpc_gym.vector.torque.TorqueBatch`), with the torque environment's saturation, cost and
   measurements on arrays;
3. every environment advances its plan's prediction and its triggering rules and builds its
   observation, with `TriggerEnv`'s own code.

The environments that hold in a step (no solve: the plan's input open loop, the feedback hold of the
default settings' tube or of `hold="feedback"`, and in dual mode the local controller inside `Phi`) take
steps 1 and 3 as array operations instead (`etmpc_gym.vector.hold_arrays.HoldArrays`, where the
configuration allows: discrete time, no cost check, the rules with the plan's bounds); only the others run
through their lanes.

Steps 1 and 3 are `TriggerEnv`'s public step phases (`begin_step`, `solve_now`, `choose_input`,
`finish_step`, `observe`; `etmpc_gym.trigger.phases`). Each environment of the batch is a *lane*
(`TriggerEnv.lane()`): a `TriggerEnv` that shares the built parts of the first one (the NMPC and its
compiled functions, the plan analysis, the hold law, the cost check, the torque environment's plant,
which the lanes read and never step) and keeps its own episode (the plan, its prediction and age, the
rules; the batch keeps its warm start). Building the batch therefore costs one `TriggerEnv`
plus a few kilobytes per environment, whatever `B`.

With `num_envs = 1` and the same seed and actions, a trajectory equals the single environment's to
round-off (the plant's twin, `etmpc_gym.vector.plant`; the solves then see states that differ by about
1e-15 and return plans equal to the solver's round-off). Wall-clock `solve_time` and `check_time` are
measured per environment as in the single environment.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from etmpc_gym.trigger.env import TriggerEnv
from etmpc_gym.trigger.interface import decode_action
from etmpc_gym.trigger.rules import RULE_INFO_KEYS
from etmpc_gym.vector.base import BatchedVectorEnv, check_num_envs
from etmpc_gym.vector.hold_arrays import HoldArrays, applies_to
from etmpc_gym.vector.solves import BatchSolves, check_solve_threads
from etmpc_gym.vector.torque import TorqueBatch

__all__ = ["DecisionColumns", "TriggerVectorEnv"]


class TriggerVectorEnv(BatchedVectorEnv):
    """`num_envs` recompute-or-hold environments of one arm (see the module docstring).

    Args:
        num_envs: The batch size `B` (>= 1).
        robot: As `TriggerEnv` (the registered ids pass it).
        max_episode_steps: The time limit (`None`: none; `gym.make_vec` passes the registration's 200).
        autoreset_mode: `"NextStep"` (default), `"SameStep"` or `"Disabled"` (or the `AutoresetMode`).
        compile: Compile the batched plant (default); `False`: CasADi's virtual machine. The NMPC's own
            compilation is `mpc_settings`' `compile`, as in the single environment.
        solve_threads: Solve the environments that recompute in one step on this many threads (default
            1: one after another through the shared NMPC). With `k > 1` the batch builds `k - 1` more
            NMPCs of the same settings (one per thread; each solves from the warm start of the
            environment it solves for), and a step in which at least two environments solve hands their
            OCP solves to a thread pool (CasADi's compiled solvers release the GIL for part of a solve);
            recoveries after a failed solve stay in the stepping thread.
        fast_holds: Take the hold steps of the batch (open loop, feedback, dual mode's local controller)
            as array operations (`HoldArrays`) where the configuration allows (default); `False`: every
            step through the lanes' own code (the reference the arrays are tested against).
        **trigger_kwargs: Every other argument of `TriggerEnv` (`mpc_settings`, `solve_penalty`, `hold`,
            `dual_mode`, `cost_check`, `observe_rules`, `report_timing`, ...) and of the torque environment
            (`dt`, `time_model`, `disturbance`, ...), the same for every environment. `env=` and a
            `render_mode` are refused.

    Attributes:
        lanes: The environments' `TriggerEnv`s (their plans, rules and observations; never stepped).
        batch: The physics (`TorqueBatch`).
        mpc: The shared NMPC.

    Raises:
        ValueError: A bad argument (as `TriggerEnv`'s, or `num_envs`, `autoreset_mode`, ...).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        robot: Any = None,
        *,
        max_episode_steps: int | None = None,
        autoreset_mode: Any = AutoresetMode.NEXT_STEP,
        compile: bool = True,
        fast_holds: bool = True,
        solve_threads: int = 1,
        **trigger_kwargs: Any,
    ) -> None:
        if "env" in trigger_kwargs:
            raise ValueError(
                "TriggerVectorEnv builds its environments: pass robot= and their arguments, not env="
            )
        if trigger_kwargs.get("render_mode") is not None:
            raise ValueError("the vector environment does not render: render_mode must be None")
        if robot is None:
            raise ValueError("pass robot= (a name or URDF path)")
        self.num_envs = n = check_num_envs(num_envs)
        check_solve_threads(solve_threads)  # before the NMPC is built
        prototype = self._prototype(robot, trigger_kwargs)
        self.prototype = prototype
        self.mpc = prototype.mpc
        self.lanes = self._make_lanes(prototype, n)
        self.batch = TorqueBatch(prototype.torque_env, n, compile=compile)
        #: The batch's solves: one warm start per environment, the solve threads (`BatchSolves`).
        self.solves = BatchSolves(prototype, n, solve_threads)
        #: The hold steps as arrays where the configuration allows (`hold_arrays`), else `None`.
        self.hold_arrays = HoldArrays(prototype, n) if fast_holds and applies_to(prototype) else None
        self.robot, self.dt = prototype.torque_env.robot, prototype.torque_env.dt
        self.solve_penalty = prototype.solve_penalty
        self.render_mode = None
        self.single_observation_space = prototype.observation_space
        self.single_action_space = prototype.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.obs_slices = prototype.obs_slices
        self._nx = self.robot.nx
        self._observations = np.zeros((n, self.single_observation_space.shape[0]))
        self._init_episodes(max_episode_steps, autoreset_mode)
        #: What a plain hold reports as its `hold_source` (`"feedback"` under the tube or `hold="feedback"`).
        self._hold_source = "feedback" if prototype.holding.feedback else "plan"
        self._constant_info = {
            "rule_constants": np.full(n, prototype.rule_constants, dtype=object),
            "hold_mode": np.full(n, prototype.hold_mode, dtype=object),
            "dual_mode_invariant": np.full(n, prototype.dual_mode_invariant),
            "max_hold": np.full(n, prototype.max_hold, dtype=np.int64),
            "held": np.full(n, "held", dtype=object),
            "plan": np.full(n, self._hold_source, dtype=object),
        }

    @property
    def disturbance_bound(self) -> float:
        """The bound on `||w||` of every environment."""
        return self.batch.disturbance_bound

    def _prototype(self, robot: Any, trigger_kwargs: dict[str, Any]) -> TriggerEnv:
        """The batch's first environment (its NMPC and compiled parts are the batch's)."""
        return TriggerEnv(robot, **trigger_kwargs)

    def _make_lanes(self, prototype: TriggerEnv, n: int) -> list[TriggerEnv]:
        """The `n` environments of the batch (the prototype first, then its `lane()`s)."""
        return [prototype] + [prototype.lane() for _ in range(n - 1)]

    def sync(self) -> None:
        """Write the holding environments' state into their lanes (`lanes[i]` is then up to date)."""
        if self.hold_arrays is not None:
            for i, lane in enumerate(self.lanes):
                self.hold_arrays.push(i, lane, self.batch.state[i])

    def _reset_rows(self, rows: np.ndarray, states: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any]]:
        distance = self.batch.reset_rows(self.np_random, rows, states)
        obs = np.empty((len(rows), self._observations.shape[1]))
        arrays = self.hold_arrays
        for j, i in enumerate(rows.tolist()):
            lane = self.lanes[i]
            self.solves.warm.forget(i)
            obs[j] = lane.start_episode(self.batch.state[i].copy())
            if arrays is not None:
                arrays.pull(i, lane)
        zeros = np.zeros(len(rows))
        info = {"distance": distance, "n_solves": zeros.astype(np.int64), "plan_age": zeros.astype(np.int64)}
        info["prediction_error"] = zeros
        return obs, info

    def _recompute(self, actions: Any) -> np.ndarray:
        """The decoded actions: whether each environment asks for a solve (`decode_action`'s rules)."""
        n = self.num_envs
        a = np.asarray(actions)
        if a.shape != (n,):
            raise ValueError(f"actions must have shape ({n},) (0 hold, 1 recompute), got {a.shape}")
        numeric = a.dtype.kind in "biu" or (a.dtype.kind == "f" and np.isfinite(a).all())
        if numeric and ((a == 0) | (a == 1)).all():
            return a == 1
        return np.array([decode_action(value) for value in a.tolist()])  # raises, naming the bad one

    def _step_rows(
        self, actions: Any, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        n, batch, lanes, arrays = self.num_envs, self.batch, self.lanes, self.hold_arrays
        recompute = self._recompute(actions)
        U = np.zeros((n, self.robot.nu))
        local_rows = np.zeros(0, dtype=np.int64)
        if arrays is not None:
            hold, local = arrays.holding(recompute, active)
            taken = hold if local is None else hold | local
            general = np.flatnonzero(active & ~taken).tolist()
            hold_rows = np.flatnonzero(hold)
            if local is not None:
                local_rows = np.flatnonzero(local)
        else:
            general, hold_rows = np.flatnonzero(active).tolist(), local_rows
        wants = recompute.astype(np.int64).tolist()  # Python ints: `decode_action`'s fast path
        decisions: list[Any] = [None] * n
        # 1. decide, solve where asked or forced, take the input (TriggerEnv.step before the plant)
        for i in general:
            lane = lanes[i]
            if arrays is not None:
                arrays.push(i, lane, batch.state[i])
            decisions[i] = lane.begin_step(wants[i])
        self.solves.run(lanes, decisions, [i for i in general if decisions[i].solved])
        for i in general:
            lane, d = lanes[i], decisions[i]
            U[i] = lane.choose_input(d)
        if len(hold_rows):
            U[hold_rows] = arrays.inputs(hold_rows, batch.state[hold_rows])
        if len(local_rows):
            U[local_rows] = arrays.local_inputs(local_rows, batch.state[local_rows])
        # 2. the plants, as arrays, with the torque environment's bookkeeping, in one call
        result = batch.step_batch(self.np_random, U, active)
        state_cost, control_cost = result["state_cost"], result["control_cost"]
        x_next = result["x_next"]
        path = result.get("path")
        stage_array = state_cost + control_cost
        # 3. the prediction, the rules and the observation of every lane (TriggerEnv.step after the plant)
        if general:
            obs, fields = self._finish_lanes(general, decisions, x_next, stage_array, path)
        else:  # every environment held (or is resetting): nothing solved, nothing failed
            obs = self._observations.copy()
            constant = self._constant_info
            no = np.zeros(n, dtype=bool)
            fields = {
                "solved": no,
                "forced": no.copy(),
                "solve_failed": no.copy(),
                "recovered": no.copy(),
                "solve_fallback": np.full(n, "none", dtype=object),
                "solve_time": np.zeros(n),
                "check_time": np.zeros(n),
                "solver_status": constant["held"].copy(),
                "hold_source": constant["plan"].copy(),
            }
        if len(hold_rows):
            every = len(hold_rows) == n
            x_hold = x_next if every else x_next[hold_rows]
            advanced = arrays.advance(hold_rows, x_hold, stage_array[hold_rows])
            if every:
                obs = advanced
            else:
                obs[hold_rows] = advanced
        if len(local_rows):
            obs[local_rows] = arrays.advance_local(
                local_rows, x_next[local_rows], result["disturbance"][local_rows], stage_array[local_rows]
            )
            fields["hold_source"][local_rows] = "local"
        if arrays is not None:  # the arrays hold every environment's episode (the lanes' pulled back)
            n_solves, ages, errors, terms = (
                arrays.n_solves.copy(),
                arrays.age.copy(),
                arrays.e.copy(),
                arrays.terms.T.copy(),
            )
        else:
            n_solves, ages, errors, terms = self._lane_fields()
        rewards, info = self._step_info(result, fields, U, (n_solves, ages, errors, terms))
        return obs, rewards, result["diverged"], info

    def _step_info(
        self,
        result: dict[str, Any],
        fields: dict[str, np.ndarray],
        U: np.ndarray,
        counters: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """The step's rewards and `info` arrays (`TriggerEnv`'s keys) from the plant's `result`.

        Args:
            result: `TorqueBatch.step_batch`'s arrays (`state_cost`, `control_cost`, `distance`, ...).
            fields: The decisions' arrays (`solved`, `forced`, ..., `hold_source`).
            U: The inputs asked for, `(B, nu)`.
            counters: `n_solves`, `plan_age`, `prediction_error` and the rules' terms `(6, B)`.
        """
        n, dt = self.num_envs, self.dt
        n_solves, ages, errors, terms = counters
        state_cost, control_cost = result["state_cost"], result["control_cost"]
        cost_reward = -(state_cost + control_cost) * dt
        reward_solve = -self.solve_penalty * fields["solved"]
        timing = self.prototype.report_timing
        info: dict[str, Any] = {
            "distance": result["distance"],
            "constraint_violation": result["violation"],
            "diverged": result["diverged"],
            "time": self.batch.time.copy(),
            "disturbance": result["disturbance"],
            "action_clipped": result["clipped"],
            "reward_state": -state_cost * dt,
            "reward_control": -control_cost * dt,
        }
        path = result.get("path")
        if path is not None:
            info["substep_states"] = path
        constant = self._constant_info
        info.update(
            {
                "solved": fields["solved"],
                "forced": fields["forced"],
                "solve_failed": fields["solve_failed"],
                "recovered": fields["recovered"],
                "solve_fallback": fields["solve_fallback"],
                "solve_time": fields["solve_time"] if timing else np.zeros(n),
                "check_time": fields["check_time"] if timing else np.zeros(n),
                "solver_status": fields["solver_status"],
                "n_solves": n_solves,
                "plan_age": ages,
                "max_hold": constant["max_hold"].copy(),
                "prediction_error": errors,
                "reward_cost": cost_reward,
                "reward_solve": reward_solve,
                "applied_input": U,
                "hold_source": fields["hold_source"],
                "rule_constants": constant["rule_constants"].copy(),
                "hold_mode": constant["hold_mode"].copy(),
                "dual_mode_invariant": constant["dual_mode_invariant"].copy(),
            }
        )
        for k, key in enumerate(RULE_INFO_KEYS):
            info[key] = terms[k]
        return cost_reward + reward_solve, info

    def close(self, **kwargs: Any) -> None:
        """Stop the solve threads (if any)."""
        self.solves.close()
        super().close(**kwargs)

    def _finish_lanes(
        self,
        general: list[int],
        decisions: list[Any],
        x_next: np.ndarray,
        stage_array: np.ndarray,
        path: np.ndarray | None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Phase 5 of the lanes that took the general path: their observations and decisions' fields."""
        n, lanes, arrays = self.num_envs, self.lanes, self.hold_arrays
        obs = self._observations.copy()
        stage, rows_next = stage_array.tolist(), x_next.tolist()
        columns = DecisionColumns(n, self._hold_source)
        for i in general:
            lane, d = lanes[i], decisions[i]
            lane.finish_step(d, np.array(rows_next[i]), stage[i], None if path is None else path[i])
            obs[i] = lane.observe()
            columns.record(i, d)
        if arrays is not None:
            arrays.pull_many(general, [lanes[i] for i in general])
        return obs, columns.fields()

    def _lane_fields(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`n_solves`, `plan_age`, `prediction_error` and the rules' terms `(6, B)`, read from the lanes."""
        lanes = self.lanes
        n_solves = np.array([lane.n_solves for lane in lanes], dtype=np.int64)
        ages = np.array([lane.plan_age for lane in lanes], dtype=np.int64)
        errors = np.array([lane.prediction_error for lane in lanes])
        terms = np.array([lane.rules.terms for lane in lanes], dtype=float)
        return n_solves, ages, errors, terms.T.copy()


class DecisionColumns:
    """The batch's per-environment decision fields of a step (`info`'s `solved`, `solver_status`, ...).

    Every environment starts as a hold on arrays (`"held"`, the batch's hold source); `record` writes the
    decision of an environment that took its lane's own step.
    """

    def __init__(self, n: int, hold_source: str) -> None:
        self.solved, self.forced = [False] * n, [False] * n
        self.failed, self.recovered = [False] * n, [False] * n
        self.solve_time, self.check_time = [0.0] * n, [0.0] * n
        self.status, self.source, self.fallback = ["held"] * n, [hold_source] * n, ["none"] * n

    def record(self, i: int, d: Any) -> None:
        """Environment `i`'s decision `d` (a `StepDecision`)."""
        self.solved[i], self.forced[i] = d.solved, d.forced
        self.failed[i], self.recovered[i] = d.failed, d.recovered
        self.solve_time[i], self.check_time[i] = d.solve_time, d.check_time
        self.status[i], self.source[i], self.fallback[i] = d.status, d.source, d.fallback

    def fields(self) -> dict[str, np.ndarray]:
        """The columns as arrays, keyed as in `info`."""
        return {
            "solved": np.array(self.solved),
            "forced": np.array(self.forced),
            "solve_failed": np.array(self.failed),
            "recovered": np.array(self.recovered),
            "solve_fallback": np.array(self.fallback, dtype=object),
            "solve_time": np.array(self.solve_time),
            "check_time": np.array(self.check_time),
            "solver_status": np.array(self.status, dtype=object),
            "hold_source": np.array(self.source, dtype=object),
        }
