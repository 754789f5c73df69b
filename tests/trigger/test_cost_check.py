"""The certified cost check's verdict in the compiled function against its numpy reference, its lazy
states, and the per-plan layout of its inputs (`etmpc_gym.trigger.cost_check`)."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from two_link_problem import N_TEST

from etmpc_gym.mpc.local_control import clipped_feedback
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.trigger.cost_check import (
    BOX_TOL,
    TERMINAL_RTOL,
    CandidateCheck,
    CandidateInputs,
    candidate_references,
)

FIXTURE_OK = settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


class _Task:
    """The NMPC seen by a check, with other state bounds, terminal level or task where given."""

    def __init__(self, mpc, bounds=None, terminal=None, level=None) -> None:
        self._mpc, self._bounds, self._terminal, self._level = mpc, bounds, terminal, level

    def state_bounds(self):
        return self._bounds if self._bounds is not None else self._mpc.state_bounds()

    @property
    def terminal(self):
        return self._terminal if self._terminal is not None else self._mpc.terminal

    @property
    def terminal_level(self) -> float:
        return self._level if self._level is not None else self._mpc.terminal_level

    def __getattr__(self, name):
        return getattr(self._mpc, name)


@pytest.fixture(scope="module")
def parametric(two_link) -> RobustNMPC:
    return RobustNMPC(two_link, horizon=N_TEST, parametric=True)


@pytest.fixture(scope="module", params=["fixed", "parametric"])
def nmpc(request, mpc, parametric) -> RobustNMPC:
    return mpc if request.param == "fixed" else parametric


@pytest.fixture(scope="module")
def checks(nmpc) -> dict[str, CandidateCheck]:
    """The compiled check and the interpreted one (the same expression: the same states, bit for bit)."""
    return {"compiled": CandidateCheck(nmpc), "interpreted": CandidateCheck(nmpc, compile=False)}


def _goal_and_level(mpc) -> tuple[np.ndarray, np.ndarray, float]:
    """`P`, the centre of `V` and the terminal level as the check reads them (the old numpy code did)."""
    if mpc.settings.parametric:
        return mpc.terminal.P, mpc.parameter_goal, mpc.terminal_level
    return mpc.terminal.P, mpc.cost.x_goal, mpc.terminal.alpha_v


def numpy_verdict(states, lower, upper, P, x_goal, alpha_v) -> bool:
    """The verdict as numpy computed it before it moved into the compiled function."""
    inner = states[1:]
    feasible = bool(
        np.all(np.isfinite(states))
        and np.all(inner >= lower[1:] - 1e-9)
        and np.all(inner <= upper[1:] + 1e-9)
    )
    if feasible and math.isfinite(alpha_v):
        d = states[-1] - x_goal
        feasible = float(d @ P @ d) <= alpha_v * (1 + 1e-9)
    return feasible


def _candidate(mpc, rng, spread: float):
    """A state near the goal and random references and gains around the local controller."""
    n, nu, nx = mpc.settings.horizon, mpc.robot.nu, mpc.robot.nx
    x = mpc.cost.x_goal + spread * rng.standard_normal(nx)
    U = mpc.cost.u_goal + spread * rng.standard_normal((n, nu))
    X = mpc.cost.x_goal + spread * rng.standard_normal((n, nx))
    K = mpc.terminal.K + 0.1 * rng.standard_normal((n, nu, nx))
    return x, U, X, K


def _local(mpc):
    """The local controller's candidate references (`m = N`)."""
    n, nu, nx = mpc.settings.horizon, mpc.robot.nu, mpc.robot.nx
    gains = np.broadcast_to(mpc.terminal.K, (n, nu, nx))
    return candidate_references(None, n, mpc.cost.u_goal, mpc.cost.x_goal, gains)


def _flat(U, X, K):
    return U.ravel(), X.ravel(), K.transpose(0, 2, 1).ravel()


@FIXTURE_OK
@given(seed=st.integers(0, 2**32 - 1), spread=st.sampled_from([1e-3, 0.05, 0.3, 1.0, 3.0]))
def test_the_compiled_verdict_is_the_numpy_one_on_random_candidates(nmpc, checks, seed, spread) -> None:
    rng = np.random.default_rng(seed)
    x, U, X, K = _candidate(nmpc, rng, spread)
    lower, upper = nmpc.state_bounds()
    for check in checks.values():
        result = check(x, U, X, K)
        expected = numpy_verdict(result.states, lower, upper, *_goal_and_level(nmpc))
        assert result.feasible is expected
        assert check.decide(x, *_flat(U, X, K)) == (float(expected), result.cost)
    a, b = (checks[k](x, U, X, K) for k in ("compiled", "interpreted"))
    np.testing.assert_allclose(a.states, b.states, rtol=1e-12, atol=1e-12)


