"""Plan-local bounds (`etmpc_gym.trigger.plan_bounds`): the costate, the curvature, the Riccati gains and the
corrected (19), against the global bounds."""

from __future__ import annotations

import math
import warnings

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import etmpc_gym  # noqa: F401
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.bounds import GlobalBounds
from etmpc_gym.trigger.plan_bounds import PlanAnalyzer


@pytest.fixture(scope="module")
def setup():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(horizon=15))
    mpc = env.unwrapped.mpc
    analyzer = env.unwrapped.analyzer
    x = ca.MX.sym("x", mpc.robot.nx)
    u = ca.MX.sym("u", mpc.robot.nu)
    jac = ca.Function("step_jacobians", [x, u], [ca.jacobian(mpc.F(x, u), x), ca.jacobian(mpc.F(x, u), u)])
    return mpc, analyzer, jac


def _plan(mpc, rng):
    start = mpc.cost.x_goal + rng.uniform(-1, 1, mpc.robot.nx) * np.array([0.8, 0.8, 0.5, 0.5])
    mpc.reset()
    plan = mpc.solve(start)
    assert plan.success
    return plan


def _tail_cost(mpc, plan, m, x0, gains=None):
    """The plan's tail cost from plan index `m` and state `x0`: open loop, or under `u* + K (x - xhat)`."""
    x, total = x0, 0.0
    for i in range(m, plan.horizon):
        u = plan.u[i] if gains is None else plan.u[i] + gains[i] @ (x - plan.x[i])
        total += mpc.cost(x, u)
        x = np.asarray(mpc.F(x, u)).ravel()
    return total + mpc.terminal.V(x)


def test_costate_curvature_and_gains_match_a_numpy_pass(setup) -> None:
    mpc, analyzer, jac = setup
    plan = _plan(mpc, np.random.default_rng(0))
    bounds = analyzer.analyse(plan.x, plan.u)
    Q, R, P, goal = mpc.cost.Q, mpc.cost.R, mpc.terminal.P, mpc.cost.x_goal
    n = plan.horizon
    lam, W, S = 2 * P @ (plan.x[n] - goal), 2 * P, P.copy()
    for i in range(n - 1, -1, -1):
        A, B = (np.array(m) for m in jac(plan.x[i], plan.u[i]))
        lam = 2 * Q @ (plan.x[i] - goal) + A.T @ lam
        W = 2 * Q + A.T @ W @ A
        K = -np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
        S = Q + A.T @ S @ (A + B @ K)
        assert math.isclose(bounds.sensitivity[i], np.linalg.norm(lam), rel_tol=1e-9)
        assert math.isclose(bounds.curvature[i], np.linalg.norm(W), rel_tol=1e-9)
        np.testing.assert_allclose(bounds.gains[i], K, rtol=1e-8, atol=1e-8)


def test_feedback_bounds_match_a_numpy_closed_loop_pass(setup) -> None:
    mpc, analyzer, jac = setup
    plan = _plan(mpc, np.random.default_rng(3))
    bounds = analyzer.analyse(plan.x, plan.u, feedback=True)
    assert bounds.feedback and not analyzer.analyse(plan.x, plan.u).feedback
    Q, R, P = mpc.cost.Q, mpc.cost.R, mpc.terminal.P
    goal, u_goal = mpc.cost.x_goal, mpc.cost.u_goal
    n = plan.horizon
    lam, W = 2 * P @ (plan.x[n] - goal), 2 * P
    for i in range(n - 1, -1, -1):
        A, B = (np.array(m) for m in jac(plan.x[i], plan.u[i]))
        K = bounds.gains[i]
        A_cl = A + B @ K
        lam = 2 * Q @ (plan.x[i] - goal) + K.T @ (2 * R @ (plan.u[i] - u_goal)) + A_cl.T @ lam
        W = 2 * (Q + K.T @ R @ K) + A_cl.T @ W @ A_cl
        assert math.isclose(bounds.sensitivity[i], np.linalg.norm(lam), rel_tol=1e-9)
        assert math.isclose(bounds.curvature[i], np.linalg.norm(W), rel_tol=1e-9)
        assert math.isclose(bounds.A_norm[i], np.linalg.norm(A_cl), rel_tol=1e-9)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), m=st.integers(1, 14), e=st.floats(1e-4, 0.05))
