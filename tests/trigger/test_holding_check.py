"""The trigger environment's certified cost check against the way it was computed before: references laid
out at every step (`candidate_references`), the check's states copied and tested in numpy.

Same seed and same agent: the observations, rewards and infos agree to 1e-12 and the decisions are equal.
"""

from __future__ import annotations

import itertools
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401
from agents import EventTriggeredMPC
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.cost_check import candidate_references
from etmpc_gym.trigger.hold import HoldPolicy

UNTIGHTENED = MPCSettings(horizon=15, robust=False)


def _reference_update_check(env) -> None:
    """`PlanFollowing._update_check` as it was: fresh references every step, the verdict in numpy."""
    n, mpc = env.horizon, env.mpc
    local = (env.dual_mode and env._in_phi) or env._plan is None or env._age >= n
    m = n if local else env._age
    plan = None if local else (env._plan.u, np.asarray(env._xhat), env._gains)
    x_goal, u_goal = env._local_reference()
    gains = np.broadcast_to(mpc.terminal.K, (n, mpc.robot.nu, mpc.robot.nx))
    result = env.candidate(env._x, *candidate_references(plan, m, u_goal, x_goal, gains))
    states = result.states.copy()
    lower, upper = mpc.state_bounds()
    inner = states[1:]
    feasible = bool(
        np.all(np.isfinite(states))
        and np.all(inner >= lower[1:] - 1e-9)
        and np.all(inner <= upper[1:] + 1e-9)
    )
    if mpc.settings.parametric:  # the task and the level as the solver has them
        P, centre, level = mpc.terminal.P, mpc.parameter_goal, mpc.terminal_level
    else:
        P, centre, level = mpc.terminal.P, mpc.cost.x_goal, mpc.terminal.alpha_v
    if feasible and math.isfinite(level):
        d = states[-1] - centre
        feasible = float(d @ P @ d) <= level * (1 + 1e-9)
    env._check = (float(feasible), result.cost)


def _episode(env, steps: int = 45) -> list:
    agent = EventTriggeredMPC(env, "cost", sigma=2.0, level=0.1)
    obs, info = env.reset(seed=4)
    record = [(None, obs, 0.0, info)]
    for _ in range(steps):
        action = int(agent.predict(obs)[0])
        obs, reward, terminated, truncated, info = env.step(action)
        record.append((action, obs, reward, info))
        if terminated or truncated:
            break
    return record


