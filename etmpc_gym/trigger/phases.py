"""A trigger environment's step in public phases, for callers that step the plant themselves.

`TriggerEnv.step(action)` is, in this order (`TriggerEnv`'s class docstring is the spec of each part):

1. `decision = env.begin_step(action)`: decode the action and decide whether the step solves (asked, or
   forced: the first step, the end of the hold, a failed solve, ...);
2. `env.solve_now(decision)` if `decision.solved`: solve from the measured state, adopt a successful
   plan; after a failed solve with the feedback tube, the certified candidate (a retry warm-started at
   it, else the candidate itself, `SOLVE_FALLBACKS`), and when nothing is left to hold the recovery;
3. `u = env.choose_input(decision)`: the input of the step (the fresh plan's, the held plan's, the hold
   law's, the local controller's or the fallback's);
4. the plant steps with `u` (the torque environment: `x_next`, the stage cost `L(x, u)`, the sub-step
   states in continuous time);
5. `env.finish_step(decision, x_next, stage_cost, substates)`: advance the plan's age, the prediction
   error, the rules and the cost check; `env.observe()` is then the next decision's observation, and
   `env.step_info(decision)` the step's trigger `info` entries.

A vectorised environment runs the phases per environment around one batched plant step (and may solve
the environments of phase 2 together: `solve_now(decision, plan=...)` adopts a plan solved elsewhere);
a self-triggered environment calls `solve_now()` between held steps.
"""

from __future__ import annotations

import time
import weakref
from typing import Any

import numpy as np

from etmpc_gym.mpc.nmpc import Plan
from etmpc_gym.trigger.cost_check import CandidateCheck, candidate_references
from etmpc_gym.trigger.episode import StepDecision
from etmpc_gym.trigger.interface import decode_action

__all__ = ["CANDIDATE_STATUS", "SOLVE_FALLBACKS", "StepPhases"]