def test_feedback_bound_bounds_the_change_of_the_candidate_cost(setup, seed, m, e) -> None:
    """Under the feedback hold (unsaturated), |Jbar_m(xhat_m + delta) - J_m(xhat_m)| <= L_Z(m, e) e."""
    mpc, analyzer, _ = setup
    rng = np.random.default_rng(seed)
    plan = _plan(mpc, rng)
    bounds = analyzer.analyse(plan.x, plan.u, feedback=True)
    delta = rng.standard_normal(mpc.robot.nx)
    delta *= e / np.linalg.norm(delta)

    # the feedback law without clipping: the linearisation the bound is about
    change = abs(
        _tail_cost(mpc, plan, m, plan.x[m] + delta, bounds.gains)
        - _tail_cost(mpc, plan, m, plan.x[m], bounds.gains)
    )
    assert change <= bounds.tail_cost_change(m, e)


def test_time_invariant_riccati_converges_to_the_dare(setup) -> None:
    """At the goal the plan is constant: the backward Riccati pass approaches the DARE's LQR gain."""
    scipy_linalg = pytest.importorskip("scipy.linalg")
    mpc, _, jac = setup
    goal, u_goal = mpc.cost.x_goal, mpc.cost.u_goal
    n = 200
    analyzer = PlanAnalyzer(
        mpc.f, mpc.settings.dt, n, mpc.cost.Q, mpc.cost.R, mpc.terminal.P, goal, compile=False
    )
    bounds = analyzer.analyse(np.tile(goal, (n + 1, 1)), np.tile(u_goal, (n, 1)))
    A, B = (np.array(m) for m in jac(goal, u_goal))
    P = scipy_linalg.solve_discrete_are(A, B, mpc.cost.Q, mpc.cost.R)
    K = -np.linalg.solve(mpc.cost.R + B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(bounds.gains[0], K, rtol=1e-6, atol=1e-6)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), m=st.integers(1, 14), e=st.floats(1e-4, 0.05))
def test_plan_bound_bounds_the_real_change_of_the_tail_cost(setup, seed, m, e) -> None:
    """For random plans and errors, |J_m(xhat_m + delta) - J_m(xhat_m)| <= L_Z(m, e) e."""
    mpc, analyzer, _ = setup
    rng = np.random.default_rng(seed)
    plan = _plan(mpc, rng)
    bounds = analyzer.analyse(plan.x, plan.u)
    delta = rng.standard_normal(mpc.robot.nx)
    delta *= e / np.linalg.norm(delta)

    change = abs(_tail_cost(mpc, plan, m, plan.x[m] + delta) - _tail_cost(mpc, plan, m, plan.x[m]))
    assert change <= bounds.tail_cost_change(m, e)
    # and the plan bound is far below the paper's constant over X x U
    assert bounds.L_Z(m, e) < mpc.constants.L_Z(m - 1, plan.horizon)


def test_corrected_rule_19_is_zero_at_zero_error_and_grows_with_it(setup) -> None:
    mpc, analyzer, _ = setup
    glob = GlobalBounds(mpc.constants, 15, mpc.settings.dt, "box")
    plan = _plan(mpc, np.random.default_rng(1))
    local = analyzer.analyse(plan.x, plan.u)
    for b in (glob, local):
        assert b.continuous_lhs(0.01, 0.0, plan.x[0]) == 0.0
        assert 0 < b.continuous_lhs(0.3, 1e-3, plan.x[6]) < b.continuous_lhs(0.3, 2e-3, plan.x[6])
    # Gronwall's form with the global constants, by hand
    c, s = mpc.constants, 15 * mpc.settings.dt - 0.3
    L_E = c.L_E if math.isfinite(c.L_E) else c.L_V  # discrete terminal ingredients: L_V
    by_hand = (c.L_F * math.expm1(c.L_f * s) / c.L_f + L_E * math.exp(c.L_f * s)) * 1e-3
    assert math.isclose(glob.continuous_lhs(0.3, 1e-3, plan.x[6]), by_hand, rel_tol=1e-12)


