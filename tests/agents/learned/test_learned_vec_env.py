from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import SubprocVecEnv

from agents.learned.vec_env import WorkerVecEnv, split_ranks


def _cartpole() -> gym.Env:
    return Monitor(gym.make("CartPole-v1", max_episode_steps=30))


def _rollout(venv, steps: int = 100) -> list:
    """Observations, rewards, dones, infos and reset infos of `steps` seeded random steps."""
    venv.seed(7)
    trace = [venv.reset(), [dict(i) for i in venv.reset_infos]]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, rewards, dones, infos = venv.step(rng.integers(2, size=venv.num_envs))
        stripped = [{k: v for k, v in info.items() if k != "episode"} for info in infos]
        trace.append((obs, rewards, dones, stripped))
    return trace


def _assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for left, right in zip(a, b, strict=True):
        if isinstance(left, np.ndarray):
            np.testing.assert_array_equal(left, right)
            continue
        if isinstance(left, tuple):
            for x, y in zip(left[:3], right[:3], strict=True):
                assert x.dtype == y.dtype
                np.testing.assert_array_equal(x, y)
            left, right = left[3], right[3]
        for x, y in zip(left, right, strict=True):
            assert x.keys() == y.keys()
            for key in x:
                np.testing.assert_array_equal(x[key], y[key])


def test_ranks_are_split_into_contiguous_shares() -> None:
    assert split_ranks(8, 2) == [range(0, 4), range(4, 8)]
    assert split_ranks(5, 3) == [range(0, 2), range(2, 4), range(4, 5)]
    assert split_ranks(3, 3) == [range(0, 1), range(1, 2), range(2, 3)]
    with pytest.raises(ValueError, match=r"n_workers must be an integer in \[1, n_envs = 2\]"):
        split_ranks(2, 3)
    with pytest.raises(ValueError, match="n_envs"):
        split_ranks(0, 1)


def test_any_split_steps_as_subprocvecenv_does() -> None:
    factories = [functools.partial(_cartpole)] * 4
    reference = SubprocVecEnv(factories)
    try:
        expected = _rollout(reference)  # 100 steps of 30-step episodes: the workers reset on their own
    finally:
        reference.close()
    for n_workers in (1, 3):
        venv = WorkerVecEnv(factories, n_workers)
        try:
            assert venv.n_workers == n_workers and venv.num_envs == 4
            _assert_same(_rollout(venv), expected)
        finally:
            venv.close()


def test_attributes_and_methods_reach_the_right_environments() -> None:
    venv = WorkerVecEnv([functools.partial(_cartpole)] * 5, 2)  # ranks 0-2 and 3-4
    try:
        venv.set_attr("tag", "changed", indices=[1, 4])
        assert venv.get_attr("tag", indices=[4, 1]) == ["changed", "changed"]
        assert venv.has_attr("tag") is False and venv.has_attr("spec") is True  # "tag" on two of five
        assert venv.env_method("get_episode_rewards", indices=[3]) == [[]]
        assert venv.env_is_wrapped(Monitor) == [True] * 5
        assert venv.get_attr("render_mode") == [None] * 5
        with pytest.raises(ValueError, match="n_workers"):
            WorkerVecEnv([functools.partial(_cartpole)] * 2, 3)
    finally:
        venv.close()
