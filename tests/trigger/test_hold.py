"""Hold laws, dual mode and the certified cost check of the trigger environments."""

from __future__ import annotations

import dataclasses
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import etmpc_gym  # noqa: F401
from agents import EventTriggeredMPC, PeriodicMPC
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.local_control import invariance_bound
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.env import HOLD, RECOMPUTE

SMALL = MPCSettings(horizon=15)
# Under a visible disturbance the tightened OCP of this short horizon is infeasible from the start.
UNTIGHTENED = MPCSettings(horizon=15, robust=False)


def _make(settings: MPCSettings = SMALL, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=settings, report_timing=False, **kwargs
        )


def _states(env, actions, seed=0):
    env.reset(seed=seed)
    return [env.step(a)[0][env.unwrapped.obs_slices["x"]] for a in actions]


def test_feedback_hold_with_zero_gains_is_the_open_loop_hold() -> None:
    # The untightened OCP, so that the solves succeed and the holds follow a plan.
    kwargs = {"disturbance": "uniform", "disturbance_bound": 0.01, "settings": UNTIGHTENED}
    open_loop = _make(**kwargs)
    feedback = _make(hold="feedback", **kwargs)
    analyse = feedback.unwrapped.analyzer.analyse

    def zero_gains(x, u, feedback=False):  # the actions are given: the rules' bounds do not matter here
        bounds = analyse(x, u, feedback=feedback)
        return dataclasses.replace(bounds, gains=np.zeros_like(bounds.gains))

    feedback.unwrapped.analyzer.analyse = zero_gains
    actions = [1] + [HOLD] * 10
    np.testing.assert_array_equal(_states(open_loop, actions), _states(feedback, actions))
    with_gains = _make(hold="feedback", **kwargs)
    assert not np.array_equal(_states(open_loop, actions), _states(with_gains, actions))


def test_feedback_hold_tracks_the_plan_closer_than_open_loop() -> None:
    kwargs = {"disturbance": "uniform", "disturbance_bound": 0.01, "settings": UNTIGHTENED}
    errors = {}
    for hold in ("open_loop", "feedback"):
        env = _make(hold=hold, **kwargs)
        env.reset(seed=3)
        errors[hold] = [env.step(a)[4]["prediction_error"] for a in [1] + [HOLD] * 14]
    assert errors["feedback"][-1] < errors["open_loop"][-1]


def test_invariance_bound_matches_the_formula_and_beats_the_lipschitz_one() -> None:
    P = np.diag([4.0, 1.0])
    bound = invariance_bound(P, 1.0, 0.25, [1])
    assert math.isclose(bound, (1 - 0.5) / 1.0)
    lipschitz = (1.0 - 0.25) / (2 * math.sqrt(1.0 * 4.0))
    assert invariance_bound(P, 1.0, 0.25, [0, 1]) >= lipschitz


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000))
def test_dual_mode_stays_in_phi_below_the_invariance_bound(seed) -> None:
    probe = _make(dual_mode=True)
    bound = probe.unwrapped.invariance_bound
    env = _make(dual_mode=True, disturbance="uniform", disturbance_bound=0.99 * bound)
    base = env.unwrapped
    terminal = base.mpc.terminal
    rng = np.random.default_rng(seed)
    z = rng.standard_normal(base.nx)
    z *= rng.uniform() ** (1 / base.nx) / np.linalg.norm(z)
    w, v = np.linalg.eigh(terminal.P)
    start = terminal.x_goal + (v / np.sqrt(w)) @ v.T @ z * math.sqrt(terminal.alpha)
    obs, _ = env.reset(seed=seed, options={"state": start})
    assert obs[base.obs_slices["in_terminal_set"]] == 1.0
    for _ in range(40):
        obs, _, _, _, info = env.step(HOLD)
        assert info["hold_source"] == "local" and not info["solved"]
        assert obs[base.obs_slices["in_terminal_set"]] == 1.0


def test_dual_mode_warns_above_the_invariance_bound() -> None:
    with pytest.warns(GuaranteeWarning, match="robustly invariant"):
        env = gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0",
            mpc_settings=MPCSettings(horizon=15, robust=False),
            dual_mode=True,
            disturbance="uniform",
            disturbance_bound=1.0,
        )
    env.reset(seed=0)
    assert env.step(1)[4]["dual_mode_invariant"] is False


