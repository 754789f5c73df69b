"""The plan bookkeeping of a trigger environment: the plan being followed and what a step does to it.

`TriggerEnv` (`etmpc_gym.trigger.env`, whose class docstring is the spec) inherits it: `PlanFollowing`
keeps the stored plan, its nominal prediction `xhat` (the plant's own map, one compiled rollout), its
age `m`, the hold gains and the rules' bounds of the plan, the prediction error `e` and the cost since the
solve; it adopts a new plan, chooses the input of a step (the plan's, the hold law's, the local
controller's or the fallback's) and advances the prediction and the rules after the step.

The state lives on the environment itself (`_plan`, `_xhat`, `_age`, `_gains`, `_x`, ...), where the step
reads it several times; outside it is public as one value, `export_episode()` / `load_episode(state)`
(an `EpisodeState`, `etmpc_gym.trigger.episode`), and through read-only properties (`plan`, `plan_age`,
`plan_prediction`, `measured_state`, `prediction_error`, `rule_bounds`).

Per step it works on plain-Python floats where it can (`x` and `xhat` are kept as lists next to their
arrays): for a few joints numpy's per-call overhead costs more than the arithmetic.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etmpc_gym.mpc.nmpc import Plan
from etmpc_gym.trigger.episode import EpisodeState, export_rules, load_rules

__all__ = ["FOLLOWING_SOURCES", "PlanFollowing", "phi_screen"]

#: The inputs that follow the stored plan (its prediction error and rules apply).
FOLLOWING_SOURCES = frozenset(("solve", "recovery", "plan", "feedback"))


def phi_screen(terminal: Any) -> tuple[list[float], float, float]:
    """The goal and the two distances that decide `V(x) <= alpha` without the quadratic form.

    Returns:
        `(x_goal, outside, inside)`: `x` is outside `Phi` if `||x - x_goal|| > outside`
        (`sqrt(alpha / lambda_min(P))`) and inside if `||x - x_goal|| < inside`
        (`sqrt(alpha / lambda_max(P))`), each with a relative margin of 1e-9 towards the boundary.
    """
    eigenvalues = np.linalg.eigvalsh(np.asarray(terminal.P, dtype=float))
    alpha = float(terminal.alpha)
    low, high = float(eigenvalues[0]), float(eigenvalues[-1])
    outside = math.sqrt(alpha / low) * (1 + 1e-9) if low > 0 else math.inf
    inside = math.sqrt(alpha / high) * (1 - 1e-9) if high > 0 else 0.0
    goal = np.asarray(terminal.x_goal, dtype=float).tolist()
    return goal, outside, inside


class PlanFollowing:
    """The plan bookkeeping of `TriggerEnv` (a mixin: it works on the environment's own attributes).

    It expects the attributes `TriggerEnv.__init__` sets: `mpc`, `horizon`, `torque_env`, `continuous`,
    `dual_mode`, `hold_mode`, `rule_constants`, `observe_rules`, `analyzer`, `candidate`, `holding`,
    `rules`, `_global_bounds` and `_zero_gains`.
    """

    mpc: Any
    horizon: int
    torque_env: Any
    continuous: bool
    dual_mode: bool
    hold_mode: str
    rule_constants: str
    observe_rules: bool
    max_hold: int
    analyzer: Any
    candidate: Any
    holding: Any
    rules: Any
    _global_bounds: Any
    _zero_gains: np.ndarray
    #: The terminal ingredients `_phi_screen` was computed for (`in_terminal_set`).
    _phi_terminal: Any = None
    _phi_screen: tuple[list[float], float, float]

    def _reset_episode_state(self, x: np.ndarray) -> None:
        self._x = np.array(x, dtype=float)
        self._x_values = self._x.tolist()
        self._in_phi = self.in_terminal_set(self._x, self._x_values)  # read several times a step
        self._plan = None
        self._bounds: Any = self._global_bounds
        self._gains = self._zero_gains
        self._dropped_gains: np.ndarray | None = None
        self._set_prediction(self._x[None].copy())
        self._xhat_local: np.ndarray | None = None
        self._xhat_local_values: list[float] | None = None
        self._age = 0
        self._e = 0.0
        self._cost_since_solve = 0.0
        self._reference_cost = 0.0
        self.rules.restart(self._global_bounds)
        self._check = (0.0, 0.0)
        self._last_failed = False
        self.n_solves = 0

    # -- the episode as a value -------------------------------------------------------------------------
    def export_episode(self) -> EpisodeState:
        """The current episode (plan, prediction, age, rules, ...) as an `EpisodeState` (no copies)."""
        return EpisodeState(
            x=self._x,
            plan=self._plan,
            xhat=self._xhat,
            bounds=self._bounds,
            gains=self._gains,
            xhat_local=self._xhat_local,
            age=self._age,
            e=self._e,
            in_phi=self._in_phi,
            cost_since_solve=self._cost_since_solve,
            reference_cost=self._reference_cost,
            check=self._check,
            solve_next=self._last_failed,
            n_solves=self.n_solves,
            rules=export_rules(self.rules),
        )

    def load_episode(self, state: EpisodeState) -> None:
        """Continue the episode `state` (from `export_episode`, of this environment or of a `lane()`).

        The next step then does what it would have done after the step `state` was exported at; the torque
        environment is not touched (its state is the caller's: a vectorised environment steps its plants
        itself).
        """
        self._x = x = np.asarray(state.x, dtype=float)
        self._x_values = x.tolist()
        self._plan, self._bounds, self._gains = state.plan, state.bounds, state.gains
        self._dropped_gains = None
        if state.xhat is not self._xhat:
            self._set_prediction(state.xhat)
        self._xhat_local = state.xhat_local
        self._xhat_local_values = None if state.xhat_local is None else state.xhat_local.tolist()
        self._age, self._e, self._in_phi = int(state.age), float(state.e), bool(state.in_phi)
        self._cost_since_solve, self._reference_cost = state.cost_since_solve, state.reference_cost
        self._check, self._last_failed, self.n_solves = state.check, bool(state.solve_next), state.n_solves
        load_rules(self.rules, state.rules)

    @property
    def plan(self) -> Plan | None:
        """The plan being followed (`None`: none; the next step solves unless dual mode's `h` acts)."""
        return self._plan

    @property
    def plan_age(self) -> int:
        """`m`: the inputs of the plan applied since it was computed (`info["plan_age"]`)."""
        return self._age

    @property
    def plan_prediction(self) -> np.ndarray:
        """The plan's nominal states `xhat_0..xhat_N` from the state it was computed at, `(N + 1, nx)`."""
        return self._xhat

    @property
    def measured_state(self) -> np.ndarray:
        """The state `x` the next step starts from (read-only: copy it before writing)."""
        return self._x

    @property
    def prediction_error(self) -> float:
        """`e = ||x - xhat_m||` after the last step (`info["prediction_error"]`)."""
        return self._e

    @property
    def rule_bounds(self) -> Any:
        """The bounds the rules evaluate: the plan's `PlanBounds`, or the `GlobalBounds` (`None`: neither)."""
        return self._bounds

    def drop_hold_feedback(self) -> None:
        """Hold the current plan open loop from now on: its hold gains become zero.

        For a caller that holds without measuring (a self-triggered hold): the feedback of the hold law or
        of the tube acts on the predicted state there, where it is zero. `restore_hold_feedback` undoes it.
        """
        if self._gains is not self._zero_gains:
            self._dropped_gains = self._gains
        self._gains = self._zero_gains

    def restore_hold_feedback(self) -> None:
        """Give the held plan back the gains `drop_hold_feedback` took (nothing if none were dropped).

        For a caller that measured again but has no new plan (its solve failed): the next step holds the
        old plan from a measured state, where its feedback corrects what the open-loop hold let drift.
        """
        dropped = self._dropped_gains
        if dropped is not None and self._plan is not None and len(dropped) == len(self._plan.u):
            self._gains = dropped

    def update_cost_check(self) -> None:
        """Recompute the cost check's candidate for the next decision (`cost_check=True`; else nothing).

        A step and a reset do it themselves; call it after changing the episode between steps (a solve
        through `solve_now`, a new goal).
        """
        self._update_check()

    def _set_prediction(self, xhat: np.ndarray) -> None:
        """The plan's nominal states `xhat` `(N + 1, nx)`, also as lists of floats for the step's math."""
        self._xhat = xhat
        self._xhat_values = xhat.tolist()

    def in_terminal_set(self, x: np.ndarray, values: list[float] | None = None) -> bool:
        """Whether `x` is in `Phi = {V(x) <= alpha}` (where `h(x)` is in U and the decrease holds).

        `values` is `x.tolist()` if the caller has it. The distance to the goal decides first where it
        can: `lambda_min(P) d^2 <= V(x) <= lambda_max(P) d^2`, so far from the goal (most steps of a
        reach) or deep inside `Phi` (most steps at rest) the quadratic form is not needed. The screen
        keeps a relative margin of 1e-9, so that round-off never decides: near the boundary the form
        decides as before.
        """
        terminal = self.mpc.terminal
        if terminal is not self._phi_terminal:  # a new goal (parametric NMPC) or the first call
            self._phi_terminal, self._phi_screen = terminal, phi_screen(terminal)
        goal, outside, inside = self._phi_screen
        d = math.dist(x.tolist() if values is None else values, goal)
        if d > outside:
            return False
        if d < inside:
            return True
        dx = x - terminal.x_goal  # `terminal.V` without its batch and conversion checks
        return bool(dx.dot(terminal.P).dot(dx) <= terminal.alpha)  # methods: cheaper than `@` here

    def _must_solve(self) -> bool:
        if self._last_failed:
            return True
        # No plan left (first step, local-control holds), or held as long as the robust bound covers
        # (`max_hold`: N, or shorter with the feedback tube): dual mode's h needs no plan inside Phi.
        if self._plan is None or self._age >= self.max_hold:
            return not (self.dual_mode and self._in_phi)
        return False

    def _adopt(self, plan: Plan, x: np.ndarray) -> None:
        """Store a new plan, its nominal prediction with the plant's own map, its bounds and gains.

        The prediction is the plant's nominal map (RK4 with the plant's sub-steps) applied to the plan
        from `x`, in one compiled call (`RobustNMPC.nominal_rollout`) rather than `N` Python plant steps:
        it agrees with `Plant.nominal_step` to round-off, so in the nominal case `e` is below 1e-12
        (measured: about 1e-15), not bitwise 0. The solver's own states `plan.x` would not do: they meet
        the dynamics only to the solver's tolerance.
        """
        self._plan = plan
        self._set_prediction(self.mpc.nominal_rollout(x, plan.u, substeps=self.torque_env.plant.substeps))
        self._xhat_local = self._xhat_local_values = None
        if self.analyzer is not None:
            analysis = self.analyzer.analyse(plan.x, plan.u, feedback=self.hold_mode == "feedback")
            if self.rule_constants == "plan" and self.observe_rules:
                self._bounds = analysis
            self._gains = analysis.gains if self.hold_mode == "feedback" else self._zero_gains
        if self.mpc.ancillary is not None:  # tightening="feedback": the tube's feedback on every plan input
            self._gains = self.mpc.ancillary_gains(self._xhat, plan.u)
        self._dropped_gains = None
        self._reference_cost = float(plan.cost) if math.isfinite(plan.cost) else 0.0
        self._age = 0
        self._e = 0.0
        self._cost_since_solve = 0.0
        self.rules.restart(self._bounds)

    def _drop_plan(self) -> None:
        """Forget the plan (the next step solves, unless dual mode's `h` acts inside `Phi`)."""
        self._plan = None
        self._in_phi = self.in_terminal_set(self._x)

    def _restart_reference_from_check(self) -> None:
        """The cost check's reference becomes the candidate just checked from `x`, as a solve's `J*` would.

        The decrease is then demanded along that candidate (the local controller's, without a plan) from
        here, and the stage costs are summed from 0 again.
        """
        cost = self._check[1] if self.candidate is not None else 0.0
        self._reference_cost = cost if math.isfinite(cost) else 0.0
        self._cost_since_solve = 0.0

    def unclipped_hold_input(self) -> np.ndarray | None:
        """The input the next step applies if it holds the plan, before it is clipped into `U`.

        `u*_m + K_m (x - xhat_m)` with the hold's gains (zero for the open-loop hold); `None` when the
        next step solves whatever the action (no plan left, a failed solve), the plan is exhausted, or
        dual mode's local controller acts inside `Phi`. `info["applied_input"]` is clipped: a checker of
        the input constraints reads this instead.
        """
        if self._must_solve() or (self.dual_mode and self._in_phi):  # no plan held: a solve, or h
            return None
        m = self._age
        return self._plan.u[m] + self._gains[m] @ (self._x - self._xhat[m])

    def _input(self, x: np.ndarray, fresh: bool) -> tuple[np.ndarray, str]:
        """The input of this step and where it comes from."""
        if self.dual_mode and not fresh and self._in_phi:
            if self._plan is not None:  # the local controller takes over; leaving Phi forces a solve
                self._plan = None
                self._restart_reference_from_check()
            return self.mpc.local_control(x), "local"
        m = self._age
        if self._plan is not None and m < self.horizon:
            u = self._plan.u[m]
            if fresh:  # a copy: `info["applied_input"]` must not be a view into the stored plan
                return u.copy(), "solve"
            if not self.holding.feedback:  # the open-loop hold: no views of the prediction and gains
                return u.copy(), "plan"
            return self.holding.held(x, u, self._xhat[m], self._gains[m])
        return self.holding.without_plan(x, self._in_phi), "fallback"

    def _advance(
        self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, source: str, substates: np.ndarray | None
    ) -> None:
        """Update the plan age, the prediction error and the triggering rules after a step.

        `x_next` is the torque environment's own copy of its state: kept as is, not copied again.
        """
        following = source in FOLLOWING_SOURCES
        if following and self.continuous and substates is not None and self.observe_rules:
            m, plant = self._age, self.torque_env.plant
            self.rules.monitor_substeps(plant.rk4, self._plan.u[m], self._xhat[m], m, substates)
        self._x = x_next = np.asarray(x_next, dtype=float)
        self._x_values = values = x_next.tolist()
        self._in_phi = self.in_terminal_set(x_next, values)
        if not following:
            if source == "local":  # the local controller's one-step prediction
                self._xhat_local = self.torque_env.plant.nominal_step(x, u)
                self._xhat_local_values = self._xhat_local.tolist()
                self._e = math.dist(values, self._xhat_local_values)
            else:
                self._xhat_local = self._xhat_local_values = None
                self._e = 0.0
            self.rules.clear()
            return
        m = self._age = self._age + 1
        self._e = math.dist(values, self._xhat_values[m])
        if self.observe_rules:
            self.rules.after_step(m, values, self._xhat_values[m], self._e)

    def _update_check(self) -> None:
        """The candidate check for the next decision (with `cost_check=True`)."""
        if self.candidate is None:
            return
        n = self.horizon
        local = (self.dual_mode and self._in_phi) or self._plan is None or self._age >= n
        m = n if local else self._age  # from plan index m on; m = N: the hold applies h throughout
        plan = None if local else (self._plan.u, self._xhat, self._gains)
        inputs = self.holding.candidate(plan, m, *self._local_reference())  # laid out once per plan
        self._check = self.candidate.decide(self._x, *inputs)  # (feasible, cost): two numbers, no arrays

    def _local_reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The local controller's reference in the candidate: the goal state and input."""
        return self.rules.x_goal, self.mpc.cost.u_goal
