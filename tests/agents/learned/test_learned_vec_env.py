from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from learned_cases import ENV_KWARGS, probed
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import SubprocVecEnv

from agents.learned.vec_env import WorkerVecEnv, split_ranks


def _cartpole() -> gym.Env:
    return Monitor(gym.make("CartPole-v1", max_episode_steps=30))


class _Chatty(gym.Wrapper):
    """Adds keys to every step's info, as a trigger environment's long info does."""

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, "array": np.arange(3.0), "flag": True}


def _chatty() -> gym.Env:
    return _Chatty(_cartpole())


class _Failing(gym.Wrapper):
    def step(self, action):
        raise RuntimeError("this environment fails at every step")


def _failing() -> gym.Env:
    return _Failing(_cartpole())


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
    for n_workers, in_process in ((1, False), (3, False), (1, True), (3, True)):
        venv = WorkerVecEnv(factories, n_workers, in_process=in_process)
        try:
            assert venv.n_workers == n_workers and venv.num_envs == 4 and venv.in_process == in_process
            # the first share in this process: one worker process fewer (none for a single share)
            assert len(venv.processes) == n_workers - in_process
            _assert_same(_rollout(venv), expected)
        finally:
            venv.close()


def test_a_failing_local_share_still_closes_the_workers() -> None:
    venv = WorkerVecEnv([_failing, _cartpole], 2, in_process=True)
    venv.reset()
    with pytest.raises(RuntimeError, match="fails at every step"):
        venv.step(np.zeros(2, dtype=np.int64))
    venv.close()  # the worker's answer is collected, the worker joined
    assert venv.closed and not any(process.is_alive() for process in venv.processes)


def test_info_keys_keep_only_those_keys_and_the_vec_env_ones() -> None:
    factories = [functools.partial(_chatty)] * 3
    full = WorkerVecEnv(factories, 1, in_process=True)  # no worker process: the reference, whole infos
    try:
        expected = _rollout(full)
    finally:
        full.close()
    assert all({"array", "flag"} <= set(info) for step in expected[2:] for info in step[3])
    for in_process in (False, True):
        venv = WorkerVecEnv(factories, 2, in_process=in_process, info_keys=("flag", "episode"))
        try:
            trace = _rollout(venv)
        finally:
            venv.close()
        truncated = 0
        for got, want in zip(trace[2:], expected[2:], strict=True):
            for x, y in zip(got[:3], want[:3], strict=True):
                np.testing.assert_array_equal(x, y)
            for info, full_info in zip(got[3], want[3], strict=True):
                assert "array" not in info and info["flag"] is True
                assert info["TimeLimit.truncated"] == full_info["TimeLimit.truncated"]
                truncated += info["TimeLimit.truncated"]
                if "terminal_observation" in full_info:
                    final = full_info["terminal_observation"]
                    np.testing.assert_array_equal(info["terminal_observation"], final)
                assert set(info) == set(full_info) - {"array"}
        assert truncated > 0  # 30-step episodes: the VecEnv's keys were there to check


def test_attributes_and_methods_reach_the_right_environments() -> None:
    for in_process in (False, True):
        _assert_attributes_reach(WorkerVecEnv([functools.partial(_cartpole)] * 5, 2, in_process=in_process))
    with pytest.raises(ValueError, match="n_workers"):
        WorkerVecEnv([functools.partial(_cartpole)] * 2, 3)


def _assert_attributes_reach(venv: WorkerVecEnv) -> None:
    """Ranks 0-2 and 3-4: the queries reach the environments of both shares."""
    try:
        venv.set_attr("tag", "changed", indices=[1, 4])
        assert venv.get_attr("tag", indices=[4, 1]) == ["changed", "changed"]
        assert venv.has_attr("tag") is False and venv.has_attr("spec") is True  # "tag" on two of five
        assert venv.env_method("get_episode_rewards", indices=[3]) == [[]]
        assert venv.env_is_wrapped(Monitor) == [True] * 5
        assert venv.get_attr("render_mode") == [None] * 5
    finally:
        venv.close()


def test_the_workers_import_neither_torch_nor_stable_baselines3() -> None:
    from agents.learned.training import make_env_factory, make_vec_env

    factory = make_env_factory("etmpc_gym/TwoLinkArmTrigger-v0", ENV_KWARGS, max_episode_steps=20)
    venv = make_vec_env(functools.partial(probed, factory), 2, n_workers=2, in_process=True)
    try:
        assert len(venv.processes) == 1  # the first share here, the second in a worker process
        here, worker = venv.get_attr("heavy_modules")
        assert here == ["stable_baselines3", "torch"] and worker == []
        venv.seed(0)
        venv.reset()
        episodes = []
        for _ in range(25):  # past the end of an episode: the monitor's statistics come back
            _, _, dones, infos = venv.step(np.ones(2, dtype=int))
            episodes += [info["episode"]["l"] for info, done in zip(infos, dones, strict=True) if done]
        assert episodes == [20, 20]
        assert venv.get_attr("heavy_modules", [1]) == [[]]
    finally:
        venv.close()