#: What replaced a failed solve's plan (`info["solve_fallback"]`): `"none"` (nothing: the solve
#: succeeded, or it failed and the rest of the old plan, `h` or the brake acts), `"warm_retry"` (the OCP
#: solved again from the certified candidate: that optimal plan), `"candidate"` (the certified candidate
#: itself, feasible for the OCP but not optimal), `"relaxed"` (the recovery problem's plan, no guarantee:
#: `info["recovered"]`).
SOLVE_FALLBACKS = ("none", "warm_retry", "candidate", "relaxed")
#: `Plan.status` of an adopted certified candidate (the step's `solver_status` stays the solver's).
CANDIDATE_STATUS = "certified_candidate"
#: The candidate checks of the NMPCs whose trigger environments have no cost check of their own (built at
#: the first failed solve, shared by an environment's lanes).
_CHECKS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class StepPhases:
    """The step of `TriggerEnv` in phases (a mixin over `PlanFollowing`'s state; see the module docstring).

    It expects `PlanFollowing`'s methods (`_must_solve`, `_adopt`, `_input`, `_advance`, `_update_check`,
    `_local_reference`) and state (`_xhat`, `_gains`, `_zero_gains`), and `TriggerEnv`'s `_observation`.
    """

    mpc: Any
    horizon: int
    n_solves: int
    candidate: Any
    rules: Any
    max_hold: int
    rule_constants: str
    hold_mode: str
    dual_mode_invariant: bool
    report_timing: bool
    solve_penalty: float
    _x: np.ndarray
    _xhat: np.ndarray
    _gains: np.ndarray
    _zero_gains: np.ndarray
    _plan: Plan | None
    _age: int
    _e: float
    _last_failed: bool
    _cost_since_solve: float

    def begin_step(self, action: Any) -> StepDecision:
        """Phase 1: decode `action` (0 hold, 1 recompute) and decide whether this step solves.

        Raises:
            ValueError: An action that is not 0 or 1 (`decode_action`).
        """
        recompute = decode_action(action)
        forced = self._must_solve()
        return StepDecision(self._x, recompute, forced, recompute or forced)

    @property
    def must_solve(self) -> bool:
        """Whether the next step solves whatever its action (`info["forced"]`)."""
        return self._must_solve()

    def solve_shift(self) -> int:
        """The warm start's shift of a solve now: the steps since the last solve (1 without a plan)."""
        return self._age if self._plan is not None else 1

    def solve_now(
        self,
        decision: StepDecision | None = None,
        *,
        plan: Plan | None = None,
        force_after_recovery: bool = True,
    ) -> StepDecision:
        """Phase 2: solve from the measured state (rescue or recover a failed solve); adopt a good plan.

        A failed solve with the feedback tube in force (`tightening_used == "feedback"`) is rescued by
        the robust candidate of the proofs from the measured state `x` (`certified_candidate`: the stored
        plan shifted by its age under the tube's feedback, then the local controller), when it is
        feasible for the OCP itself without clipping: the OCP is solved again warm-started at it
        (`decision.fallback = "warm_retry"` if that converges), else the candidate is adopted as the new
        plan (`"candidate"`; the next solve starts from it). Otherwise, when nothing is left to hold, the
        recovery problem is solved (`"relaxed"`, `decision.recovered`).

        Args:
            decision: The step's decision from `begin_step` (filled in); `None`: a solve between steps
                (a self-triggered measurement), with a decision of its own.
            plan: The OCP's plan from the measured state if the caller solved it already (e.g. several
                environments in one batched call, with `mpc.solve(x, shift=env.solve_shift())` semantics
                and this environment's warm start); `None`: solve here.
            force_after_recovery: Whether a failed solve forces a solve at the next step even when a
                plan replaced it (the trigger environment's rule); `False`: only when nothing was adopted.

        Returns:
            The decision, with `failed`, `recovered`, `fallback`, `status`, `solve_time` and `check_time`
            set (`status` is the failed solve's own, whatever replaced its plan).
        """
        if decision is None:
            decision = StepDecision(self._x, True, False, True)
        x = decision.x
        if plan is None:
            plan = self.mpc.solve(x, shift=self.solve_shift())
        status, failed, recovered, check_time = plan.status, False, False, 0.0
        solve_time, fallback = plan.wall_time, "none"
        self.n_solves += 1
        if not plan.success:
            failed = True
            if self.mpc.tightening_used == "feedback":  # the tube's certified candidate
                start = time.perf_counter()
                rescue = self._rescue(x)
                solve_time += time.perf_counter() - start
                if rescue is not None:
                    plan, fallback = rescue
            if fallback == "none" and (self._plan is None or self._age >= self.horizon):
                plan = self.mpc.solve(x, warm_start=False, relaxed=True)  # nothing left to hold: recover
                solve_time += plan.wall_time
                recovered = plan.success
                fallback = "relaxed" if recovered else "none"
        if plan.success or fallback != "none":
            start = time.perf_counter()
            self._adopt(plan, x)
            check_time = time.perf_counter() - start
        decision.failed, decision.recovered, decision.status = failed, recovered, status
        decision.fallback = fallback
        decision.solve_time, decision.check_time = solve_time, check_time
        self._last_failed = failed and (force_after_recovery or fallback == "none")
        return decision

    def certified_candidate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The robust candidate from `x` as a plan of the OCP, if it is feasible for it; else `None`.

        The candidate of the robust-feasibility proof (and of the cost check, `CandidateCheck`): the
        stored plan from its age `m` on with the tube's feedback, `u*_l + K_l (x - xhat_l)` along the
        nominal simulation from `x`, then the local controller `h` up to `N` steps (`h` throughout
        without a plan, or once it is exhausted). It must meet the OCP's own constraints: the tightened
        state boxes, the tightened input boxes before any clipping, and the terminal set
        (`CandidateCheck.feasible_plan`). The gains are the tube's (`RobustNMPC.ancillary_gains`), also
        where the hold has dropped them (a self-triggered hold).

        Returns:
            `(states (N + 1, nx), inputs (N, nu), cost)`, or `None`.

        Raises:
            ValueError: Without the feedback tube (`tightening_used != "feedback"`).
        """
        mpc, n = self.mpc, self.horizon
        if mpc.tightening_used != "feedback":
            raise ValueError("certified_candidate needs the feedback tube (tightening_used == 'feedback')")
        held = self._plan
        if held is None or self._age >= n:
            parts, m = None, n
        else:
            gains = self._gains
            if gains is self._zero_gains:  # dropped by a hold without measurements: the tube's own
                gains = mpc.ancillary_gains(self._xhat, held.u)
            parts, m = (held.u, self._xhat, gains), self._age
        x_goal, u_goal = self._local_reference()
        nu, nx = mpc.robot.nu, mpc.robot.nx
        references = candidate_references(
            parts, m, u_goal, x_goal, np.broadcast_to(mpc.terminal.K, (n, nu, nx))
        )
        return self._fallback_check().feasible_plan(x, *references)

    def _rescue(self, x: np.ndarray) -> tuple[Plan, str] | None:
        """After a failed solve from `x`: the warm retry at the certified candidate, else the candidate."""
        start = time.perf_counter()
        candidate = self.certified_candidate(x)
        if candidate is None:
            return None
        states, inputs, cost = candidate
        mpc = self.mpc
        mpc.start_from(states, inputs)
        retry = mpc.solve(x, shift=0)
        if retry.success:
            return retry, "warm_retry"
        mpc.start_from(states, inputs)  # the next solve starts from the plan adopted
        wall = time.perf_counter() - start
        plan = Plan(inputs, states, cost, False, CANDIDATE_STATUS, 0, wall, 0.0)
        return plan, "candidate"

    def _fallback_check(self) -> CandidateCheck:
        """The candidate check of the NMPC: the cost check's if any, else one built once per NMPC."""
        if self.candidate is not None:
            return self.candidate
        check = _CHECKS.get(self.mpc)
        if check is None:
            check = _CHECKS[self.mpc] = CandidateCheck(self.mpc, compile=self.mpc.settings.compile)
        return check

    def choose_input(self, decision: StepDecision) -> np.ndarray:
        """Phase 3: the input of the step (`decision.u`, and its source `decision.source`)."""
        fresh = decision.solved and (decision.fallback != "none" or not decision.failed)
        u, source = self._input(decision.x, fresh)
        decision.u, decision.source = u, "recovery" if decision.recovered else source
        return u

    def finish_step(
        self,
        decision: StepDecision,
        x_next: np.ndarray,
        stage_cost: float,
        substates: np.ndarray | None = None,
    ) -> None:
        """Phase 5: after the plant's step to `x_next` (stage cost `L(x, u)`): prediction, rules, check.

        Args:
            decision: The step's decision (with its input, `choose_input`).
            x_next: The measured state after the step (kept, not copied: do not write it afterwards).
            stage_cost: `L(x, u)` of the applied input (summed for the cost check).
            substates: The measured states at the plant's sub-steps (continuous time), else `None`.
        """
        self._cost_since_solve += stage_cost
        self._advance(decision.x, decision.u, x_next, decision.source, substates)
        if self.candidate is not None:
            start = time.perf_counter()
            self._update_check()
            decision.check_time += time.perf_counter() - start

    def observe(self) -> np.ndarray:
        """The observation of the next decision (`TriggerEnv`'s Observation Space)."""
        return self._observation()

    def step_info(self, decision: StepDecision, reward_cost: float) -> dict[str, Any]:
        """The trigger's `info` entries of the finished step `decision` (`TriggerEnv`'s Info), in order.

        `reward_cost` is the torque environment's reward of the step; the solve's price is added here.
        """
        timing = self.report_timing
        lz_e, s_over_sigma, lhs_24b, rhs_24b, lhs_19, l_q = self.rules.terms
        # One literal of plain values (`STEP_INFO_KEYS`' order): cheaper than merging dicts (measured).
        return {
            "solved": decision.solved,
            "forced": decision.forced,
            "solve_failed": decision.failed,
            "recovered": decision.recovered,
            "solve_fallback": decision.fallback,
            "solve_time": decision.solve_time if timing else 0.0,
            "check_time": decision.check_time if timing else 0.0,
            "solver_status": decision.status,
            "n_solves": self.n_solves,
            "plan_age": self._age,
            "max_hold": self.max_hold,
            "prediction_error": self._e,
            "reward_cost": reward_cost,
            "reward_solve": -self.solve_penalty * decision.solved,
            "applied_input": decision.u,
            "hold_source": decision.source,
            "rule_constants": self.rule_constants,
            "hold_mode": self.hold_mode,
            "dual_mode_invariant": self.dual_mode_invariant,
            "L_Zj_e_j": lz_e,
            "S_j_over_sigma": s_over_sigma,
            "rule_24b_lhs": lhs_24b,
            "rule_24b_rhs_over_sigma": rhs_24b,
            "rule_19_lhs": lhs_19,
            "rule_19_L_Q": l_q,
        }
