"""The goal-conditioned trigger environment designs its tube over the goals its task draws."""

from __future__ import annotations

import warnings

import numpy as np

from etmpc_gym.envs.reach import ReachEnv
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.tube_goal_set import goal_region, sweep_region
from etmpc_gym.trigger.reach import ReachTriggerEnv


def _env(**settings: object) -> tuple[ReachEnv, ReachTriggerEnv]:
    task = ReachEnv("two_link", disturbance="uniform", disturbance_bound=0.01, goal_period=0.5, reach=0.3)
    s = MPCSettings(horizon=8, disturbance_bound=0.01, constants_samples=200, **settings)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return task, ReachTriggerEnv(env=task, mpc_settings=s)


def test_a_tube_on_a_reaching_task_covers_the_samplers_goals_and_draws_only_those_it_guarantees() -> None:
    task, env = _env(tightening="feedback")
    assert env.mpc.settings.feedback_goal_region == goal_region(task.sampler)
    assert env.mpc.tightening_used == "feedback"
    assert task.sampler.admissible is not None  # the guard of the design's guarantee is installed
    failed = switches = 0
    for seed in range(2):
        env.reset(seed=seed)
        assert task.sampler.admissible(task.task.goal)
        for _ in range(12):
            _, _, terminated, truncated, info = env.step(1)
            failed += bool(info["solve_failed"])
            switches += bool(info["goal_switched"])
            assert info["constraint_violation"] == 0
            assert not (terminated or truncated)
    assert failed == 0 and switches >= 2
    # same seed, same goals: the guard redraws from the episode's generator
    env.reset(seed=1)
    goal = np.array(task.task.goal)
    env.reset(seed=1)
    np.testing.assert_array_equal(task.task.goal, goal)


def test_the_lipschitz_tightening_and_a_given_region_are_left_as_they_are() -> None:
    task, env = _env()
    assert env.mpc.settings.feedback_goal_region is None and task.sampler.admissible is None
    region = goal_region(task.sampler)
    small = type(region)(region.low, region.high, travel=region.travel, samples=64)
    _, env = _env(tightening="feedback", feedback_goal_region=small)
    assert env.mpc.settings.feedback_goal_region == small


def _tracking_env() -> tuple[ReachEnv, ReachTriggerEnv]:
    task = ReachEnv("two_link", task="track", disturbance="uniform", disturbance_bound=0.01)
    s = MPCSettings(tightening="feedback", horizon=8, disturbance_bound=0.01, constants_samples=200)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return task, ReachTriggerEnv(env=task, mpc_settings=s)


def test_a_tube_while_tracking_is_designed_over_the_references_sweep_and_guards_it() -> None:
    task, env = _tracking_env()
    assert env.mpc.settings.feedback_goal_region == sweep_region(task.sampler)
    assert env.mpc.tightening_used == "feedback"
    guard = env.reference_guard
    assert guard is not None and task.sampler.admissible is guard
    nq = task.robot.nq
    low, high, speed, _ = task.sampler.sweep(0.0)
    anc = env.mpc.ancillary
    # the design region holds the sweep (no longer all of X), with the tube's radii inside it
    assert np.all(anc.x_lo[:nq] < low) and np.all(high < anc.x_hi[:nq])
    assert np.any(anc.x_lo[:nq] > task.robot.x_min[:nq]) or np.any(anc.x_hi[:nq] < task.robot.x_max[:nq])
    assert np.all(anc.x_hi[nq:] > speed)
    failed = 0
    for seed in range(2):
        env.reset(seed=seed)
        assert guard(task.task)
        for _ in range(15):
            _, _, _, _, info = env.step(1)
            failed += bool(info["solve_failed"])
            assert info["constraint_violation"] == 0
        assert env.reference_covered
    assert failed == 0


def test_a_reference_window_outside_the_guarantee_warns_once_per_episode() -> None:
    from etmpc_gym.mpc.tube_goal_set import ReferenceGuard

    task, env = _tracking_env()
    g = env.reference_guard
    env.reset(seed=0)
    x_ref = task.task.reference(task.robot, 0.0)[0]
    # a guard whose state box ends just above the reference's first state: a later window leaves it
    env.reference_guard = ReferenceGuard(
        g.x_lo, np.maximum(x_ref + 1e-6, g.x_lo + 1e-6), g.u_lo, g.u_hi, task.robot, g.dt
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(4):
            env.step(1)
    leaving = [w for w in caught if "leaves the region the feedback tube" in str(w.message)]
    assert len(leaving) == 1 and issubclass(leaving[0].category, GuaranteeWarning)
    assert not env.reference_covered
    env.reference_guard = g
    env.reset(seed=0)
    assert env.reference_covered


def test_a_goal_box_without_a_tube_says_what_to_shrink() -> None:
    task = ReachEnv("two_link", disturbance="uniform", disturbance_bound=0.2)
    s = MPCSettings(horizon=5, disturbance_bound=0.2, constants_samples=200, tightening="auto")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = ReachTriggerEnv(env=task, mpc_settings=s)
    assert env.mpc.tightening_used == "lipschitz"
    hints = [str(w.message) for w in caught if "goal box" in str(w.message)]
    assert len(hints) == 1 and "spread=0.8, reach=0.8 rad" in hints[0] and "smaller" in hints[0]
    assert all(issubclass(w.category, GuaranteeWarning) for w in caught if "goal box" in str(w.message))
