"""A failed solve under the feedback tube: the certified candidate, the retry at it, and what `info` says."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger import HOLD, RECOMPUTE, TriggerEnv
from etmpc_gym.trigger.cost_check import BOX_TOL
from etmpc_gym.trigger.phases import CANDIDATE_STATUS, SOLVE_FALLBACKS

KEYS = ("solved", "forced", "solve_failed", "recovered", "solve_fallback", "solver_status", "hold_source")


@pytest.fixture(scope="module")
def env() -> TriggerEnv:
    return TriggerEnv(
        "two_link",
        mpc_settings={"tightening": "feedback"},
        disturbance="uniform",
        disturbance_bound=0.02,
        report_timing=False,
    )


class FailingSolves:
    """Make the OCP's solves of an NMPC fail on demand, as the solver does: no plan, no warm start left.

    `solve` fails the step's solves (`shift >= 1`), `retry` the retries at a given start (`shift = 0`);
    the recovery problem is never failed. `calls` records the shifts of the solves.
    """

    def __init__(self, monkeypatch: pytest.MonkeyPatch, mpc) -> None:
        self.mpc, self.real = mpc, mpc.solve
        self.solve = self.retry = False
        self.calls: list[int] = []
        monkeypatch.setattr(mpc, "solve", self)

    def __call__(self, x, *, shift=1, warm_start=True, relaxed=False):
        plan = self.real(x, shift=shift, warm_start=warm_start, relaxed=relaxed)
        if relaxed:
            return plan
        self.calls.append(shift)
        if self.retry if shift == 0 else self.solve:
            self.mpc.reset()
            return dataclasses.replace(plan, success=False, status="Maximum_Iterations_Exceeded")
        return plan


def _row(info: dict) -> dict:
    return {key: info[key] for key in KEYS}


def _episode(env: TriggerEnv, failing: FailingSolves, retry_fails: bool) -> tuple[list, list, list]:
    """Solve, hold twice, a failed solve (its retry failing too if asked), then two steps: the record."""
    env.reset(seed=3)
    rows, inputs, states = [], [], []
    for k, action in enumerate((RECOMPUTE, HOLD, HOLD, RECOMPUTE, HOLD, HOLD)):
        failing.solve, failing.retry = k == 3, k == 3 and retry_fails
        info = env.step(action)[4]
        rows.append(_row(info))
        inputs.append(info["applied_input"])
        states.append(env.measured_state.copy())
    failing.solve = failing.retry = False
    return rows, inputs, states


def test_the_certified_candidate_replaces_a_failed_solve(env, monkeypatch) -> None:
    mpc, n = env.mpc, env.horizon
    assert mpc.tightening_used == "feedback" and env.max_hold >= 2
    failing = FailingSolves(monkeypatch, mpc)
    env.reset(seed=3)
    for action in (RECOMPUTE, HOLD, HOLD):
        assert not env.step(action)[4]["solve_failed"]
    old, xhat, gains, m = env.plan, env.plan_prediction, env._gains, env.plan_age
    x = env.measured_state.copy()
    failing.solve = failing.retry = True
    info = env.step(RECOMPUTE)[4]
    failing.solve = failing.retry = False
    assert failing.calls[-2:] == [m, 0]  # the step's solve, then the retry at the candidate
    assert _row(info) == {
        "solved": True,
        "forced": False,
        "solve_failed": True,  # the solver's verdict and status are reported as they were
        "recovered": False,
        "solve_fallback": "candidate",
        "solver_status": "Maximum_Iterations_Exceeded",
        "hold_source": "solve",
    }
    plan = env.plan
    assert plan.status == CANDIDATE_STATUS and not plan.success and info["plan_age"] == 1
    np.testing.assert_array_equal(plan.x[0], x)
    np.testing.assert_array_equal(info["applied_input"], plan.u[0])
    # The candidate of the proof: the old plan from its age m under the tube's feedback, then h.
    t = mpc.terminal
    for i in range(n):
        if m + i < n:
            expected = old.u[m + i] + gains[m + i] @ (plan.x[i] - xhat[m + i])
        else:
            expected = t.u_goal + t.K @ (plan.x[i] - t.x_goal)
        np.testing.assert_allclose(plan.u[i], expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(plan.x[i + 1], np.asarray(mpc.F(plan.x[i], plan.u[i])).ravel(), atol=1e-12)
    # ... feasible for the OCP itself: tightened states and inputs (not clipped), terminal set.
    x_lo, x_hi = mpc.state_bounds()
    u_lo, u_hi = mpc.input_bounds()
    assert np.all(plan.x[1:] >= x_lo[1:] - BOX_TOL) and np.all(plan.x[1:] <= x_hi[1:] + BOX_TOL)
    assert np.all(plan.u >= u_lo) and np.all(plan.u <= u_hi)
    assert float(t.V(plan.x[-1])) <= t.alpha_v * (1 + 1e-9)
    # The next step solves (forced), warm-started at the candidate, and succeeds.
    info = env.step(HOLD)[4]
    assert info["forced"] and info["solved"] and not info["solve_failed"]
    assert info["solve_fallback"] == "none" and env.plan.success


def test_a_retry_at_the_candidate_that_converges_is_adopted(env, monkeypatch) -> None:
    failing = FailingSolves(monkeypatch, env.mpc)
    rows, _, _ = _episode(env, failing, retry_fails=False)
    assert rows[3]["solve_failed"] and rows[3]["solve_fallback"] == "warm_retry"
    assert rows[3]["solver_status"] == "Maximum_Iterations_Exceeded" and rows[3]["hold_source"] == "solve"
    assert rows[4]["forced"] and not rows[4]["solve_failed"]
    assert all(row["solve_fallback"] == "none" for i, row in enumerate(rows) if i != 3), rows
    assert {row["solve_fallback"] for row in rows} <= set(SOLVE_FALLBACKS)


@pytest.mark.parametrize("retry_fails", [False, True])
def test_the_rescued_episode_is_deterministic(env, monkeypatch, retry_fails: bool) -> None:
    failing = FailingSolves(monkeypatch, env.mpc)
    first = _episode(env, failing, retry_fails)
    second = _episode(env, failing, retry_fails)
    assert first[0] == second[0]
    for a, b in zip(first[1] + first[2], second[1] + second[2]):
        np.testing.assert_array_equal(a, b)


def test_without_a_feasible_candidate_the_recovery_acts(env, monkeypatch) -> None:
    # At the start there is no plan: the candidate is the local controller from the start, which does not
    # reach the terminal set; nothing is left to hold, so the recovery problem is solved.
    failing = FailingSolves(monkeypatch, env.mpc)
    env.reset(seed=3)
    assert env.certified_candidate(env.measured_state) is None
    failing.solve = True
    info = env.step(RECOMPUTE)[4]
    assert failing.calls == [1]  # no retry
    assert info["solve_failed"] and info["recovered"] and info["solve_fallback"] == "relaxed"
    assert info["hold_source"] == "recovery"


def test_the_lipschitz_tightening_keeps_its_failed_solves(monkeypatch) -> None:
    env = TriggerEnv("two_link", mpc_settings=MPCSettings(horizon=15, robust=False), report_timing=False)
    assert env.mpc.tightening_used != "feedback"
    failing = FailingSolves(monkeypatch, env.mpc)
    env.reset(seed=0)
    env.step(RECOMPUTE)
    failing.solve = True
    info = env.step(RECOMPUTE)[4]
    assert failing.calls == [1, 1]
    assert info["solve_failed"] and info["solve_fallback"] == "none" and info["hold_source"] == "plan"
    with pytest.raises(ValueError, match="feedback tube"):
        env.certified_candidate(env.measured_state)
