"""Recompute-or-hold environments: a torque environment with an embedded robust NMPC."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from etmpc_gym._validation import choice, real_number, switch
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.errors import GuaranteeWarning, warn
from etmpc_gym.mpc.nmpc import Plan, RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings, settings_or_default
from etmpc_gym.trigger.arguments import hold_limit, refuse_moving_goal, torque_env_of
from etmpc_gym.trigger.bounds import RULE_CONSTANTS, GlobalBounds, PlanAnalyzer
from etmpc_gym.trigger.cost_check import CandidateCheck
from etmpc_gym.trigger.following import PlanFollowing
from etmpc_gym.trigger.hold import HOLD_MODES, HoldPolicy, phi_invariance_bound
from etmpc_gym.trigger.interface import HOLD, RECOMPUTE, observation, observation_layout
from etmpc_gym.trigger.phases import StepPhases
from etmpc_gym.trigger.rules import RuleMonitor

__all__ = ["DEFAULT_SETTINGS", "DEFAULT_SOLVE_PENALTY", "HOLD", "RECOMPUTE", "TriggerEnv", "trigger_settings"]

#: The NMPC settings of a trigger environment given none: the tube where it designs (`tightening="auto"`).
DEFAULT_SETTINGS = MPCSettings(tightening="auto")


def trigger_settings(mpc_settings: MPCSettings | Mapping[str, Any] | None) -> MPCSettings:
    """A trigger environment's NMPC settings: `mpc_settings` (or a mapping of its fields), else the default.

    `DEFAULT_SETTINGS` for `None`. Every trigger environment (and its goal-conditioned twin) takes its
    settings here, so that they cannot drift apart.
    """
    return DEFAULT_SETTINGS if mpc_settings is None else settings_or_default(mpc_settings)


DEFAULT_SOLVE_PENALTY = 0.01


class TriggerEnv(PlanFollowing, StepPhases, gym.Env[np.ndarray, np.int64]):
    """At every step the policy decides: recompute the NMPC from the measured state, or hold the plan.

    ## Description
    Wraps a torque environment (`ManipulatorEnv`) and the robust NMPC of `etmpc_gym.mpc` built from the
    same model. A *solve* computes the plan `u*(k | k), ..., u*(k+N-1 | k)` from the measured `x_k`; a
    *hold* keeps using the stored plan: by default its next input `u*(k+m | k)` after `m` held steps, open
    loop, as in the paper's (6) (`hold="open_loop"`); with `hold="feedback"`,
    `u*(k+m | k) + K_m (x - xhat_m)` clipped into U, with `K_m` the time-varying LQR gains of the plan's
    linearisation (`etmpc_gym.trigger.hold`). With `MPCSettings(tightening="feedback")` every held input is
    `u*(k+m | k) + K_m (x - xhat_m)` with the gains of the tube's ancillary feedback
    (`RobustNMPC.ancillary_gains`), whatever `hold` says (a solve's first input is the plan's: `x =
    xhat_0`). With `dual_mode=True`, a hold inside the terminal region
    `Phi = {V(x) <= alpha}` applies the local controller `h(x)` instead (and drops the plan), and the
    end of the plan inside `Phi` does not force a solve. The triggering rules are evaluated by the
    environment after every step and exposed in the observation, so that the agents of `agents`
    (periodic, event-triggered (24a)/(24b), (19) and the cost check, threshold, learned) all decide from
    the same data. The theory, the constants and the corrected (19) are in `docs/theory.md`.

    ## Action Space
    `Discrete(2)`: `0` hold, `1` recompute. A step solves regardless of the action ("forced",
    `info["forced"]`) at the first step of an episode and when the plan has been held `max_hold` steps
    (`info["max_hold"]`: `N`, the plan's end; with the feedback tube the longest hold its robust bound
    covers at the disturbance bound, `RobustNMPC.max_hold`; in dual mode both only outside `Phi`, where `h`
    needs no plan), when the state left `Phi` after a local-control hold,
    and after a failed solve. With the feedback tube in force a failed solve is first rescued by the robust
    candidate of the proofs from the measured state (the stored plan from its age on with the tube's
    feedback, then the local controller; `StepPhases.certified_candidate`) when it is feasible for the OCP
    without clipping: the OCP is solved again warm-started at it, and if that fails too the candidate is
    adopted as the plan (`info["solve_fallback"]`: `"warm_retry"` or `"candidate"`, `hold_source="solve"`).
    Otherwise a failed solve keeps holding what is left of the previous plan. With nothing
    left it solves the recovery problem (`RobustNMPC.solve(relaxed=True)`: `X` and `U` untightened, no
    terminal constraint, no robust guarantee) and follows that plan (`info["recovered"]`,
    `hold_source="recovery"`; its solve time counts in `solve_time`); if that fails too it applies `h(x)`
    where it does not saturate (always inside `Phi`) and otherwise the brake `clip(g(q) - M(q) v / (2 dt))`
    (`etmpc_gym.mpc.brake`: it holds the arm where it is and halves its speed per step). It flags
    `info["solve_failed"]`, forces a solve of the OCP at the next step, and never raises.

    ## Observation Space
    `Box(-inf, inf, (2 nx + 12,), float64)`, in this order (`env.unwrapped.obs_slices` names them):
    - `x` (nx): the measured state; `xhat` (nx): the nominal prediction of the plan for this step (the
      plant's own nominal map applied to the plan from the state it was computed at, in one compiled
      rollout, so in the nominal case `xhat = x` to round-off, `e` below 1e-12; after a local-control hold,
      the one-step prediction `F(x_prev, h(x_prev))`);
    - `e`: the prediction error `||x - xhat||` ((11)/(22));
    - `plan_age`: `m / N`, the share of the plan already applied;
    - `distance`: `||x - x_goal||`;
    - `ratio_24a`: `L_Zj e_j / (alpha sum_{i=0..j} ||x_{k+j-i} - x_g||^omega)`: (24a) holds iff it is
      `<= sigma`;
    - `ratio_24b`: `(L_Zj e_j - L_Z(j-1) e_(j-1)) / (alpha ||x_k - x_g||^omega)`: (24b) holds iff it is
      `<= sigma` (0 at `j = 0`, where (24b) does not apply);
    - `ratio_19`: the largest ratio of the corrected (19), `lhs(t) / L_Q(t)`, over the plant sub-steps
      since the solve (continuous time; in discrete time over the control steps): it held throughout iff
      it is `<= sigma`; `ratio_19_printed`: the same with (19) as printed (for the record: it fails right
      after every solve);
    - `in_terminal_set`: 1 if `V(x) <= alpha` (`x` in `Phi`), else 0;
    - `candidate_feasible`, `cost_candidate`, `cost_plan`, `cost_since_solve` (with `cost_check=True`,
      else 0): whether the candidate of the hold law from `x` (the rest of the plan, then `h`) is feasible
      for the OCP, its nominal cost `Jbar`, the reference cost `J*` (the last plan's optimal cost; in
      dual mode, after the local controller took over inside `Phi`, the cost of its candidate at that
      step), and the sum of the stage costs `L(x_i, u_i)` applied since then: the certified cost check
      holds iff the candidate is feasible and `Jbar <= max(J* - sigma cost_since_solve, level)`.
    Here the last solve was at step `k - 1`, now is step `k + j` (`j = m - 1`), states are measured
    relative to the goal, and `L_Zj` comes from the constants selected by `rule_constants`: `"plan"`
    (default) bounds the change of the plan's tail cost along the plan itself (`etmpc_gym.trigger.bounds`;
    with `hold="feedback"`, under the feedback law, along the closed-loop Jacobians `A + B K`),
    `"box"` and `"terminal"` are the paper's products of Lipschitz constants estimated over X x U or over
    the terminal region. The ratios are free of `sigma`, so each agent applies its own. `0/0` counts as 0;
    `x/0`, an overflow and an undefined ratio read `RATIO_CAP = 1e12` (`etmpc_gym.trigger.rules`: the
    observation stays finite, and the rule is violated for every `sigma`); the rules' ratios are 0 after a
    local-control hold (they do not apply).

    ## Rewards
    `-L(x_k, u_k) dt - solve_penalty * solved`: the torque environment's reward (minus the stage cost)
    minus a price per solve (default `DEFAULT_SOLVE_PENALTY = 0.01`). Both terms are in `info`
    (`reward_cost`, `reward_solve`).

    ## Starting State, Episode End
    Those of the torque environment (the registered ids use its 200-step time limit).

    ## Info
    The torque environment's keys, plus `solved`, `forced`, `solve_failed` (the OCP solver's verdict),
    `recovered`, `solve_fallback` (what replaced a failed solve's plan, one of
    `etmpc_gym.trigger.phases.SOLVE_FALLBACKS`: `"none"`, `"warm_retry"`, `"candidate"`, `"relaxed"`),
    `solve_time`
    (wall seconds of this step's solves, 0 on a hold), `check_time` (wall seconds of this step's plan
    analysis and cost check), `applied_input`, `hold_source` (`"solve"`, `"recovery"`, `"plan"`,
    `"feedback"`, `"local"` or `"fallback"`), `solver_status` (of the OCP's solve), `n_solves`,
    `plan_age` (`m`), `prediction_error`, `rule_constants`,
    `hold_mode`, `dual_mode_invariant` (whether `Phi` is robustly invariant at the disturbance bound),
    the discrete rule's terms `L_Zj_e_j`, `S_j_over_sigma` (`alpha sum ||x||^omega`, so that
    `S_j = sigma S_j_over_sigma`), `rule_24b_lhs`, `rule_24b_rhs_over_sigma` (`alpha ||x_k||^omega`), and the
    continuous rule's sides `rule_19_lhs` and `rule_19_L_Q` (at the end of the step).

    ## Arguments
    `robot` (or `env=` an existing `ManipulatorEnv`), `mpc_settings` (an `MPCSettings`, or a mapping of its
    fields as configuration files give them; default `MPCSettings(tightening="auto")`: the feedback tube where
    it designs and covers the disturbance bound, else the paper's Lipschitz tightening; the environment's
    `dt`, time model, disturbance bound and target and its stage cost's `Q` and `R` fill in: settings with
    other weights are refused, give them to the environment), `solve_penalty`, `rule_constants` (one of
    `RULE_CONSTANTS`, default `"plan"`), `curvature_factor` (the safety factor on the plan bound's
    second-order term, >= 1, default 2), `hold` (one of `HOLD_MODES`), `dual_mode` (bool), `cost_check`
    (compute the candidate check at every step), `observe_rules` (default `True`; with `False` the rules'
    ratios and `info` terms read 0 and neither the plan analysis, unless the feedback hold needs its gains,
    nor the per-step rule updates run: for agents that never read them, such as periodic, threshold and
    cost-check agents), `max_hold` (an integer in `[1, N]`; default the design's, see Action Space), and every
    argument of `ManipulatorEnv` (`dt`, `time_model`, `disturbance`, `disturbance_bound`, ...).
    `report_timing=False` reports `solve_time = check_time = 0` so that `info` is bitwise reproducible
    (wall-clock times never are).

    ## Stepping in phases, episodes as values
    For callers that step the plant themselves (a vectorised or a self-triggered environment), `step` is
    public in phases (`etmpc_gym.trigger.phases`): `begin_step(action)`, `solve_now(decision)` where
    `decision.solved` (or with a `plan=` solved elsewhere), `choose_input(decision)`, the plant step, then
    `finish_step(decision, x_next, stage_cost, substates)`, `observe()` and `step_info(decision, reward)`.
    `start_episode(x)` starts the bookkeeping from a state, `export_episode()` / `load_episode(state)` move
    the episode as an `EpisodeState` (`etmpc_gym.trigger.episode`), `lane()` builds another environment
    over the same NMPC with an episode of its own, and `plan`, `plan_age`, `plan_prediction`,
    `measured_state`, `prediction_error`, `rule_bounds` and `must_solve` read the episode. `docs/vector.md`
    shows them at work.

    ## Version History
    - v0: initial release; plan-local rule constants (the default), the corrected (19), hold laws, dual
      mode and the cost check were added before the first tagged release.
    """

    metadata = ManipulatorEnv.metadata
    #: Whether this environment's NMPC follows a goal that the torque environment moves (the reach twin).
    follows_goal: ClassVar[bool] = False

    def __init__(
        self,
        robot: str | None = None,
        *,
        env: ManipulatorEnv | None = None,
        mpc_settings: MPCSettings | Mapping[str, Any] | None = None,
        solve_penalty: float = DEFAULT_SOLVE_PENALTY,
        report_timing: bool = True,
        rule_constants: str = "plan",
        curvature_factor: float = 2.0,
        hold: str = "open_loop",
        dual_mode: bool = False,
        cost_check: bool = False,
        observe_rules: bool = True,
        max_hold: int | None = None,
        **env_kwargs: Any,
    ) -> None:
        env = torque_env_of(robot, env, env_kwargs)
        # Before the NMPC is built: bad input fails fast, with the argument's name.
        solve_penalty = real_number(solve_penalty, "solve_penalty", 0.0)
        rule_constants = choice(rule_constants, RULE_CONSTANTS, "rule_constants")
        hold = choice(hold, HOLD_MODES, "hold")
        curvature_factor = real_number(curvature_factor, "curvature_factor", 1.0)
        report_timing = switch(report_timing, "report_timing")  # `bool("no")` would be True
        dual_mode = switch(dual_mode, "dual_mode")
        cost_check = switch(cost_check, "cost_check")
        observe_rules = switch(observe_rules, "observe_rules")
        refuse_moving_goal(env, self.follows_goal)
        self.torque_env = env
        self.solve_penalty = float(solve_penalty)
        self.report_timing = bool(report_timing)
        self.rule_constants = rule_constants
        self.hold_mode = hold
        self.dual_mode = bool(dual_mode)
        self.cost_check = bool(cost_check)
        self.observe_rules = bool(observe_rules)
        self.mpc = RobustNMPC.for_env(env, trigger_settings(mpc_settings))
        self.render_mode = env.render_mode
        if env.render_mode is not None:  # frames and the live view draw the plan being followed
            from etmpc_gym.viewer.scene import follow_plan

            follow_plan(self)
        self.metadata = env.metadata
        self.horizon = self.mpc.settings.horizon
        self.continuous = env.time_model == "continuous"
        env.record_substeps = self.continuous

        nx, nu = env.robot.nx, env.robot.nu
        self.nx = nx
        self.action_space = spaces.Discrete(2)
        self.observation_space, self.obs_slices = observation_layout(nx)

        s, terminal = self.mpc.settings, self.mpc.terminal
        if rule_constants == "plan":
            self._global_bounds = None
        else:
            constants = self.mpc.constants_for(rule_constants)
            self._global_bounds = GlobalBounds(constants, self.horizon, s.dt, rule_constants)
        self.analyzer = None
        if (rule_constants == "plan" and self.observe_rules) or hold == "feedback":
            self.analyzer = PlanAnalyzer(
                self.mpc.f,
                s.dt,
                self.horizon,
                self.mpc.cost.Q,
                self.mpc.cost.R,
                terminal.P,
                self.mpc.cost.x_goal,
                curvature_factor=curvature_factor,
                compile=s.compile,
                u_goal=self.mpc.cost.u_goal,
                parametric=s.parametric,  # a parametric NMPC's goal moves: the analysis takes it as input
                flags=s.compiler_flags(),  # once per solve: compiled like the NMPC's linearisation
            )
        self.candidate = CandidateCheck(self.mpc, compile=s.compile) if cost_check else None
        # The plan's rollout (`_adopt`) is compiled, or loaded from the cache, now: not inside the first
        # solve step, whose `check_time` would count it.
        self.mpc.nominal_rollout(env.state, np.zeros((self.horizon, nu)), substeps=env.plant.substeps)
        self.invariance_bound = phi_invariance_bound(self.mpc, env.disturbance_target, self.continuous)
        self.dual_mode_invariant = env.disturbance_bound <= self.invariance_bound
        if self.dual_mode and not self.dual_mode_invariant:
            warn(
                f"dual mode: the disturbance bound {env.disturbance_bound:g} exceeds "
                f"{self.invariance_bound:.3g}, "
                "the bound under which the terminal region Phi is robustly invariant under h(x): the state "
                "may leave Phi while the local controller acts (it then solves again)",
                GuaranteeWarning,
            )
        #: What a hold applies, and without a plan the fallback (`etmpc_gym.trigger.hold`).
        self.holding = HoldPolicy(self.mpc, env.robot, env.dt, hold)
        #: The longest hold of a plan before a solve is forced (`info["max_hold"]`).
        self.max_hold = hold_limit(self.mpc, max_hold, env.disturbance_bound)
        self._zero_gains = np.zeros((self.horizon, nu, nx))
        self._plan: Plan | None = None
        #: The rules' bookkeeping; its `x_goal` is the state the rules and `distance` measure against.
        self.rules = RuleMonitor(
            self.mpc.constants,
            s.disturbance_bound,
            s.prediction_time,
            env.cost.x_goal,
            env.dt,
            self.continuous,
        )
        self._reset_episode_state(env.state)

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the torque environment and forget the plan (the next step solves, unless `h` acts)."""
        super().reset(seed=seed)
        x, info = self.torque_env.reset(seed=seed, options=options)
        self.mpc.reset()
        obs = self.start_episode(x)
        info.update(n_solves=0, plan_age=0, prediction_error=0.0)
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Hold or recompute, apply one input, and evaluate the triggering rules for the next decision."""
        decision = self.begin_step(action)
        if decision.solved:
            self.solve_now(decision)
        u = self.choose_input(decision)
        torque = self.torque_env
        x_next, cost_reward, terminated, truncated, info = torque.step(u)
        self.finish_step(decision, x_next, torque.stage_cost, info.get("substep_states"))
        info.update(self.step_info(decision, cost_reward))
        return self.observe(), cost_reward + info["reward_solve"], terminated, truncated, info

    def start_episode(self, x: np.ndarray) -> np.ndarray:
        """Start a new episode of this environment's bookkeeping from the state `x`: its first observation.

        The plan, its prediction and the rules are forgotten (the next step solves, unless `h` acts);
        neither the torque environment nor the NMPC's warm start is touched (`reset` resets both): for a
        caller that owns the plant, such as a vectorised environment's `lane()`.
        """
        self._reset_episode_state(x)
        self._update_check()
        return self._observation()

    def lane(self) -> TriggerEnv:
        """Another environment of the same built parts with an episode of its own (for a vectorised env).

        It shares this environment's NMPC and compiled functions, the plan analysis, the hold law, the
        cost check and the torque environment, and has its own episode (`export_episode`) and rules'
        monitor, started from the torque environment's current state. It is never `step`ped or `reset`:
        its caller steps the plants and runs the phases (`begin_step` ... `finish_step`, `start_episode`),
        and keeps one NMPC warm start per lane (`RobustNMPC.warm_start()` / `set_warm_start`), since the
        lanes share one solver. A goal-conditioned environment's lanes would share its goal: refused.

        Raises:
            TypeError: On an environment whose NMPC follows a moving goal (`follows_goal`).
        """
        if self.follows_goal:
            raise TypeError(
                f"a {type(self).__name__}'s lanes would share its task's goal: build one environment per "
                "lane (or one per goal) instead"
            )
        twin = object.__new__(type(self))  # a TriggerEnv refuses to be copied (it holds solvers)
        twin.__dict__.update(self.__dict__)
        twin.rules = copy.copy(self.rules)  # its per-episode sums are reassigned by `restart`
        twin._reset_episode_state(self.torque_env.state)
        return twin

    def render(self) -> np.ndarray | None:
        """Render the torque environment."""
        return self.torque_env.render()

    def close(self) -> None:
        """Close the torque environment."""
        self.torque_env.close()

    # -- internals --------------------------------------------------------------------------------------
    def __reduce_ex__(self, protocol: Any) -> Any:
        """Refuse to pickle, with the reason and what to do instead (not `cannot pickle 'SwigPyObject'`)."""
        raise TypeError(
            "a TriggerEnv cannot be pickled: it holds compiled CasADi solvers; build one in each process "
            "instead (e.g. pass a factory such as `lambda: gym.make(env_id, **kwargs)` to a vectorised env)"
        )

    def _observation(self) -> np.ndarray:
        x, rules = self._x_values, self.rules
        if self._plan is not None and self._age <= self.horizon:
            xhat = self._xhat_values[self._age]
        elif self._xhat_local_values is not None:
            xhat = self._xhat_local_values
        else:
            xhat = x
        checked = self.candidate is not None
        feasible, cost_candidate = self._check
        return observation(
            x,
            xhat,
            self._e,
            self._age / self.horizon,
            math.dist(x, rules.goal_values),
            rules.ratio_a,
            rules.ratio_b,
            rules.ratio_19,
            rules.ratio_19_printed,
            float(self._in_phi),
            feasible,
            cost_candidate,
            self._reference_cost if checked else 0.0,
            self._cost_since_solve if checked else 0.0,
        )