def test_corrected_rule_19_at_a_control_instant_is_the_sampled_tail_bound(setup) -> None:
    """At `t = m dt` nothing is left to grow: `dt L_Z(m) e`, and just before it the general form."""
    mpc, analyzer, _ = setup
    plan = _plan(mpc, np.random.default_rng(2))
    bounds = analyzer.analyse(plan.x, plan.u)
    dt, e = mpc.settings.dt, 1e-3
    for m in range(1, plan.horizon + 1):
        at = bounds.continuous_lhs(m * dt, e, plan.x[m])
        assert at == dt * bounds.tail_cost_change(m, e)
        before = bounds.continuous_lhs(m * dt - 0.25 * dt, e, plan.x[m])
        assert before >= dt * bounds.tail_cost_change(m, e)  # the error grows to the instant, never shrinks
    assert bounds.L_Z(3, e) == float(bounds.sensitivity[3] + 0.5 * 2.0 * bounds.curvature[3] * e)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    m=st.integers(1, 15),
    e=st.one_of(st.floats(-1.0, 10.0), st.just(0.0), st.just(math.inf), st.just(math.nan)),
)
def test_sampled_lhs_is_the_corrected_rule_19_at_the_control_instant(setup, m: int, e: float) -> None:
    """The rules' shortcut for (19) sampled at `m dt` equals the general form there, bitwise."""
    mpc, analyzer, _ = setup
    plan = _plan(mpc, np.random.default_rng(4))
    dt = mpc.settings.dt
    for bounds in (analyzer.analyse(plan.x, plan.u), GlobalBounds(mpc.constants, 15, dt, "box")):
        general = bounds.continuous_lhs(m * dt, e, plan.x[m])
        sampled = bounds.sampled_lhs(m, e)
        assert sampled == general or (math.isnan(general) and math.isnan(sampled))


def test_bounds_of_a_plan_do_not_change_under_the_next_analysis(setup) -> None:
    """Each `PlanBounds` owns its arrays: the analyzer's output buffers are reused by the next plan."""
    mpc, analyzer, _ = setup
    first_plan = _plan(mpc, np.random.default_rng(5))
    first = analyzer.analyse(first_plan.x, first_plan.u)
    saved = {name: getattr(first, name).copy() for name in ("sensitivity", "curvature", "gains", "A_norm")}
    second_plan = _plan(mpc, np.random.default_rng(6))
    second = analyzer.analyse(second_plan.x, second_plan.u)
    assert not np.array_equal(second.gains, saved["gains"])
    for name, values in saved.items():
        np.testing.assert_array_equal(getattr(first, name), values)


def test_curvature_factor_is_validated(setup) -> None:
    mpc = setup[0]
    with pytest.raises(ValueError, match="curvature_factor"):
        PlanAnalyzer(mpc.f, 0.05, 3, mpc.cost.Q, mpc.cost.R, mpc.terminal.P, mpc.cost.x_goal, 0.5)


def test_both_codes_of_the_step_jacobians_give_the_same_bounds(setup, monkeypatch) -> None:
    import etmpc_gym.trigger.plan_bounds as plan_bounds

    mpc, analyzer, _ = setup
    assert mpc.robot.nx <= plan_bounds.SCALAR_JACOBIAN_MAX_NX  # the 2-link arm gets scalar code
    plan = _plan(mpc, np.random.default_rng(7))
    monkeypatch.setattr(plan_bounds, "SCALAR_JACOBIAN_MAX_NX", 0)  # the larger arms' stage linearisation
    compact = PlanAnalyzer(
        mpc.f,
        mpc.settings.dt,
        plan.horizon,
        mpc.cost.Q,
        mpc.cost.R,
        mpc.terminal.P,
        mpc.cost.x_goal,
        compile=False,
        u_goal=mpc.cost.u_goal,
    )
    for feedback in (False, True):
        a, b = analyzer.analyse(plan.x, plan.u, feedback), compact.analyse(plan.x, plan.u, feedback)
        for name in ("sensitivity", "curvature", "A_norm", "grad_stage", "gains"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-9, atol=1e-12)


def test_the_analysis_compiled_with_other_flags_gives_the_same_bounds(setup) -> None:
    """The trigger environments compile it with `linearisation_flags`; a flag the compiler refuses
    falls back to `-O1`, and every build gives the same bounds to round-off."""
    mpc, analyzer, _ = setup
    plan = _plan(mpc, np.random.default_rng(8))
    args = (mpc.f, mpc.settings.dt, plan.horizon, mpc.cost.Q, mpc.cost.R, mpc.terminal.P, mpc.cost.x_goal)
    for flags in (("-O1",), ("-O1", "-fno-such-flag-here")):
        other = PlanAnalyzer(*args, u_goal=mpc.cost.u_goal, flags=flags)
        a, b = analyzer.analyse(plan.x, plan.u, True), other.analyse(plan.x, plan.u, True)
        for name in ("sensitivity", "curvature", "A_norm", "grad_stage", "gains"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-14)
