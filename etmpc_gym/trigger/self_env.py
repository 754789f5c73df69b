"""Self-triggered environments: at every solve the policy decides how long to hold before measuring again.

`SelfTriggerEnv` composes a recompute-or-hold environment (`TriggerEnv`, or `ReachTriggerEnv` for the
goal-conditioned tasks): it reuses its NMPC, its stored plan, its nominal prediction, its hold law and its
observation, and only changes who decides and when. The class docstring is the spec; the certificates
that choose the hold length are in `etmpc_gym.trigger.self_certificate`, the theory in `docs/theory.md`
and the usage in `docs/self_triggered.md`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.env import DEFAULT_SOLVE_PENALTY, HOLD, TriggerEnv
from etmpc_gym.trigger.reach import ReachTriggerEnv

__all__ = [
    "DEFAULT_MEASUREMENT_PENALTY",
    "FORCED_REASONS",
    "ReachSelfTriggerEnv",
    "SelfTriggerEnv",
    "decode_hold",
]

DEFAULT_MEASUREMENT_PENALTY = 0.01
#: Why a hold ended before its `k` steps (`info["forced"]`; `None` when it ran its `k` steps).
FORCED_REASONS = ("solve_failed", "plan_end", "goal_switch")
_EPISODE_STEPS = 200  # etmpc_gym.MAX_EPISODE_STEPS (not imported: the package imports nothing heavy)


def decode_hold(action: Any, max_hold: int) -> int:
    """The hold length `k = action + 1` of a `Discrete(max_hold)` action.

    Accepts a Python or numpy integer (or an integral float, also as a one-element array) in
    `0..max_hold-1`.

    Raises:
        ValueError: Anything else, naming the allowed range.
    """
    value = None
    if isinstance(action, int | np.integer) and not isinstance(action, bool):
        value = int(action)
    elif action is not None and not isinstance(action, str | bytes | bool):
        array = np.asarray(action)
        if array.size == 1 and array.dtype.kind in "iuf":
            number = float(array.ravel()[0])
            if math.isfinite(number) and number == int(number):
                value = int(number)
    if value is None or not 0 <= value < max_hold:
        raise ValueError(
            f"action must be an integer in 0..{max_hold - 1} (hold k = action + 1 steps, 1 <= k <= "
            f"max_hold = {max_hold}), got {action!r}"
        )
    return value + 1


class SelfTriggerEnv(gym.Env[np.ndarray, np.int64]):
    """At every solve the policy chooses how many steps `k` the plan runs before the next measurement.

    ## Description
    One step of this environment is one decision, made right after a measurement and a solve of the
    embedded robust NMPC: the plan `u*(0..N-1)` from the measured `x` is known, and the action picks the
    number of plant steps `k` in `1..K` to run it before the controller measures (and solves) again.
    During those `k` steps the controller sees nothing: every input is the plan's `u*(m)`, `m = 0..k-1`,
    open loop (the paper's (6)). With the feedback tube (`MPCSettings(tightening="feedback")`) the plan
    carries the ancillary feedback `u*(m) + K_m (x - xhat_m)`; without a measurement it acts on the
    *predicted* state `x = xhat_m`, where it is zero: the held inputs are the plan's, exactly. Laws that
    need the measured state (`hold="feedback"`, dual mode's local controller) are refused. The plant
    runs with its disturbance as in the torque environment.

    It is built by composition: `self.trigger` is the recompute-or-hold environment (`TriggerEnv`, or
    `ReachTriggerEnv` in `ReachSelfTriggerEnv`), which solves, stores the plan and its nominal prediction,
    applies the held inputs and builds the observation; this class only decides when it measures.

    ## Action Space
    `Discrete(K)`: action `a` holds `k = a + 1` steps. `K = max_hold`, `1 <= K <= N` (default `N`, the
    plan's length: a hold never outruns its plan).

    ## Observation Space
    That of the composed trigger environment right after the solve (`obs_slices` names it): the measured
    `x`, `xhat = x`, `e = 0`, `plan_age = 0`, the distance to the goal, the rules' ratios (0 after a
    solve), whether `x` is in `Phi` and, with `cost_check=True`, the candidate check of the fresh plan
    (`cost_plan = J*`); the reach twin appends the goal. After the episode's last step (no decision
    follows) it is the observation at the last state, without a solve.

    ## Rewards
    The sum of the `k` stage-cost rewards `-L(x_i, u_i) dt`, minus `solve_penalty` per solve of the
    decision (one, plus any that a failed solve forced) and minus `measurement_penalty` (one measurement
    per decision). The terms are in `info` (`reward_cost`, `reward_solve`, `reward_measurement`).

    ## Episode End
    `terminated` when the torque environment terminates (a diverged state). `truncated` after
    `episode_steps` plant steps (default 200, the registered trigger environments' length): a hold that
    would run past it is cut there. The registered ids add no `TimeLimit` (it would count decisions).

    ## Info
    The last plant step's `info` from the trigger environment (`distance`, `constraint_violation`,
    `time`, and `goal`, `goal_switched` on a task), then: `k` (asked), `steps` (run), `measurements` and
    `n_solves` (so far in the episode, the decision at reset included), `solves` (this decision's),
    `states` (`(steps + 1, nx)`: the measured state of the decision, then every state the plant went
    through, for plots and metrics, never seen by the policy), `inputs` (`(steps, nu)`), `stage_costs`,
    `distances`, `violation_X` (per step, the Euclidean distance of the state to `X`), `violation_U` (per
    step, the Euclidean distance of the input *before clipping* to `U`), `max_violation_X`,
    `max_violation_U`, `forced` (why the hold ended early, one of `FORCED_REASONS`: `"solve_failed"` (the
    decision's solve failed: the trigger environment's fallback acts one step, from the decision's
    measurement, so a plan it holds keeps its feedback on that measured state; then a new decision follows),
    `"plan_end"` (the plan held after a failed solve ran out), `"goal_switch"` (the task switched its goal:
    the plan for the old goal is dropped), or `None`), `solve_failed`, `solver_status`, `solve_time`
    (wall seconds of the decision's solves), `reward_cost`, `reward_solve`, `reward_measurement`.

    ## Arguments
    `robot` (or `env=` a torque environment), `max_hold` (`K`), `measurement_penalty`, `solve_penalty`,
    `episode_steps`, and every argument of `TriggerEnv` (`mpc_settings`, `cost_check`, ...) and of the
    torque environment (`disturbance`, `disturbance_bound`, ...), except `hold="feedback"` and
    `dual_mode=True`.

    ## Version History
    - v0: initial release.
    """

    metadata: ClassVar[dict[str, Any]] = TriggerEnv.metadata
    #: The recompute-or-hold environment composed.
    trigger_class: ClassVar[type[TriggerEnv]] = TriggerEnv

    def __init__(
        self,
        robot: str | None = None,
        *,
        env: gym.Env | None = None,
        mpc_settings: MPCSettings | Mapping[str, Any] | None = None,
        max_hold: int | None = None,
        measurement_penalty: float = DEFAULT_MEASUREMENT_PENALTY,
        solve_penalty: float = DEFAULT_SOLVE_PENALTY,
        episode_steps: int = _EPISODE_STEPS,
        **kwargs: Any,
    ) -> None:
        if kwargs.get("hold", "open_loop") != "open_loop":
            raise ValueError(
                f"hold={kwargs['hold']!r} feeds back the measured state, which a self-triggered hold does "
                "not have: use hold='open_loop' (the default)"
            )
        if kwargs.get("dual_mode", False):
            raise ValueError(
                "dual_mode=True applies h(x) to the measured state, which a self-triggered hold does not "
                "have: use dual_mode=False (the default)"
            )
        if not (isinstance(measurement_penalty, int | float) and math.isfinite(measurement_penalty)):
            raise ValueError(f"measurement_penalty must be finite and >= 0, got {measurement_penalty!r}")
        if measurement_penalty < 0:
            raise ValueError(f"measurement_penalty must be finite and >= 0, got {measurement_penalty!r}")
        if not (isinstance(episode_steps, int | np.integer) and episode_steps >= 1):
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps!r}")
        if env is not None:
            env = env.unwrapped
        self.trigger = self.trigger_class(
            robot, env=env, mpc_settings=mpc_settings, solve_penalty=solve_penalty, **kwargs
        )
        inner = self.trigger
        n = inner.horizon
        if max_hold is None:
            max_hold = n
        if not (isinstance(max_hold, int | np.integer) and not isinstance(max_hold, bool)):
            raise ValueError(f"max_hold must be an integer in [1, N={n}], got {max_hold!r}")
        if not 1 <= max_hold <= n:
            raise ValueError(
                f"max_hold must be in [1, N={n}] (a hold cannot outrun its plan), got {max_hold}"
            )
        self.max_hold = int(max_hold)
        self.measurement_penalty = float(measurement_penalty)
        self.solve_penalty = inner.solve_penalty
        self.episode_steps = int(episode_steps)
        self.action_space = spaces.Discrete(self.max_hold)
        self.observation_space = inner.observation_space
        self.obs_slices = inner.obs_slices
        self.render_mode = inner.render_mode
        # What agents and the learned features read of a trigger environment.
        self.torque_env, self.mpc, self.horizon, self.nx = inner.torque_env, inner.mpc, n, inner.nx
        self.continuous, self.observe_rules, self.cost_check = inner.continuous, inner.observe_rules, False
        self.cost_check = inner.cost_check
        robot_ = inner.torque_env.robot
        self._u_min, self._u_max = np.asarray(robot_.u_min, float), np.asarray(robot_.u_max, float)
        self._t = 0
        self.measurements = 0
        self._decision: dict[str, Any] = {}

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the trigger environment, measure and solve: the first decision's observation."""
        super().reset(seed=seed)
        _, info = self.trigger.reset(seed=seed, options=options)
        self._t = 0
        self.measurements = 0
        self._measure_and_solve()
        info.update(measurements=self.measurements, n_solves=self.trigger.n_solves)
        return self.trigger.observe(), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Run the plan `k = action + 1` steps without measuring, then measure and solve."""
        k = decode_hold(action, self.max_hold)
        inner = self.trigger
        decision = self._decision
        solves = decision["solves"]
        states = [inner.measured_state.copy()]
        inputs, costs, distances, viol_x, viol_u = [], [], [], [], []
        reward_cost, forced, terminated, truncated = 0.0, None, False, False
        info: dict[str, Any] = {}
        for i in range(k):
            if decision["failed"] and i >= 1:
                forced = "solve_failed"  # the fallback acted on the decision's measurement: decide again
                break
            if not decision["failed"] and (inner.plan is None or inner.plan_age >= inner.horizon):
                forced = "plan_end"  # a guard: with K <= N a fresh plan never runs out
                break
            unclipped = None if decision["failed"] else inner.unclipped_hold_input()
            _, _, terminated, truncated, info = inner.step(HOLD)
            if info["solved"]:  # forced by the trigger environment after a failed solve
                solves += 1
            u = info["applied_input"]
            raw = u if unclipped is None else unclipped
            excess = np.maximum(raw - self._u_max, 0.0) + np.maximum(self._u_min - raw, 0.0)
            states.append(inner.measured_state.copy())
            inputs.append(np.array(u, dtype=float))
            costs.append(-float(info["reward_cost"]) / inner.torque_env.dt)
            distances.append(float(info["distance"]))
            viol_x.append(float(info["constraint_violation"]))
            viol_u.append(float(np.linalg.norm(excess)))
            reward_cost += float(info["reward_cost"])
            self._t += 1
            if self._t >= self.episode_steps:
                truncated = True
            if terminated or truncated:
                break
            if info.get("goal_switched"):
                forced = "goal_switch"
                break
        reward_solve = -self.solve_penalty * solves
        reward_measurement = -self.measurement_penalty
        failed, status, solve_time = decision["failed"], decision["status"], decision["solve_time"]
        if not (terminated or truncated):
            self._measure_and_solve()
        nu = inner.torque_env.robot.nu
        info.update(
            {
                "k": k,
                "steps": len(inputs),
                "measurements": self.measurements,
                "n_solves": inner.n_solves,
                "solves": solves,
                "states": np.array(states),
                "inputs": np.array(inputs).reshape(len(inputs), nu),
                "stage_costs": np.array(costs),
                "distances": np.array(distances),
                "violation_X": np.array(viol_x),
                "violation_U": np.array(viol_u),
                "max_violation_X": max(viol_x, default=0.0),
                "max_violation_U": max(viol_u, default=0.0),
                "forced": forced,
                "solve_failed": failed,
                "solver_status": status,
                "solve_time": solve_time,
                "reward_cost": reward_cost,
                "reward_solve": reward_solve,
                "reward_measurement": reward_measurement,
            }
        )
        reward = reward_cost + reward_solve + reward_measurement
        return inner.observe(), reward, bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """Render the torque environment."""
        return self.trigger.render()

    def close(self) -> None:
        """Close the trigger environment."""
        self.trigger.close()

    def __reduce_ex__(self, protocol: Any) -> Any:
        """Refuse to pickle (compiled solvers inside), with what to do instead."""
        raise TypeError(
            "a SelfTriggerEnv cannot be pickled: it holds compiled CasADi solvers; build one in each "
            "process instead (e.g. pass a factory such as `lambda: gym.make(env_id, **kwargs)`)"
        )

    # -- the decision point -------------------------------------------------------------------------
    @property
    def plan_inputs(self) -> np.ndarray:
        """The inputs of the plan of the current decision, `(N, nu)` (read-only view)."""
        return self.trigger.plan.u

    @property
    def plan_states(self) -> np.ndarray:
        """The nominal prediction of the current plan from the measured state, `(N + 1, nx)`."""
        return self.trigger.plan_prediction

    @property
    def plan_bounds(self) -> Any:
        """The plan's `PlanBounds` (`etmpc_gym.trigger.plan_bounds`), or `None` without the plan analysis."""
        inner = self.trigger
        return inner.rule_bounds if inner.analyzer is not None and inner.plan is not None else None

    @property
    def decision_valid(self) -> bool:
        """Whether the current decision has a fresh plan (its solve succeeded, or recovered)."""
        return not self._decision.get("failed", True) and self.trigger.plan is not None

    def _measure_and_solve(self) -> None:
        """Measure the state and solve from it: the next decision's plan (the trigger environment's solve)."""
        inner = self.trigger
        self.measurements += 1
        # A failed solve without recovery: the trigger environment's next step solves again (forced) or
        # falls back; with a recovery plan the plan is followed like any other.
        solve = inner.solve_now(force_after_recovery=False)
        failed = solve.failed and not solve.recovered and solve.fallback == "none"
        status, solve_time = solve.status, solve.solve_time
        if inner.mpc.ancillary is not None and inner.plan is not None:
            if failed:
                # No new plan, but a fresh measurement: the old plan's first step after it is held with
                # its feedback on the measured state (then the environment measures again).
                inner.restore_hold_feedback()
            else:
                # The ancillary feedback acts on the predicted state, where it is zero (class docstring).
                inner.drop_hold_feedback()
        if inner.candidate is not None:
            inner.update_cost_check()
        solve_time = solve_time if inner.report_timing else 0.0
        self._decision = {"failed": failed, "status": status, "solve_time": solve_time, "solves": 1}


class ReachSelfTriggerEnv(SelfTriggerEnv):
    """`SelfTriggerEnv` on a goal-conditioned task (`etmpc_gym/...ReachSelfTrigger-v0`).

    The composed environment is a `ReachTriggerEnv`: the NMPC follows the task's goal (parametric solver),
    the observation carries the goal. A goal switch during a hold ends the hold (`info["forced"] =
    "goal_switch"`): the next decision measures and solves for the new goal. With `task="track"` the
    terminal ingredients are `ReachTriggerEnv`'s (`track_terminal`): the certified holds
    (`HoldCertificate`) are checked against the terminal set that moves with the reference and need
    `track_terminal="moving"`; the default keeps the terminal cost only (`"cost"`: no dual mode or cost
    check here), under which the fixed schedules and the paper's rule run and the certificates refuse the
    environment. Arguments: those of `SelfTriggerEnv`, of `ReachTriggerEnv` (`track_terminal`) and of
    `ReachEnv` (`task`, `goal_period`, `goal_tolerance`, ...).
    """

    trigger_class: ClassVar[type[TriggerEnv]] = ReachTriggerEnv