def _assert_close(a, b, where: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _assert_close(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{where}[{i}]")
    elif isinstance(a, (np.ndarray, float, np.floating)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=where)
    else:
        assert a == b, where


@pytest.mark.parametrize(
    ("dual_mode", "hold", "bound"),
    list(itertools.product([False, True], ["open_loop", "feedback"], [0, 0.01])),
)
def test_the_check_decides_as_before(dual_mode, hold, bound) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0",
            mpc_settings=UNTIGHTENED,
            report_timing=False,
            cost_check=True,
            hold=hold,
            dual_mode=dual_mode,
            disturbance="uniform" if bound else "none",
            disturbance_bound=bound or None,
        )
    base = env.unwrapped
    now = _episode(env)
    base._update_check = lambda: _reference_update_check(base)
    before = _episode(env)
    assert [r[0] for r in now] == [r[0] for r in before]  # the same decisions
    assert 0 < sum(r[0] for r in now[1:]) < len(now) - 1  # some solves, some holds
    feasible = {float(np.ravel(r[1][base.obs_slices["candidate_feasible"]])[0]) for r in now}
    if bound:
        assert feasible == {0.0, 1.0}  # the disturbance makes some candidates infeasible
    for k, (a, b) in enumerate(zip(now, before)):
        _assert_close(a[1:], b[1:], f"step {k}")


@pytest.mark.parametrize("task", ["reach", "track"])
def test_the_check_on_a_moving_goal_decides_as_before(task: str) -> None:
    """Goal switches (a parametric NMPC: the task and level at runtime) and a reference per step.

    The reference takes the local controller's gain from the NMPC's terminal ingredients as they are at
    the step (`HoldPolicy.candidate`), as the dual-mode hold does.
    """
    from etmpc_gym.trigger.reach import ReachTriggerEnv

    # Tracking: the terminal cost of one LQR (`track_terminal="cost"`), whose gain the reference takes; the
    # moving set's per-index gains are checked in tests/trigger/test_tracking_terminal.py.
    kwargs = {"goal_period": 0.5} if task == "reach" else {"track_terminal": "cost"}
    env = ReachTriggerEnv("two_link", task=task, cost_check=True, report_timing=False, **kwargs)
    records = []
    for reference in (False, True):
        if reference:
            env._update_check = lambda: _reference_update_check(env)
        obs, info = env.reset(seed=2)
        record = [(obs, info)]
        for k in range(24):
            record.append(env.step(1 if k % 4 == 0 else 0))
        records.append(record)
    assert any(r[4].get("goal_switched") for r in records[0][1:]) or task == "track"
    for k, (a, b) in enumerate(zip(*records)):
        _assert_close(a, b, f"step {k}")


def test_the_layout_is_kept_while_the_plan_is(monkeypatch) -> None:
    """A new plan (other arrays) is laid out once; the same arrays are not laid out again."""
    from etmpc_gym.mpc import RobustNMPC
    from etmpc_gym.robots import load_robot
    from etmpc_gym.trigger.cost_check import CandidateInputs

    robot = load_robot("two_link")
    mpc = RobustNMPC(robot, MPCSettings(horizon=5))
    policy = HoldPolicy(mpc, robot, 0.05, "feedback")
    calls = []
    original = CandidateInputs.set_plan
    monkeypatch.setattr(
        CandidateInputs, "set_plan", lambda self, plan: calls.append(1) or original(self, plan)
    )
    rng = np.random.default_rng(0)
    n, nu, nx = 5, robot.nu, robot.nx
    plan = (rng.standard_normal((n, nu)), rng.standard_normal((n + 1, nx)), rng.standard_normal((n, nu, nx)))
    goal = (mpc.cost.x_goal, mpc.cost.u_goal)
    gains = np.broadcast_to(mpc.terminal.K, (n, nu, nx))
    for m in range(n + 1):
        window = [w.copy() for w in policy.candidate(plan, m, *goal)]
        U, X, K = candidate_references(plan, m, goal[1], goal[0], gains)
        for got, want in zip(window, (U.ravel(), X.ravel(), K.transpose(0, 2, 1).ravel())):
            np.testing.assert_array_equal(got, want)
    assert len(calls) == 1
    other = (plan[0] + 1.0, plan[1], plan[2])  # a new plan: its inputs are other arrays
    np.testing.assert_array_equal(policy.candidate(other, 0, *goal)[0], other[0].ravel())
    local = policy.candidate(None, 0, *goal)  # the local controller: no plan to lay out
    np.testing.assert_array_equal(local[0], np.tile(goal[1], n))
    assert len(calls) == 2


def test_the_local_controller_of_the_candidate_is_the_current_goals() -> None:
    """A parametric NMPC moved to another goal: the candidate's `h` has that goal's gain."""
    from etmpc_gym.mpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    robot = load_robot("two_link")
    mpc = RobustNMPC(robot, MPCSettings(horizon=5, parametric=True))
    policy = HoldPolicy(mpc, robot, 0.05, "feedback")
    before = mpc.terminal.K
    first = policy.candidate(None, 5, mpc.cost.x_goal, mpc.cost.u_goal)[2]
    np.testing.assert_array_equal(first, np.tile(before.T.ravel(), 5))
    terminal = mpc.set_goal([0.4, -0.3, 0.0, 0.0])
    assert not np.allclose(terminal.K, before)
    _, X, K = policy.candidate(None, 5, mpc.cost.x_goal, mpc.cost.u_goal)
    np.testing.assert_array_equal(K, np.tile(terminal.K.T.ravel(), 5))
    np.testing.assert_array_equal(X, np.tile([0.4, -0.3, 0.0, 0.0], 5))