@FIXTURE_OK
@given(
    value=st.sampled_from([math.nan, math.inf, -math.inf, 1e200, -1e200]),
    index=st.integers(0, 3),
    where=st.sampled_from(["x", "U", "X"]),
)
def test_a_non_finite_or_overflowing_candidate_is_infeasible(nmpc, checks, value, index, where) -> None:
    x, U, X, K = (np.array(a) for a in (nmpc.cost.x_goal, *_local(nmpc)))
    if where == "x":
        x[index] = value
    elif where == "U":
        U[-1, index % U.shape[1]] = value
    else:
        X[0, index] = value
    lower, upper = nmpc.state_bounds()
    for check in checks.values():
        result = check(x, U, X, K)
        expected = numpy_verdict(result.states, lower, upper, *_goal_and_level(nmpc))
        assert result.feasible is expected
        if where == "x":  # every state from a non-finite or huge x0 is outside the box or not finite
            assert not expected and result.cost == math.inf


@FIXTURE_OK
@given(
    stage=st.integers(1, N_TEST),
    component=st.integers(0, 3),
    side=st.sampled_from(["lower", "upper"]),
    inside=st.booleans(),
    margin=st.sampled_from([0.0, 1e-14, 1e-12, 1e-6, 1e-3]),
)
def test_the_box_verdict_at_the_boundary(nmpc, checks, stage, component, side, inside, margin) -> None:
    """A bound moved `margin` (relative to the state, beyond BOX_TOL) inside or outside one state."""
    base = checks["interpreted"]
    x = nmpc.cost.x_goal + 1e-3
    result = base(x, *_local(nmpc))
    assert result.feasible
    states = result.states
    lower, upper = (b.copy() for b in nmpc.state_bounds())
    value = states[stage, component]
    offset = margin * max(1.0, abs(value))  # 1e-14: some 45 units in the last place of the state
    shift = BOX_TOL - offset if inside else BOX_TOL + offset
    if side == "upper":
        upper[stage, component] = value - shift
    else:
        lower[stage, component] = value + shift
    boxed = CandidateCheck(_Task(nmpc, bounds=(lower, upper)), compile=False)
    verdict = boxed(x, *_local(nmpc))
    np.testing.assert_array_equal(verdict.states, states)
    expected = numpy_verdict(states, lower, upper, *_goal_and_level(nmpc))
    assert verdict.feasible is expected
    if margin > 0:  # well above the round-off of `value -+ shift +- BOX_TOL`: the side decides
        assert expected is inside


@FIXTURE_OK
@given(
    inside=st.booleans(), margin=st.sampled_from([1e-11, 1e-8, 1e-3]), spread=st.sampled_from([1e-3, 0.05])
)
def test_the_terminal_verdict_at_the_boundary(nmpc, checks, inside, margin, spread) -> None:
    """The level moved just above or below `V(x_N) / (1 + TERMINAL_RTOL)` of a candidate in the box."""
    x = nmpc.cost.x_goal + spread
    states = checks["interpreted"](x, *_local(nmpc)).states
    P, goal, _ = _goal_and_level(nmpc)
    d = states[-1] - goal
    value = float(d @ P @ d)
    level = value / (1 + TERMINAL_RTOL) * (1 + margin if inside else 1 - margin)
    if nmpc.settings.parametric:  # the level is a runtime input: the compiled check reads it at the call
        results = [CandidateCheck(_Task(nmpc, level=level), compile=False)(x, *_local(nmpc))]
        compiled = checks["compiled"]
        compiled.mpc = _Task(nmpc, level=level)
        try:
            results.append(compiled(x, *_local(nmpc)))
        finally:
            compiled.mpc = nmpc
    else:
        terminal = types.SimpleNamespace(P=nmpc.terminal.P, K=nmpc.terminal.K, alpha_v=level)
        results = [CandidateCheck(_Task(nmpc, terminal=terminal), compile=False)(x, *_local(nmpc))]
    lower, upper = nmpc.state_bounds()
    for result in results:
        assert result.feasible is numpy_verdict(result.states, lower, upper, P, goal, level) is inside


