"""Dual mode and the cost check while tracking: the trigger environment with the moving terminal set."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.reach import ReachTriggerEnv

SETTINGS = MPCSettings(horizon=10, tightening="lipschitz")


def _env(**kwargs) -> ReachTriggerEnv:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # the Lipschitz radii's cap and robust bound
        return ReachTriggerEnv("two_link", task="track", report_timing=False, mpc_settings=SETTINGS, **kwargs)


@pytest.fixture(scope="module")
def dual():
    return _env(
        dual_mode=True, cost_check=True, hold="feedback", disturbance="uniform", disturbance_bound=0.01
    )


def _run(env: ReachTriggerEnv, seed: int, steps: int, action: int = 0) -> list:
    obs, info = env.reset(seed=seed)
    record = [obs]
    for _ in range(steps):
        obs, reward, _, _, info = env.step(action)
        record.append((obs, reward, info["hold_source"], info["solved"], info["distance"]))
    return record


def test_dual_mode_tracks_with_the_local_controller_inside_the_moving_set(dual) -> None:
    assert dual.track_terminal == "moving"
    record = _run(dual, 0, 60)
    assert dual.track_certificate == "falsified"
    s = dual.obs_slices
    assert dual.dual_mode_invariant and dual.invariance_bound > 0.01
    sources = [r[2] for r in record[1:]]
    # The episode starts on the reference, inside Phi_0: the local controller tracks and, the disturbance
    # being within the moving set's invariance bound, the state never leaves it: no solve at all.
    assert set(sources) == {"local"} and not any(r[3] for r in record[1:])
    assert all(r[0][s["in_terminal_set"]] == 1.0 for r in record[1:])
    assert max(r[4] for r in record[1:]) < 0.05
    moving, k = dual.moving_terminal, dual._moving_index
    assert k == 60 and moving.V(k, dual.measured_state) <= moving.alpha


def test_dual_mode_on_track_is_deterministic(dual) -> None:
    first, second = _run(dual, 3, 25), _run(dual, 3, 25)
    np.testing.assert_array_equal(first[0], second[0])
    for a, b in zip(first[1:], second[1:]):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]


def test_dual_mode_solves_after_a_kick_out_of_the_moving_set(dual) -> None:
    dual.reset(seed=1)
    dual.step(0)
    kicked = dual.measured_state.copy()
    kicked[2:] += 2.0  # far out of Phi: the next step must solve
    dual._x, dual._x_values = kicked, kicked.tolist()
    dual._in_phi = dual.in_terminal_set(kicked)
    dual.reach_env.plant.state = kicked
    assert not dual._in_phi and dual.must_solve
    _, _, _, _, info = dual.step(0)
    assert info["solved"] and info["forced"]


def test_the_tracking_candidate_is_feasible_and_its_cost_decreases() -> None:
    # Nominal, a solve every step: one step after each solve the candidate (the plan's rest, then the
    # local controller of index k + N) is feasible for the OCP of the moving set, and its cost is at most
    # J* minus the stage cost paid, plus the exact offset of the stage cost about the task's reference.
    env = _env(cost_check=True)
    assert env.track_terminal == "moving"
    s = env.obs_slices
    env.reset(seed=2)
    moving, n = env.moving_terminal, env.horizon
    checked = 0
    for k in range(40):
        obs, _, _, _, info = env.step(1)
        assert info["solved"] and not info["solve_failed"]
        assert moving.certified(k + n) and env.mpc.terminal_level == moving.alpha_v
        feasible, candidate = obs[s["candidate_feasible"]], obs[s["cost_candidate"]]
        plan, paid = obs[s["cost_plan"]], obs[s["cost_since_solve"]]
        assert feasible == 1.0
        assert candidate <= plan - paid + moving.cost_offset(k + n) + 1e-7 * plan
        checked += 1
    assert checked == 40


@pytest.mark.parametrize("dual_mode", [False, True])
def test_the_moving_check_decides_as_the_candidate_of_the_indices_it_passes(dual_mode: bool) -> None:
    # The check laid out once per plan (`CandidateInputs`) against the references of every step from
    # scratch: the rest of the plan, then the local controller of each index the candidate reaches.
    from etmpc_gym.trigger.cost_check import candidate_references

    env = _env(
        cost_check=True, dual_mode=dual_mode, hold="feedback", disturbance="uniform", disturbance_bound=0.01
    )
    env.reset(seed=5)
    n, plans = env.horizon, 0
    for k in range(30):
        obs, _, _, _, _ = env.step(1 if k % 4 == 0 else 0)
        local = (env.dual_mode and env._in_phi) or env._plan is None or env._age >= n
        m = n if local else env._age
        plan = None if local else (env._plan.u, np.asarray(env._xhat), env._gains)
        centres, inputs, gains = env.moving_terminal.window(env._moving_index, n)
        result = env.candidate(env._x, *candidate_references(plan, m, inputs, centres, gains))
        assert result.cost == pytest.approx(env._check[1], rel=1e-12)
        assert float(result.feasible) == env._check[0]
        plans += plan is not None
    assert plans > 0 or dual_mode  # the plan's rest, then the local controllers (without dual mode)


def test_the_default_tracking_terminal_is_unchanged_without_a_certified_trigger() -> None:
    env = _env()
    assert env.track_terminal == "cost" and env.moving_terminal is None
    env.reset(seed=0)
    assert env.mpc.terminal_level == np.inf  # the terminal cost only, as before
    pinned = _env(cost_check=True, track_terminal="cost")
    assert pinned.track_terminal == "cost" and pinned.moving_terminal is None