def test_candidate_check_matches_a_hand_simulation() -> None:
    env = _make(cost_check=True)
    base = env.unwrapped
    mpc = base.mpc
    env.reset(seed=0)
    obs = env.step(1)[0]
    s = base.obs_slices
    # The candidate from x_1: inputs u*_1 .. u*_{N-1}, then h for one step.
    x, total, plan = obs[s["x"]].copy(), 0.0, base._plan
    for i in range(1, plan.horizon):
        total += mpc.cost(x, plan.u[i])
        x = np.asarray(mpc.F(x, plan.u[i])).ravel()
    u = mpc.local_control(x)
    total += mpc.cost(x, u)
    x = np.asarray(mpc.F(x, u)).ravel()
    total += mpc.terminal.V(x)
    assert math.isclose(obs[s["cost_candidate"]], total, rel_tol=1e-9)
    assert obs[s["candidate_feasible"]] == 1.0
    assert math.isclose(obs[s["cost_plan"]], plan.cost, rel_tol=1e-12)
    # nominal: Jbar = J* - L(x_0, u_0) - V(x_N) + L(x_N, h) + V(F(x_N, h)) <= J* - L(x_0, u_0)
    assert obs[s["cost_candidate"]] <= plan.cost - obs[s["cost_since_solve"]] + 1e-9


def test_candidate_leaving_the_tightened_sets_is_infeasible() -> None:
    env = _make(cost_check=True)
    base = env.unwrapped
    env.reset(seed=0)
    env.step(1)
    n = base.horizon
    lower, upper = base.mpc.state_bounds()
    far = upper[1] + 0.5  # a state outside X
    result = base.candidate(
        far, base._plan.u, np.tile(far, (n, 1)), np.zeros((n, base.mpc.robot.nu, base.nx))
    )
    assert not result.feasible


def test_cost_rule_saves_solves_at_equal_cost_under_disturbance() -> None:
    kwargs = {"disturbance": "uniform", "disturbance_bound": 0.01, "solve_penalty": 0.0}
    env = _make(UNTIGHTENED, cost_check=True, hold="feedback", dual_mode=True, **kwargs)
    periodic = _make(UNTIGHTENED, **kwargs)
    costs, solves = {}, {}
    for name, e, agent in (
        ("cost", env, EventTriggeredMPC(env, "cost", sigma=2.0, level=0.1)),
        ("periodic", periodic, PeriodicMPC(periodic)),
    ):
        obs, _ = e.reset(seed=0)
        total, count = 0.0, 0
        for _ in range(80):
            obs, reward, _, _, info = e.step(agent.predict(obs)[0])
            total -= reward
            count += info["solved"]
            assert info["constraint_violation"] < 1e-2  # the untightened OCP grazes X
        costs[name], solves[name] = total, count
    assert solves["cost"] < 0.5 * solves["periodic"]
    assert costs["cost"] <= 1.01 * costs["periodic"]


def test_cost_rule_needs_the_check_and_validates_its_arguments() -> None:
    env = _make()
    with pytest.raises(ValueError, match="cost_check=True"):
        EventTriggeredMPC(env, "cost", 0.5)
    checked = _make(cost_check=True)
    with pytest.raises(ValueError, match="level"):
        EventTriggeredMPC(checked, "cost", 0.5, level=-1.0)
    assert EventTriggeredMPC(checked, "cost", 2.0).sigma == 2.0
    with pytest.raises(ValueError, match="sigma"):
        EventTriggeredMPC(env, "discrete", 2.0)


def test_bad_trigger_keywords() -> None:
    for kwargs, match in (
        ({"hold": "sideways"}, "hold must be one of"),
        ({"rule_constants": "galaxy"}, "rule_constants must be one of"),
        ({"curvature_factor": 0.5}, "curvature_factor"),
    ):
        with pytest.raises(ValueError, match=match):
            _make(**kwargs)


def test_dual_mode_takeover_makes_the_local_candidate_the_reference_cost() -> None:
    """When h takes over inside Phi, its candidate's cost at that step replaces J* (not 0)."""
    env = _make(
        disturbance="uniform", disturbance_bound=0.01, hold="feedback", dual_mode=True, cost_check=True
    )
    s = env.unwrapped.obs_slices
    obs, _ = env.reset(seed=0, options={"state": env.unwrapped.mpc.cost.x_goal + 0.01})
    obs, *_, info = env.step(RECOMPUTE)
    assert obs[s["in_terminal_set"]] == 1.0 and obs[s["cost_plan"]] == env.unwrapped._plan.cost
    candidate = float(obs[s["cost_candidate"]])
    obs, *_, info = env.step(HOLD)
    assert info["hold_source"] == "local"
    assert obs[s["cost_plan"]] == candidate > 0  # the reference carries on along h
    assert obs[s["cost_since_solve"]] > 0  # the stage cost of the local step
