"""A goal switch under the feedback tube keeps the tube's terminal conditions, or says it does not."""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from etmpc_gym.envs.reach import ReachEnv
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.tube_goal_check import GoalCheck, check_goal_terminal
from etmpc_gym.trigger.reach import ReachTriggerEnv


@functools.cache
def _env() -> tuple[ReachEnv, ReachTriggerEnv]:
    task = ReachEnv("two_link", disturbance="uniform", disturbance_bound=0.01, goal_period=0.5)
    s = MPCSettings(tightening="feedback", horizon=8, disturbance_bound=0.01, constants_samples=200)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return task, ReachTriggerEnv(env=task, mpc_settings=s)


def _check(mpc, terminal) -> GoalCheck:
    band = getattr(mpc._nominal_terminal, "input_band", None)
    half = None if band is None else band.half_width
    radii = (mpc.state_radii[-1], mpc.input_radii[-1])
    return check_goal_terminal(terminal, mpc.problem, mpc.ancillary, half, *radii, 0.01, mpc.settings.horizon)


def _boundary_inside(mpc, terminal, rng: np.random.Generator, samples: int = 400) -> bool:
    """Sampled points of `Phi`'s boundary, and `h` there, inside the tube's tightened region."""
    anc = mpc.ancillary
    z = rng.standard_normal((samples, terminal.P.shape[0]))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    L = np.linalg.cholesky(np.linalg.inv(terminal.P))
    dx = np.sqrt(terminal.alpha) * z @ L.T
    x = terminal.x_goal + dx
    u = terminal.u_goal + dx @ np.asarray(terminal.K).T
    r_x, r_u = mpc.state_radii[-1], mpc.input_radii[-1]
    u_lo, u_hi = anc.u_lo, anc.u_hi
    band = getattr(terminal, "input_band", None)
    if band is not None:
        half = np.asarray(band.half_width) / 2
        u_lo, u_hi = np.maximum(u_lo, terminal.u_goal - half), np.minimum(u_hi, terminal.u_goal + half)
    tol = 1e-9
    return bool(
        np.all(x >= anc.x_lo + r_x - tol)
        and np.all(x <= anc.x_hi - r_x + tol)
        and np.all(u >= u_lo + r_u - tol)
        and np.all(u <= u_hi - r_u + tol)
    )


def test_the_designs_own_goal_meets_the_check_with_the_designs_own_terminal_bound() -> None:
    _, env = _env()
    mpc = env.mpc
    check = _check(mpc, mpc._nominal_terminal)
    assert check.box_room == pytest.approx(1.0, abs=1e-6) or check.box_room > 1.0
    assert check.terminal_bound == pytest.approx(mpc._design.robust_bound_terminal, rel=1e-9)
    assert check.covered and check.reason() == ""


def test_every_sampled_goal_is_covered_after_set_goal_and_its_set_lies_in_the_tube_region() -> None:
    task, env = _env()
    mpc, rng = env.mpc, np.random.default_rng(0)
    shrunk = 0
    for seed in range(4):
        env.reset(seed=seed)
        for _ in range(30):
            _, _, _, _, info = env.step(0)
            if info["goal_switched"] or _ == 0:
                raw = _check(mpc, mpc.goal_design(task.task.goal, mpc.gravity(task.task.goal[:2])))
                shrunk += raw.box_room < 1
                assert mpc.goal_covered, _check(mpc, mpc.terminal).reason()
                assert _boundary_inside(mpc, mpc.terminal, rng)
    assert shrunk >= 1  # the goal design alone leaves the tube's region at some goals: the check bites


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fraction=st.lists(st.floats(0.0, 1.0), min_size=2, max_size=2))
def test_any_goal_of_the_tube_region_gets_a_terminal_set_inside_it_or_is_reported(fraction) -> None:
    _, env = _env()
    mpc = env.mpc
    anc = mpc.ancillary
    lo, hi = anc.x_lo[:2] + mpc.state_radii[-1][:2], anc.x_hi[:2] - mpc.state_radii[-1][:2]
    q = lo + np.asarray(fraction) * (hi - lo)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", GuaranteeWarning)
        try:
            mpc.set_goal(np.r_[q, 0.0, 0.0])
        except ValueError:
            return  # a goal outside the robot's tightened box is refused by name
    if mpc.goal_covered:
        assert _boundary_inside(mpc, mpc.terminal, np.random.default_rng(1))
    else:
        assert any("does not hold at this goal" in str(w.message) for w in caught)


def test_a_goal_outside_the_tube_region_is_reported() -> None:
    _, env = _env()
    mpc = env.mpc
    q = mpc.ancillary.x_hi[:2] - 1e-3  # inside X, at the edge of X_R: its terminal set cannot fit
    with pytest.warns(GuaranteeWarning, match="does not hold at this goal"):
        mpc.set_goal(np.r_[q, 0.0, 0.0])
    assert not mpc.goal_covered
    env.reset(seed=0)  # a sampled goal again
    assert mpc.goal_covered