def test_parametric_task_and_level_are_read_at_every_call(parametric) -> None:
    """After `set_goal` the same check weighs the new goal and its `P` and tests its level."""
    check = CandidateCheck(parametric)
    n = parametric.settings.horizon
    rng = np.random.default_rng(3)
    try:
        for goal in ([0.4, -0.3, 0.0, 0.0], [-0.5, 0.6, 0.0, 0.0]):
            terminal = parametric.set_goal(goal)
            x, U, X, K = _candidate(parametric, rng, 0.02)
            result = check(x, U, X, K)
            # The cost by hand: the clipped law, the stage costs about the goal, V with the goal's P.
            states, total = result.states, 0.0
            Q, R = parametric.cost.Q, parametric.cost.R
            for i in range(n):
                u = clipped_feedback(
                    states[i], X[i], U[i], K[i], parametric.robot.u_min, parametric.robot.u_max
                )
                dx, du = states[i] - parametric.cost.x_goal, u - parametric.cost.u_goal
                total += dx @ Q @ dx + du @ R @ du
            d = states[n] - np.asarray(goal)
            total += d @ terminal.P @ d
            assert result.cost == pytest.approx(total, rel=1e-9)
            lower, upper = parametric.state_bounds()
            assert result.feasible is numpy_verdict(states, lower, upper, terminal.P, goal, terminal.alpha_v)
    finally:
        parametric.set_goal(parametric.robot.x_goal)


def test_states_are_copied_only_for_a_result_that_may_read_them(mpc) -> None:
    check = CandidateCheck(mpc)
    rng = np.random.default_rng(1)
    first, second = _candidate(mpc, rng, 0.05), _candidate(mpc, rng, 0.05)
    a = check(*first)
    states_a = check(*first).states  # read at once: a copy of its own
    assert not np.shares_memory(states_a, check._states)
    b = check(*second)  # `a` never read its states: they were copied out before this call
    np.testing.assert_array_equal(a.states, states_a)
    assert a.states is a.states
    c = check(*first)
    assert not np.array_equal(b.states, c.states)
    np.testing.assert_array_equal(c.states, states_a)
    del c
    check.decide(first[0], *_flat(*second[1:]))  # no result alive: nothing to copy
    assert check._last is None
    assert repr(a).startswith("CandidateResult(cost=")


def test_bad_shapes_are_refused(mpc) -> None:
    check = CandidateCheck(mpc, compile=False)
    n, nu, nx = mpc.settings.horizon, mpc.robot.nu, mpc.robot.nx
    with pytest.raises(ValueError, match=rf"U_ref must be \({n}, {nu}\)"):
        check(mpc.cost.x_goal, np.zeros(nu), np.zeros((n, nx)), np.zeros((n, nu, nx)))
    inputs = CandidateInputs(n, nu, nx)
    with pytest.raises(ValueError, match="the plan must be inputs"):
        inputs.set_plan((np.zeros((n - 1, nu)), np.zeros((n + 1, nx)), np.zeros((n, nu, nx))))
    with pytest.raises(ValueError, match="m must be >= 0"):
        inputs.window(-1)


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("with_plan", [False, True])
def test_candidate_inputs_are_the_references_laid_out(moving, with_plan) -> None:
    n, nu, nx = 5, 2, 3
    rng = np.random.default_rng(0)
    plan = (rng.standard_normal((n, nu)), rng.standard_normal((n + 1, nx)), rng.standard_normal((n, nu, nx)))
    terminal = np.broadcast_to(rng.standard_normal((nu, nx)), (n, nu, nx))
    u_goal = rng.standard_normal((n, nu) if moving else nu)
    x_goal = rng.standard_normal((n, nx) if moving else nx)
    inputs = CandidateInputs(n, nu, nx)
    inputs.set_reference(u_goal, x_goal, terminal)
    if with_plan:
        inputs.set_plan(plan)
    for m in range(n + 2):
        expected = candidate_references(plan if with_plan else None, m, u_goal, x_goal, terminal)
        for got, want in zip(inputs.window(m if with_plan else n), _flat(*expected)):
            np.testing.assert_array_equal(got, want)


