from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401
from agents import PeriodicMPC, RandomTrigger
from agents.evaluation import EpisodeLog, run_episode, summarize
from etmpc_gym.mpc.settings import MPCSettings


@pytest.fixture(scope="module")
def env():
    return gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(horizon=15))


class EveryOther:
    """Only `predict`, no `reset` and no base class: recompute at every other call."""

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        return self.calls % 2, state


def test_the_runner_accepts_any_object_with_predict(env) -> None:
    policy = EveryOther()
    log = run_episode(env, policy, seed=0, steps=6)
    assert policy.calls == 6 and len(log.distance) == 6
    # The first step always solves (forced); then the object's choice: solve on calls 1, 3, 5.
    assert log.solved == [True, False, True, False, True, False]
    assert log.forced[0] and not any(log.forced[1:])
    assert math.isfinite(log.initial_distance) and all(math.isfinite(d) for d in log.distance)
    with pytest.raises(TypeError, match="predict"):
        run_episode(env, object(), seed=0, steps=1)


def test_the_same_seed_gives_the_same_episode() -> None:
    env = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0",
        mpc_settings=MPCSettings(horizon=15, robust=False),
        disturbance="uniform",
        disturbance_bound=0.01,
    )
    first = run_episode(env, PeriodicMPC(env, 3), seed=4, steps=8).as_arrays()
    again = run_episode(env, PeriodicMPC(env, 3), seed=4, steps=8).as_arrays()
    other = run_episode(env, PeriodicMPC(env, 3), seed=5, steps=8).as_arrays()
    for key in ("distance", "solved", "stage_cost", "prediction_error", "ratio_24a"):
        np.testing.assert_array_equal(first[key], again[key])
    assert not np.array_equal(first["distance"], other["distance"])
    assert list(first["solved"]) == [True, False, False, True, False, False, True, False]


def test_a_random_trigger_keeps_one_stream_across_episodes(env) -> None:
    seeded = RandomTrigger(env, 0.5, seed=7)
    given = RandomTrigger(env, 0.5, seed=np.random.default_rng(7))
    one = [run_episode(env, seeded, seed=s, steps=5).solved for s in (0, 1)]
    two = [run_episode(env, given, seed=s, steps=5).solved for s in (0, 1)]
    assert one == two
    draws = np.random.default_rng(7).uniform(size=10) < 0.5
    assert [s for episode in one for s in episode[1:]] == [*draws[1:5], *draws[6:10]]


def test_summarize_counts_solves_cost_and_gaps() -> None:
    log = EpisodeLog(initial_distance=1.0)
    for k in range(10):
        log.distance.append(1.0 - 0.1 * k)
        log.solved.append(k % 3 == 0)
        log.failed.append(k == 3)
        log.stage_cost.append(2.0)
        log.constraint_violation.append(0.5 if k == 9 else 0.0)
        log.solve_time.append(1e-3 * (k + 1))
        log.check_time.append(1e-4)
    row = summarize(log)
    assert row["steps"] == 10 and row["solves"] == 4 and row["cost"] == pytest.approx(20.0)
    assert row["final_distance"] == pytest.approx(0.1) and row["ultimate_bound"] == pytest.approx(0.2)
    assert row["violations"] == 1 and row["max_violation"] == 0.5 and row["solve_failures"] == 1
    assert row["mean_steps_between_solves"] == 3.0 and row["min_steps_between_solves"] == 3
    assert row["holds_first_20"] == 6 and row["solve_time_mean"] == pytest.approx(5.5e-3)
    assert "cost_ratio" not in row
    empty = summarize(EpisodeLog())
    assert empty["steps"] == 0 and math.isnan(empty["rmse"]) and empty["max_violation"] == 0.0
