"""`HoldArrays`: the hold steps of a batch of trigger environments as array operations.

A hold step of `TriggerEnv` (no solve, the stored plan followed) does per environment: take the plan's
input `u*_m` (open loop) or the feedback hold's `clip(u*_m + K_m (x - xhat_m), u_min, u_max)` (the feedback
tube's ancillary gains, the default settings' wherever the tube designs, or `hold="feedback"`'s), advance
the age, measure the prediction error `e = ||x - xhat_m||`, decide `x in Phi`,
update the rules (24a)/(24b) and the sampled (19) (`RuleMonitor.after_step` with the plan's bounds) and
build the observation. In Python that is some twenty microseconds per environment; here the environments
that hold in a step take it together on `(B, ...)` arrays, with the same formulas in the same order, so
that the results agree with the lanes' own code to round-off (tested against it).

The arrays are the truth of the holding environments between two steps that take the general path (a
solve, a forced solve, a failure, a reset): `push(i)` writes environment `i`'s state into its lane
(`TriggerEnv`) before such a step, `pull(i)` reads it back after.

In dual mode a hold inside `Phi` applies the local controller `h(x)` instead (`TriggerEnv`'s `"local"`
source): the plan is dropped, the one-step prediction is `F(x, h(x))`, which in discrete time is the new
state minus the step's disturbance (the plant adds it after the nominal step: equal to the plant's
`nominal_step` to round-off), `e` its distance to the new state, and the rules' (24a)/(24b) read 0; these
steps are array operations too (`local_inputs`, `advance_local`).

It applies where a hold is that simple (`applies_to`): discrete time, either hold law (open loop, or the
feedback of the tube or of `hold="feedback"`), with or without dual mode, no cost check, the rules
observed with the plan's own bounds (`rule_constants="plan"`, the default) or not observed at all
(`observe_rules=False`, any constants) and a fixed goal. Elsewhere every step takes the lanes' own code.
A plan is held up to the environment's `max_hold` (the tube's robust hold length, or `N`); the step after
that solves, through the lanes (in dual mode inside `Phi`, `h` goes on).

The lanes' episodes are read and written as values (`TriggerEnv.export_episode()` / `load_episode`, an
`EpisodeState` with the rules' `RuleState`). The rules' update on the arrays is the base class
`etmpc_gym.vector.hold_rules.RuleArrays`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from etmpc_gym.trigger.episode import EpisodeState, RuleState, printed_rule_terms
from etmpc_gym.trigger.following import phi_screen
from etmpc_gym.trigger.plan_bounds import PlanBounds
from etmpc_gym.vector.hold_rules import RuleArrays

__all__ = ["HoldArrays"]


def applies_to(env: Any, goals: bool = False) -> bool:
    """Whether the hold steps of trigger environment `env`'s configuration can be taken as arrays.

    `goals`: for a goal-conditioned batch, which gives every environment its goal and `Phi`
    (`HoldArrays.set_goal_row`): reaching goals at rest without dual mode (tracking moves the reference at
    every step).
    """
    simple = (
        not env.continuous
        and env.candidate is None
        and (env.rule_constants == "plan" or not env.observe_rules)
    )
    if goals:
        return simple and env.reach_env.task_mode == "reach" and not env.dual_mode
    return simple and not env.mpc.settings.parametric and not env.follows_goal


class HoldArrays(RuleArrays):
    """The state of a batch's plans and rules as arrays (see the module docstring).

    Args:
        prototype: The batch's first `TriggerEnv` (its NMPC, horizon, rules' constants).
        num_envs: The batch size.
    """

    def __init__(self, prototype: Any, num_envs: int) -> None:
        env, n = prototype, num_envs
        self.horizon = N = env.horizon
        nx, nu = env.nx, env.torque_env.robot.nu
        self.nx = nx
        #: The longest hold before a solve is forced (`TriggerEnv.max_hold`).
        self.max_hold = int(env.max_hold)
        #: Whether a hold applies the feedback on `x - xhat_m` (`HoldPolicy.feedback`), with its limits.
        self.feedback = bool(env.holding.feedback)
        robot = env.torque_env.robot
        self.u_min, self.u_max = np.asarray(robot.u_min, dtype=float), np.asarray(robot.u_max, dtype=float)
        self.plan_u = np.zeros((n, N, nu))
        #: The hold gains `K_m` of each plan, transposed for the batched product: `(B, N, nx, nu)`.
        self.gains_t = np.zeros((n, N, nx, nu)) if self.feedback else None
        self.xhat = np.zeros((n, N + 1, nx))
        #: Per environment and plan age `m`: the plan bound's sensitivity, its curvature term's factor
        #: `kappa / 2 * curvature` and (19)'s `lambda_min(Q) ||xhat_m - x_g||^2`, laid out once per plan.
        self.plan_table = np.zeros((n, N + 1, 3))
        self.has_plan = np.zeros(n, dtype=bool)
        #: Dual mode: whether a hold inside `Phi` applies the local controller; its one-step predictions.
        self.dual_mode = bool(env.dual_mode)
        self.xhat_local = np.zeros((n, nx))
        self.has_local = np.zeros(n, dtype=bool)
        self.reference_cost = np.zeros(n)
        self.last_failed = np.zeros(n, dtype=bool)
        self.age = np.zeros(n, dtype=np.int64)
        self.e = np.zeros(n)
        self.in_phi = np.zeros(n, dtype=bool)
        self.cost_since_solve = np.zeros(n)
        self.n_solves = np.zeros(n, dtype=np.int64)
        # the rules' per-episode sums and ratios
        self.sum = np.zeros(n)
        self.first_term = np.zeros(n)
        self.lhs_prev = np.zeros(n)
        self.lq = np.zeros(n)
        self.t_since = np.zeros(n)
        self.ratios = np.zeros((n, 4))  # ratio_a, ratio_b, ratio_19, ratio_19_printed
        self.terms = np.zeros((n, 6))
        #: Whether environment `i`'s arrays moved on since its lane was written (`push`).
        self.dirty = np.zeros(n, dtype=bool)
        #: Each environment's `EpisodeState` as last pulled (what its lane holds until the next push).
        self._exported: list[EpisodeState | None] = [None] * n
        rules, c = env.rules, env.rules.constants
        #: Whether the rules are updated at every step (`observe_rules`; else their ratios stay 0).
        self.observe_rules = bool(env.observe_rules)
        self.omega, self.alpha_cost, self.lambda_min_Q = (
            float(c.omega),
            float(c.alpha_cost),
            float(c.lambda_min_Q),
        )
        self.dt, self.prediction_time = float(env.torque_env.dt), float(rules.prediction_time)
        self.goal = np.asarray(rules.x_goal, dtype=float)
        # The printed (19)'s factor of e and its disturbance terms at every plan age m = 0..N (cached as the
        # monitor caches them, by the time left).
        self.printed_slope, self.printed_terms = np.zeros(N + 1), np.zeros(N + 1)
        for m in range(N + 1):
            self.printed_slope[m], self.printed_terms[m] = printed_rule_terms(rules, m * self.dt)
        #: Per plan age `m`, the same for every plan: the printed (19)'s slope and terms, `m dt`, `m / N`.
        ages = np.arange(N + 1)
        self.age_table = np.column_stack(
            (self.printed_slope, self.printed_terms, ages * self.dt, ages / self.horizon)
        )
        terminal = env.mpc.terminal
        _, self.phi_outside, self.phi_inside = phi_screen(terminal)
        self.phi_goal = np.asarray(terminal.x_goal, dtype=float)
        #: Whether `Phi`'s centre is the rules' goal (then one distance serves both).
        self.phi_at_goal = bool(np.array_equal(self.phi_goal, self.goal))
        self.P, self.alpha = np.asarray(terminal.P, dtype=float), float(terminal.alpha)
        # The local controller h(x) = clip(K (x - x_g) + u_g) of the (fixed) terminal ingredients.
        self.h_goal = np.asarray(terminal.x_goal, dtype=float)
        self.h_u = np.asarray(terminal.u_goal, dtype=float)
        self.h_gain_t = np.asarray(terminal.K, dtype=float).T.copy()
        #: Per environment, the rules' goal and `Phi` once `set_goal_row` gave one (goal-conditioned
        #: batches); `None`: every environment's are the prototype's (`goal`, `phi_goal`, `P`, `alpha`).
        self.goals: np.ndarray | None = None

    def set_goal_row(self, i: int, goal: np.ndarray, terminal: Any) -> None:
        """Environment `i` measures against `goal` and its `Phi` is `terminal`'s (before its `pull`)."""
        if self.goals is None:
            n = len(self.age)
            self.goals = np.tile(self.goal, (n, 1))
            self.phi_goals = np.tile(self.phi_goal, (n, 1))
            self.phi_outsides, self.phi_insides = np.full(n, self.phi_outside), np.full(n, self.phi_inside)
            self.Ps, self.alphas = np.tile(self.P, (n, 1, 1)), np.full(n, self.alpha)
        _, outside, inside = phi_screen(terminal)
        self.goals[i] = goal
        self.phi_goals[i] = terminal.x_goal
        self.phi_outsides[i], self.phi_insides[i] = outside, inside
        self.Ps[i], self.alphas[i] = terminal.P, terminal.alpha

    # -- the lanes <-> the arrays ---------------------------------------------------------------------
    def pull(self, i: int, lane: Any) -> None:
        """Read environment `i`'s state from its lane (after a step of the general path or a reset)."""
        self.pull_many([i], [lane])

    def pull_many(self, rows: list[int], lanes: list[Any]) -> None:
        """`pull` of the environments `rows` from their `lanes` (one per row), the arrays written at once.

        The same values as `pull` one row after another: the rows' arrays are stacked and written with one
        numpy call per field instead of one per field and row (a step of the batch pulls every environment
        that solved).
        """
        states = [lane.export_episode() for lane in lanes]
        for i, state in zip(rows, states):
            self._exported[i] = state  # what the lane holds until its next push
        N = self.horizon
        planned = [(i, state) for i, state in zip(rows, states) if state.plan is not None]
        if planned:
            full = [(i, state) for i, state in planned if len(state.xhat) == N + 1]
            for i, state in planned:
                if len(state.xhat) != N + 1:  # a shorter prediction: its own rows
                    self._lay_plan([i], [state])
            if full:
                self._lay_plan([i for i, _ in full], [state for _, state in full])
        index = np.array(rows)
        self.has_plan[index] = [state.plan is not None for state in states]
        self.has_local[index] = [state.xhat_local is not None for state in states]
        for i, state in zip(rows, states):
            if state.xhat_local is not None:
                self.xhat_local[i] = state.xhat_local
        rules = [state.rules for state in states]
        self.reference_cost[index] = [state.reference_cost for state in states]
        self.last_failed[index] = [state.solve_next for state in states]
        self.age[index] = [state.age for state in states]
        self.e[index] = [state.e for state in states]
        self.in_phi[index] = [state.in_phi for state in states]
        self.cost_since_solve[index] = [state.cost_since_solve for state in states]
        self.n_solves[index] = [state.n_solves for state in states]
        self.sum[index] = [r.sum for r in rules]
        self.first_term[index] = [r.first_term for r in rules]
        self.lhs_prev[index] = [r.lhs_prev for r in rules]
        self.lq[index] = [r.lq for r in rules]
        self.t_since[index] = [r.t_since_solve for r in rules]
        self.ratios[index] = [r.ratios for r in rules]
        self.terms[index] = [r.terms for r in rules]
        self.dirty[index] = False

    def _lay_plan(self, rows: list[int], states: list[EpisodeState]) -> None:
        """The plans of `rows` (predictions of one length) into the plan arrays and the plan table."""
        index = np.array(rows)
        k = len(states[0].xhat)
        self.plan_u[index] = np.array([state.plan.u for state in states])
        if self.gains_t is not None:
            self.gains_t[index] = np.swapaxes(np.array([state.gains for state in states]), 2, 3)
        xhat = np.array([state.xhat for state in states])
        self.xhat[index, :k] = xhat
        analysed = [
            (i, state.bounds) for i, state in zip(rows, states) if isinstance(state.bounds, PlanBounds)
        ]
        if analysed:
            at = np.array([i for i, _ in analysed])
            self.plan_table[at, :, 0] = np.array([bounds.sensitivity for _, bounds in analysed])
            self.plan_table[at, :, 1] = np.array(
                [0.5 * bounds.curvature_factor * bounds.curvature for _, bounds in analysed]
            )
        # One (rows * k, nx) product: per row the same sums as the (k, nx) one of a single pull.
        goal = self.goal if self.goals is None else self.goals[index][:, None, :]
        dh = (xhat - goal).reshape(-1, self.nx)
        off_goal = np.sqrt(np.einsum("ij,ij->i", dh, dh)).reshape(len(rows), k)
        self.plan_table[index, :k, 2] = self.lambda_min_Q * off_goal * off_goal

    def push(self, i: int, lane: Any, x: np.ndarray) -> None:
        """Write environment `i`'s state into its lane (before a step of the general path), `x` its state."""
        if not self.dirty[i]:
            return
        state = self._exported[i]  # the lane is as its last pull left it (only push writes it)
        if state is None:
            state = lane.export_episode()
        rules = state.rules
        plan, xhat_local = state.plan, state.xhat_local
        if not self.has_plan[i]:  # dropped by a local-control hold (or none)
            plan = None
        if self.has_local[i]:
            xhat_local = self.xhat_local[i].copy()
        # What `drop_hold_feedback` took from the plan (for `restore_hold_feedback`): an `EpisodeState`
        # does not carry it and `load_episode` forgets it; the plan is the same, so it still applies.
        dropped = getattr(lane, "_dropped_gains", None)
        # The constructors, not `replace`: `dataclasses.replace` introspects the fields at every call,
        # which cost as much as the rest of the push.
        lane.load_episode(
            EpisodeState(
                x=np.array(x, dtype=float),
                plan=plan,
                xhat=state.xhat,
                bounds=state.bounds,
                gains=state.gains,
                xhat_local=xhat_local,
                age=int(self.age[i]),
                e=float(self.e[i]),
                in_phi=bool(self.in_phi[i]),
                cost_since_solve=float(self.cost_since_solve[i]),
                reference_cost=float(self.reference_cost[i]),
                check=state.check,
                solve_next=state.solve_next,
                n_solves=state.n_solves,
                rules=RuleState(
                    bounds=rules.bounds,
                    goal=rules.goal,
                    sum=float(self.sum[i]),
                    first_term=float(self.first_term[i]),
                    lhs_prev=float(self.lhs_prev[i]),
                    lq=float(self.lq[i]),
                    t_since_solve=float(self.t_since[i]),
                    last_19=rules.last_19,
                    ratios=tuple(self.ratios[i].tolist()),
                    terms=tuple(self.terms[i].tolist()),
                ),
            )
        )
        if dropped is not None and plan is not None:
            lane._dropped_gains = dropped
        self.dirty[i] = False

    # -- a hold step ----------------------------------------------------------------------------------
    def holding(self, recompute: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The environments whose step holds: the plan's holds and (dual mode) the local controller's.

        A plan hold: active, asked to hold, no failed solve to retry, a plan held fewer than `max_hold`
        steps (and in dual mode outside `Phi`). A local-control hold (dual mode; else `None`): active, asked
        to hold, no failed solve to retry, inside `Phi` (`TriggerEnv`'s `_must_solve` and `_input`).
        """
        base = active & ~recompute & ~self.last_failed
        plan = base & self.has_plan & (self.age < self.max_hold)
        if not self.dual_mode:
            return plan, None
        inside = base & self.in_phi
        return plan & ~inside, inside

    def inputs(self, rows: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The held inputs of the holding `rows` at their states `x` `(len(rows), nx)`.

        Open loop: the plan inputs `u*_m`. Feedback: `clip(u*_m + K_m (x - xhat_m), u_min, u_max)` as
        `etmpc_gym.mpc.local_control.clipped_feedback` computes it for one state (`dx @ K.T`, here one
        stacked product of the same shapes: the same sums, bit for bit on the arms measured).
        """
        m = self.age[rows]
        u = self.plan_u[rows, m]
        if not self.feedback:
            return u
        dx = x - self.xhat[rows, m]
        du = np.matmul(dx[:, None, :], self.gains_t[rows, m])[:, 0]
        return np.minimum(np.maximum(du + u, self.u_min), self.u_max)

    def unclipped(self, rows: np.ndarray, x: np.ndarray) -> np.ndarray:
        """`inputs` before the clipping into U: `u*_m + K_m (x - xhat_m)` (`unclipped_hold_input`'s)."""
        m = self.age[rows]
        u = self.plan_u[rows, m]
        if not self.feedback:
            return u.copy()
        dx = x - self.xhat[rows, m]
        return np.matmul(dx[:, None, :], self.gains_t[rows, m])[:, 0] + u

    def local_inputs(self, rows: np.ndarray, x: np.ndarray) -> np.ndarray:
        """`h(x)` clipped into U at the states `x` of `rows` (`RobustNMPC.local_control`, same sums)."""
        du = np.matmul((x - self.h_goal)[:, None, :], self.h_gain_t)[:, 0]
        return np.minimum(np.maximum(du + self.h_u, self.u_min), self.u_max)

    def _measure(self, x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`||x - x_goal||` and `x in Phi` of the states `x` of `rows` (the distance decides where it can)."""
        if self.goals is not None:
            return self._measure_rows(x, rows)
        dg = x - self.goal
        distance = np.sqrt(np.einsum("ij,ij->i", dg, dg))
        if self.phi_at_goal:
            dp, d_phi = dg, distance
        else:
            dp = x - self.phi_goal
            d_phi = np.sqrt(np.einsum("ij,ij->i", dp, dp))
        in_phi = d_phi < self.phi_inside
        edge = ~in_phi & (d_phi <= self.phi_outside)
        if edge.any():
            in_phi[edge] = np.einsum("ij,jk,ik->i", dp[edge], self.P, dp[edge]) <= self.alpha
        return distance, in_phi

    def _measure_rows(self, x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_measure` with a goal and `Phi` per environment (`set_goal_row`)."""
        dg = x - self.goals[rows]
        distance = np.sqrt(np.einsum("ij,ij->i", dg, dg))
        dp = x - self.phi_goals[rows]
        d_phi = np.sqrt(np.einsum("ij,ij->i", dp, dp))
        in_phi = d_phi < self.phi_insides[rows]
        edge = ~in_phi & (d_phi <= self.phi_outsides[rows])
        if edge.any():
            at = np.asarray(rows)[edge]
            in_phi[edge] = np.einsum("ij,ijk,ik->i", dp[edge], self.Ps[at], dp[edge]) <= self.alphas[at]
        return distance, in_phi

    def advance_local(
        self, rows: np.ndarray, x: np.ndarray, w: np.ndarray, stage_cost: np.ndarray
    ) -> np.ndarray:
        """After the plant step of the local-control `rows` (new states `x`, disturbances `w`).

        As `TriggerEnv`'s local-control step: the plan (if any) is dropped, with the cost check's
        reference restarted (0 without the check) and the stage costs summed from 0; the prediction is
        `F(x_prev, h(x_prev)) = x - w`; the age stays; (24a)/(24b) and the rules' terms read 0, the
        (19) ratios keep their maxima.

        Returns:
            Their observations `(len(rows), 2 nx + 12)`.
        """
        dropped = self.has_plan[rows]
        self.cost_since_solve[rows] = np.where(dropped, 0.0, self.cost_since_solve[rows]) + stage_cost
        self.reference_cost[rows] = np.where(dropped, 0.0, self.reference_cost[rows])
        self.has_plan[rows] = False
        xl = x - w
        self.xhat_local[rows], self.has_local[rows] = xl, True
        d = x - xl
        e = np.sqrt(np.einsum("ij,ij->i", d, d))
        distance, in_phi = self._measure(x, rows)
        ratios = self.ratios[rows]
        ratios[:, :2] = 0.0
        self.ratios[rows] = ratios
        self.terms[rows] = 0.0
        self.e[rows], self.in_phi[rows] = e, in_phi
        self.dirty[rows] = True
        nx = self.nx
        obs = np.zeros((len(rows), 2 * nx + 12))
        obs[:, :nx], obs[:, nx : 2 * nx] = x, xl
        obs[:, 2 * nx] = e
        obs[:, 2 * nx + 1] = self.age_table[self.age[rows], 3]
        obs[:, 2 * nx + 2] = distance
        obs[:, 2 * nx + 3 : 2 * nx + 7] = ratios
        obs[:, 2 * nx + 7] = in_phi
        return obs

    def advance(self, rows: np.ndarray, x: np.ndarray, stage_cost: np.ndarray) -> np.ndarray:
        """After the plant step of the holding `rows` (`x` their new states): age, error, `Phi`, rules.

        The formulas of `RuleMonitor.after_step` on arrays, with what depends on the plan and its age
        alone looked up in `plan_table` and `age_table` (one gather each) and the four ratios in one
        call: numpy's cost per call, not the arithmetic, is what a step of a few dozen rows pays.

        Returns:
            Their observations `(len(rows), 2 nx + 12)`.
        """
        every = len(rows) == len(self.age)
        r = slice(None) if every else rows  # a slice where every environment holds: no copies
        m = self.age[r] + 1
        self.age[r] = m
        xh = self.xhat[rows, m]
        plan = self.plan_table[rows, m]
        ages = self.age_table[m]
        # numpy's floating-point warnings are silenced by the caller (`BatchedVectorEnv.step`)
        d = x - xh
        e = np.sqrt(np.einsum("ij,ij->i", d, d))
        distance, in_phi = self._measure(x, rows)
        k = len(rows)
        if self.observe_rules:
            ratios = self._rules(rows, r, every, m, e, distance, plan, ages)
        else:  # the rules are not updated (`observe_rules=False`): their ratios and terms stay 0
            ratios = self.ratios[r]
        self.e[r], self.in_phi[r] = e, in_phi
        self.cost_since_solve[r] += stage_cost
        self.dirty[r] = True
        nx = self.nx
        obs = np.zeros((k, 2 * nx + 12))
        obs[:, :nx], obs[:, nx : 2 * nx] = x, xh
        obs[:, 2 * nx] = e
        obs[:, 2 * nx + 1] = ages[:, 3]
        obs[:, 2 * nx + 2] = distance
        obs[:, 2 * nx + 3 : 2 * nx + 7] = ratios
        obs[:, 2 * nx + 7] = in_phi
        return obs
