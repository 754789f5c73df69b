"""Recompute-or-hold environments: a torque environment with an embedded robust NMPC."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.mpc.nmpc import Plan, RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["HOLD", "RECOMPUTE", "TriggerEnv", "make_trigger_env"]

HOLD = 0
RECOMPUTE = 1
DEFAULT_SOLVE_PENALTY = 0.01


class TriggerEnv(gym.Env[np.ndarray, np.int64]):
    """At every step the policy decides: recompute the NMPC from the measured state, or hold the plan.

    ## Description
    Wraps a torque environment (`ManipulatorEnv`) and the robust NMPC of `etmpc_gym.mpc` built from the
    same model. A *solve* computes the plan `u*(k | k), ..., u*(k+N-1 | k)` from the measured `x_k`; a
    *hold* applies the next input of the stored plan, `u*(k+m | k)` after `m` held steps, open loop, as in
    the paper's (6). The paper's triggering rules are evaluated by the environment after every step and
    exposed in the observation, so that the agents of `agents` (periodic, event-triggered (24a)/(24b) and
    (19), threshold, learned) all decide from the same data.

    ## Action Space
    `Discrete(2)`: `0` hold, `1` recompute. A step solves regardless of the action ("forced",
    `info["forced"]`) at the first step of an episode, when the plan is exhausted (`m = N`) and after a
    failed solve. A failed solve keeps holding what is left of the previous plan, else applies the terminal
    controller `h(x)` (clipped into U), flags `info["solve_failed"]` and never raises.

    ## Observation Space
    `Box(-inf, inf, (2 nx + 6,), float64)`, in this order (`env.unwrapped.obs_slices` names them):
    - `x` (nx): the measured state; `xhat` (nx): the nominal prediction of the held plan for this step
      (the plant's own nominal map applied to the plan from the state it was computed at, so in the nominal
      case `xhat = x` exactly);
    - `e`: the prediction error `||x - xhat||` ((11)/(22));
    - `plan_age`: `m / N`, the share of the plan already applied;
    - `distance`: `||x - x_goal||`;
    - `ratio_24a`: `L_Zj e_j / (alpha sum_{i=0..j} ||x_{k+j-i} - x_g||^omega)`: (24a) holds iff it is
      `<= sigma`;
    - `ratio_24b`: `(L_Zj e_j - L_Z(j-1) e_(j-1)) / (alpha ||x_k - x_g||^omega)`: (24b) holds iff it is
      `<= sigma` (0 at `j = 0`, where (24b) does not apply);
    - `ratio_19`: the largest of `[(L_F s + L_E) e(t) + L_F mu(s) + L_E gamma(s)] / L_Q(t)` over the plant
      sub-steps since the solve (continuous time; in discrete time, over the control steps): (19) held
      throughout iff it is `<= sigma`.
    Here the last solve was at step `k - 1`, now is step `k + j` (`j = m - 1`), states are measured
    relative to the goal, and `L_Zj`, `alpha`, `omega`, `L_F`, `L_E`, `gamma`, `mu`, `L_Q` are those of
    PAPER_NOTES with the constants estimated by `etmpc_gym.mpc.constants` (`env.unwrapped.mpc.constants`).
    The ratios are free of `sigma`, so each agent applies its own. `0/0` counts as 0, `x/0` as `inf`.

    ## Rewards
    `-L(x_k, u_k) dt - solve_penalty * solved`: the torque environment's reward (minus the stage cost)
    minus a price per solve (default `DEFAULT_SOLVE_PENALTY = 0.01`). Both terms are in `info`
    (`reward_cost`, `reward_solve`).

    ## Starting State, Episode End
    Those of the torque environment (the registered ids use its 200-step time limit).

    ## Info
    The torque environment's keys, plus `solved`, `forced`, `solve_failed`, `solve_time` (wall seconds of
    this step's solve, 0 on a hold), `applied_input`, `solver_status`, `n_solves`, `plan_age` (`m`),
    `prediction_error`, the discrete rule's terms `L_Zj_e_j`, `S_j_over_sigma` (`alpha sum ||x||^omega`,
    so that `S_j = sigma S_j_over_sigma`), `rule_24b_lhs` (`L_Zj e_j - L_Z(j-1) e_(j-1)`),
    `rule_24b_rhs_over_sigma` (`alpha ||x_k||^omega`), and the continuous rule's sides `rule_19_lhs` and
    `rule_19_L_Q` (at the end of the step).

    ## Arguments
    `robot` (or `env=` an existing `ManipulatorEnv`), `mpc_settings` (an `MPCSettings`; the environment's
    `dt`, time model and disturbance bound fill in), `solve_penalty`, and every argument of
    `ManipulatorEnv` (`dt`, `time_model`, `disturbance`, `disturbance_bound`, ...). `report_timing=False`
    reports `solve_time = 0` so that `info` is bitwise reproducible (wall-clock times never are).

    ## Version History
    - v0: initial release.
    """

    metadata = ManipulatorEnv.metadata

    def __init__(
        self,
        robot: str | None = None,
        *,
        env: ManipulatorEnv | None = None,
        mpc_settings: MPCSettings | None = None,
        solve_penalty: float = DEFAULT_SOLVE_PENALTY,
        report_timing: bool = True,
        **env_kwargs: Any,
    ) -> None:
        if env is None:
            if robot is None:
                raise ValueError("pass robot= (a name or URDF path) or env= (a ManipulatorEnv)")
            env = ManipulatorEnv(robot, **env_kwargs)
        elif env_kwargs:
            raise ValueError(
                f"pass either env= or the torque environment's arguments, not both: {env_kwargs}"
            )
        env = env.unwrapped
        if not isinstance(env, ManipulatorEnv):
            raise TypeError(f"env must be a ManipulatorEnv (or wrap one), got {type(env).__name__}")
        if not (math.isfinite(solve_penalty) and solve_penalty >= 0):
            raise ValueError(f"solve_penalty must be finite and >= 0, got {solve_penalty!r}")
        self.torque_env = env
        self.solve_penalty = float(solve_penalty)
        self.report_timing = bool(report_timing)
        self.mpc = RobustNMPC.for_env(env, mpc_settings)
        self.render_mode = env.render_mode
        self.metadata = env.metadata
        self.horizon = self.mpc.settings.horizon
        self.continuous = env.time_model == "continuous"
        env.record_substeps = self.continuous

        nx = env.robot.nx
        self.nx = nx
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(-np.inf, np.inf, (2 * nx + 6,), np.float64)
        self.obs_slices = {
            "x": slice(0, nx),
            "xhat": slice(nx, 2 * nx),
            "e": 2 * nx,
            "plan_age": 2 * nx + 1,
            "distance": 2 * nx + 2,
            "ratio_24a": 2 * nx + 3,
            "ratio_24b": 2 * nx + 4,
            "ratio_19": 2 * nx + 5,
        }
        c = self.mpc.constants
        self._L_Z = np.array([c.L_Z(j, self.horizon) for j in range(self.horizon)])
        self._x_goal = env.cost.x_goal
        self._plan: Plan | None = None
        self._reset_episode_state(env.state)

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the torque environment and forget the plan (the first step always solves)."""
        super().reset(seed=seed)
        x, info = self.torque_env.reset(seed=seed, options=options)
        self.mpc.reset()
        self._reset_episode_state(x)
        info.update(n_solves=0, plan_age=0, prediction_error=0.0)
        return self._observation(), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Hold or recompute, apply one input of the plan, and evaluate the triggering rules."""
        recompute = self._decode(action)
        x = self._x
        forced = self._must_solve()
        solved, failed, solve_time, status = False, False, 0.0, "held"
        if recompute or forced:
            solved = True
            plan = self.mpc.solve(x, shift=self._age if self._plan is not None else 1)
            solve_time, status = (plan.wall_time if self.report_timing else 0.0), plan.status
            self.n_solves += 1
            if plan.success:
                self._adopt(plan, x)
            else:
                failed = True
        u = self._input(x)
        self._last_failed = failed
        x_next, cost_reward, terminated, truncated, info = self.torque_env.step(u)
        self._advance(x_next, info.get("substep_states"))
        reward_solve = -self.solve_penalty * solved
        info.update(
            solved=solved,
            forced=bool(forced),
            solve_failed=failed,
            solve_time=solve_time,
            solver_status=status,
            n_solves=self.n_solves,
            plan_age=self._age,
            prediction_error=self._e,
            reward_cost=cost_reward,
            reward_solve=reward_solve,
            applied_input=u,
            **self._rule_info,
        )
        return self._observation(), cost_reward + reward_solve, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """Render the torque environment."""
        return self.torque_env.render()

    def close(self) -> None:
        """Close the torque environment."""
        self.torque_env.close()

    # -- internals --------------------------------------------------------------------------------------
    def _decode(self, action: Any) -> bool:
        value = np.asarray(action)
        if value.size != 1 or not np.isfinite(value).all() or float(value.ravel()[0]) not in (0.0, 1.0):
            raise ValueError(f"action must be 0 (hold) or 1 (recompute), got {action!r}")
        return bool(value.ravel()[0] == RECOMPUTE)

    def _reset_episode_state(self, x: np.ndarray) -> None:
        self._x = np.array(x, dtype=float)
        self._plan = None
        self._xhat = [self._x.copy()]
        self._last_19 = (0.0, 0.0)
        self._age = 0
        self._e = 0.0
        self._e_prev = 0.0
        self._sum_since_solve = 0.0
        self._first_term = 0.0
        self._ratio_a = self._ratio_b = self._ratio_19 = 0.0
        self._rule_info = self._empty_rule_info()
        self._last_failed = False
        self._lq = 0.0
        self._t_since_solve = 0.0
        self.n_solves = 0

    @staticmethod
    def _empty_rule_info() -> dict[str, float]:
        return {
            "L_Zj_e_j": 0.0,
            "S_j_over_sigma": 0.0,
            "rule_24b_lhs": 0.0,
            "rule_24b_rhs_over_sigma": 0.0,
            "rule_19_lhs": 0.0,
            "rule_19_L_Q": 0.0,
        }

    def _must_solve(self) -> bool:
        return self._plan is None or self._age >= self.horizon or self._last_failed

    def _adopt(self, plan: Plan, x: np.ndarray) -> None:
        """Store a new plan and its nominal prediction with the plant's own map."""
        self._plan = plan
        plant = self.torque_env.plant
        self._xhat = [x.copy()]
        for u in plan.u:
            self._xhat.append(plant.nominal_step(self._xhat[-1], u))
        self._age = 0
        self._e = self._e_prev = 0.0
        self._sum_since_solve = 0.0
        self._first_term = 0.0
        self._ratio_19 = 0.0
        self._lq = 0.0
        self._t_since_solve = 0.0
        self._last_19 = (0.0, 0.0)

    def _input(self, x: np.ndarray) -> np.ndarray:
        if self._plan is not None and self._age < self.horizon:
            return self._plan.u[self._age]
        robot = self.torque_env.robot
        return np.clip(self.mpc.terminal.h(x), robot.u_min, robot.u_max)

    def _advance(self, x_next: np.ndarray, substates: np.ndarray | None) -> None:
        """Update the plan age, the prediction error and the triggering rules after a step."""
        holding_plan = self._plan is not None and self._age < self.horizon
        if holding_plan and self.continuous and substates is not None:
            self._monitor_continuous(substates)
        self._x = np.array(x_next, dtype=float)
        if not holding_plan:  # the terminal controller acted: no prediction to compare with
            self._e, self._ratio_a, self._ratio_b = 0.0, 0.0, 0.0
            self._rule_info = self._empty_rule_info()
            return
        self._age += 1
        m = self._age
        e = float(np.linalg.norm(self._x - self._xhat[m]))
        self._e_prev, self._e = (self._e if m > 1 else 0.0), e
        c = self.mpc.constants
        term = float(np.linalg.norm(self._x - self._x_goal)) ** c.omega
        if m == 1:
            self._first_term = term
        self._sum_since_solve += term
        j = m - 1
        lhs_a = self._L_Z[j] * e
        sum_a = c.alpha_cost * self._sum_since_solve
        # (24b) compares with the same expression one step earlier; it does not apply at j = 0.
        lhs_b = lhs_a - self._L_Z[j - 1] * self._e_prev if j >= 1 else 0.0
        rhs_b = c.alpha_cost * self._first_term
        self._ratio_a = _ratio(lhs_a, sum_a)
        self._ratio_b = _ratio(lhs_b, rhs_b) if j >= 1 else 0.0
        if self.continuous:
            lhs_19, lq = self._last_19
        else:  # (19) sampled at the control steps
            lhs_19, lq = self._rule_19(self._x, self._xhat[m], m * self.torque_env.dt)
            self._ratio_19 = max(self._ratio_19, _ratio(lhs_19, lq))
        self._rule_info = {
            "L_Zj_e_j": lhs_a,
            "S_j_over_sigma": sum_a,
            "rule_24b_lhs": lhs_b,
            "rule_24b_rhs_over_sigma": rhs_b,
            "rule_19_lhs": lhs_19,
            "rule_19_L_Q": lq,
        }

    def _rule_19(self, x: np.ndarray, xhat: np.ndarray, elapsed: float) -> tuple[float, float]:
        """Left side of (19) and `L_Q(t)`, `elapsed` seconds after the solve (accumulates `L_Q`)."""
        c, s = self.mpc.constants, self.mpc.settings
        gamma_sup = s.disturbance_bound
        remaining = max(s.prediction_time - elapsed, 0.0)  # s = t_i + T_p - t
        e = float(np.linalg.norm(x - xhat))
        lhs = (
            (c.L_F * remaining + c.L_E) * e
            + c.L_F * c.mu(remaining, gamma_sup)
            + c.L_E * c.gamma(remaining, gamma_sup)
        )
        # L_Q(t) = lambda_min(Q) * integral of ||xhat - x_g||^2, by the rectangle rule on the sub-steps.
        error = xhat - self._x_goal
        self._lq += c.lambda_min_Q * float(error @ error) * (elapsed - self._t_since_solve)
        self._t_since_solve = elapsed
        return float(lhs), self._lq

    def _monitor_continuous(self, substates: np.ndarray) -> None:
        """Evaluate (19) at every plant sub-step of this control step (sampled continuous monitoring).

        The nominal flow is integrated with the plant's own sub-steps, so without disturbance `e(t) = 0`.
        """
        plant = self.torque_env.plant
        u = self._plan.u[self._age]
        h = plant.dt / plant.substeps
        xhat = self._xhat[self._age]
        start = self._age * plant.dt
        for i, x in enumerate(substates):
            xhat = plant.rk4(xhat, u, h)
            self._last_19 = self._rule_19(x, xhat, start + (i + 1) * h)
            self._ratio_19 = max(self._ratio_19, _ratio(*self._last_19))

    def _observation(self) -> np.ndarray:
        x = self._x
        xhat = self._xhat[self._age] if self._plan is not None and self._age <= self.horizon else x
        return np.concatenate(
            [
                x,
                xhat,
                [
                    self._e,
                    self._age / self.horizon,
                    float(np.linalg.norm(x - self._x_goal)),
                    self._ratio_a,
                    self._ratio_b,
                    self._ratio_19,
                ],
            ]
        )


def _ratio(numerator: float, denominator: float) -> float:
    """`numerator / denominator` with `0/0 = 0` and `x/0 = +-inf`."""
    if denominator > 0:
        return numerator / denominator
    if numerator == 0 or not math.isfinite(numerator):
        return 0.0 if numerator == 0 else math.copysign(math.inf, numerator)
    return math.copysign(math.inf, numerator)


def make_trigger_env(
    env: ManipulatorEnv | gym.Env,
    mpc_settings: MPCSettings | None = None,
    solve_penalty: float = DEFAULT_SOLVE_PENALTY,
) -> TriggerEnv:
    """Turn a torque environment (and NMPC settings) into a recompute-or-hold environment.

    Args:
        env: A `ManipulatorEnv` or a wrapper of one (e.g. from `gym.make("etmpc_gym/UR5-v0", ...)`);
            its unwrapped environment is used, so add a time limit on the result if you need one
            (`gymnasium.wrappers.TimeLimit`).
        mpc_settings: NMPC settings.
        solve_penalty: Reward price of a solve.

    Returns:
        The trigger environment.
    """
    return TriggerEnv(env=env.unwrapped, mpc_settings=mpc_settings, solve_penalty=solve_penalty)