def test_candidate_references_follow_the_plan_then_the_local_controller() -> None:
    n, nu, nx = 4, 1, 2
    u_plan = np.arange(n, dtype=float).reshape(n, nu)
    x_plan = np.arange((n + 1) * nx, dtype=float).reshape(n + 1, nx)
    gains = np.full((n, nu, nx), 7.0)
    terminal = np.zeros((n, nu, nx))
    u_ref, x_ref, K = candidate_references(
        (u_plan, x_plan, gains), 1, np.array([9.0]), np.array([5.0, 5.0]), terminal
    )
    np.testing.assert_array_equal(u_ref[:, 0], [1, 2, 3, 9])
    np.testing.assert_array_equal(x_ref[:3], x_plan[1:4])
    np.testing.assert_array_equal(x_ref[3], [5, 5])
    assert np.all(K[:3] == 7) and np.all(K[3] == 0)
    local = candidate_references(None, 0, np.array([9.0]), np.array([5.0, 5.0]), terminal)
    assert np.all(local[0] == 9) and np.all(local[1] == 5) and not np.any(local[2])
    assert not np.shares_memory(K, terminal)  # the caller's gains stay untouched


def test_with_the_tube_the_candidate_keeps_to_the_ocps_input_boxes() -> None:
    # The tube's OCP admits inputs in U_R tightened by the feedback's torque: a candidate clipped into
    # the larger U would be "feasible" with inputs that OCP refuses.
    import warnings

    from etmpc_gym.errors import GuaranteeWarning
    from etmpc_gym.mpc.settings import MPCSettings
    from etmpc_gym.robots import load_robot

    settings = MPCSettings(tightening="feedback", feedback_input_fraction=(1.0, 0.3), horizon=6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        tube = RobustNMPC(load_robot("two_link"), settings, disturbance_bound=0.01)
    u_lower, u_upper = tube.input_bounds()
    assert np.all(u_lower >= tube.robot.u_min) and np.all(u_upper <= tube.robot.u_max)
    assert np.any(u_upper < tube.robot.u_max)  # strictly inside U: the case that matters
    check = CandidateCheck(tube)
    n, nu, nx = 6, tube.robot.nu, tube.robot.nx
    x = tube.cost.x_goal.copy()
    U = np.tile(tube.robot.u_max, (n, 1))  # the plan's reference at U's corner, outside U_R
    X = np.tile(x, (n, 1))
    result = check(x, U, X, np.zeros((n, nu, nx)))
    states = result.states
    for i in range(n):  # the simulation applied the inputs clipped into the OCP's box of each stage
        u = np.minimum(np.maximum(U[i], u_lower[i]), u_upper[i])
        np.testing.assert_allclose(states[i + 1], np.asarray(tube.F(states[i], u)).ravel(), atol=1e-12)


def test_a_feasible_plan_needs_its_inputs_inside_the_ocps_boxes_unclipped(monkeypatch) -> None:
    # `feasible_plan` is the candidate as a point of the OCP: an input the simulation clipped into its box
    # makes the candidate no plan of the OCP, even where the clipped candidate is feasible.
    import warnings

    from etmpc_gym.errors import GuaranteeWarning
    from etmpc_gym.mpc.settings import MPCSettings
    from etmpc_gym.robots import load_robot

    settings = MPCSettings(tightening="feedback", feedback_input_fraction=(1.0, 0.3), horizon=6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        tube = RobustNMPC(load_robot("two_link"), settings, disturbance_bound=0.01)
    n, nu, nx = 6, tube.robot.nu, tube.robot.nx
    x, u_goal = tube.cost.x_goal.copy(), tube.cost.u_goal
    U, X, K = np.tile(u_goal, (n, 1)), np.tile(x, (n, 1)), np.zeros((n, nu, nx))
    states, inputs, cost = CandidateCheck(tube).feasible_plan(x, U, X, K)  # the goal's equilibrium
    np.testing.assert_allclose(states, np.tile(x, (n + 1, 1)), atol=1e-9)
    np.testing.assert_array_equal(inputs, U)
    # An OCP whose last input box ends just below the goal's input (the check and its input test read
    # the same boxes): the clipped candidate barely moves and stays feasible, the unclipped one is out.
    lower, upper = tube.input_bounds()
    upper = upper.copy()
    upper[-1, 0] = u_goal[0] - 1e-4
    monkeypatch.setattr(tube, "input_bounds", lambda: (lower, upper))
    check = CandidateCheck(tube)
    assert check(x, U, X, K).feasible
    assert check.feasible_plan(x, U, X, K) is None
    inside = U.copy()
    inside[-1, 0] = upper[-1, 0]
    states, inputs, _ = check.feasible_plan(x, inside, X, K)
    np.testing.assert_array_equal(inputs, inside)
