"""The self-triggered vector environment: the single environment for B = 1, holds of different lengths."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import etmpc_gym
from etmpc_gym.vector.self_trigger import ReachSelfTriggerVectorEnv, SelfTriggerVectorEnv

DISTURBED = {"disturbance": "uniform", "disturbance_bound": 0.01}
pytestmark = pytest.mark.filterwarnings("ignore::etmpc_gym.errors.GuaranteeWarning")


def _close(a: np.ndarray, b: np.ndarray) -> None:
    np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9)


def _compare(reach: bool, decisions: int, **kwargs) -> dict[str, int]:
    """Same seed, same actions: the B = 1 batch decides as the single environment, across autoresets."""
    kwargs.setdefault("report_timing", False)
    env_id = "etmpc_gym/TwoLinkArmReachSelfTrigger-v0" if reach else "etmpc_gym/TwoLinkArmSelfTrigger-v0"
    single = gym.make(env_id, **kwargs)
    vec = (ReachSelfTriggerVectorEnv if reach else SelfTriggerVectorEnv)(
        1, "two_link", compile=False, **kwargs
    )
    rng = np.random.default_rng(2)
    obs, info = single.reset(seed=3)
    vobs, vinfo = vec.reset(seed=3)
    _close(vobs[0], obs)
    assert vinfo["measurements"][0] == info["measurements"] == 1
    seen = {"ends": 0, "forced": 0, "steps": 0}
    for _ in range(decisions):
        action = int(rng.integers(single.action_space.n))
        obs, reward, terminated, truncated, info = single.step(action)
        vobs, vreward, vterm, vtrunc, vinfo = vec.step(np.array([action]))
        _close(vobs[0], obs)
        assert vreward[0] == pytest.approx(reward, rel=1e-9, abs=1e-12)
        assert (vterm[0], vtrunc[0]) == (terminated, truncated)
        assert set(info) <= set(vinfo)
        for key in ("k", "steps", "solves", "n_solves", "measurements", "forced", "solve_failed", "solved"):
            assert vinfo[key][0] == info[key], key
        for key in ("states", "inputs", "stage_costs", "distances", "violation_U", "violation_X"):
            _close(vinfo[key][0], info[key])
        for key in ("reward_cost", "reward_solve", "reward_measurement", "distance", "max_violation_U"):
            assert vinfo[key][0] == pytest.approx(info[key], rel=1e-9, abs=1e-12), key
        seen["forced"] += info["forced"] is not None
        seen["steps"] += info["steps"]
        if terminated or truncated:
            seen["ends"] += 1
            obs, info = single.reset()
            vobs, vreward, _, _, vinfo = vec.step(np.array([action]))  # NEXT_STEP: the reset's step
            _close(vobs[0], obs)
            assert vreward[0] == 0 and vinfo["measurements"][0] == 1
    return seen


def test_one_env_with_a_disturbance_equals_the_single_env() -> None:
    seen = _compare(False, 30, episode_steps=60, **DISTURBED)
    assert seen["ends"] >= 2 and seen["steps"] > 100


def test_one_env_with_the_cost_check_equals_the_single_env() -> None:
    seen = _compare(False, 20, episode_steps=25, cost_check=True)
    assert seen["ends"] >= 2


def test_one_reaching_env_with_goal_switches_equals_the_single_env() -> None:
    seen = _compare(True, 30, goal_period=0.8, episode_steps=80, **DISTURBED)
    assert seen["forced"] >= 2 and seen["ends"] >= 1  # holds cut by a goal switch


def test_one_tracking_env_equals_the_single_env() -> None:
    seen = _compare(True, 15, task="track", episode_steps=40, **DISTURBED)
    assert seen["ends"] >= 1


def test_holds_of_different_lengths_each_follow_the_single_env() -> None:
    """Nominal: environment i of a batch of 3 is the single environment under its own hold lengths."""
    actions = np.array([[0, 4, 12], [2, 0, 7], [9, 1, 0], [1, 5, 3]])
    vec = SelfTriggerVectorEnv(3, "two_link", compile=False, report_timing=False)
    vobs, _ = vec.reset(seed=0)
    rows, infos = [vobs], []
    for a in actions:
        vobs, _, _, _, vinfo = vec.step(a)
        rows.append(vobs)
        infos.append(vinfo)
        np.testing.assert_array_equal(vinfo["steps"], a + 1)
    for i in range(3):
        single = gym.make("etmpc_gym/TwoLinkArmSelfTrigger-v0", report_timing=False)
        obs, _ = single.reset(seed=0)
        _close(rows[0][i], obs)
        for k, a in enumerate(actions[:, i]):
            obs, reward, *_, info = single.step(int(a))
            _close(rows[k + 1][i], obs)
            _close(infos[k]["states"][i], info["states"])
            assert infos[k]["reward_cost"][i] == pytest.approx(info["reward_cost"], rel=1e-9)


def test_the_episode_counts_plant_steps_and_resets_in_the_same_step() -> None:
    vec = SelfTriggerVectorEnv(
        2, "two_link", compile=False, episode_steps=6, autoreset_mode=AutoresetMode.SAME_STEP
    )
    assert vec.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    obs, info = vec.reset(seed=1)
    assert obs in vec.observation_space and info["measurements"].tolist() == [1, 1]
    obs, reward, terminated, truncated, info = vec.step(np.array([3, 1]))  # 4 and 2 plant steps
    assert info["steps"].tolist() == [4, 2] and not truncated.any()
    assert info["states"][0].shape == (5, 4) and info["inputs"][1].shape == (2, 2)
    assert info["measurements"].tolist() == [2, 2] and info["forced"].tolist() == [None, None]
    obs, reward, terminated, truncated, info = vec.step(np.array([5, 1]))  # cut at 6 steps; 2 more
    assert info["steps"].tolist() == [2, 2] and truncated.tolist() == [True, False]
    assert info["_final_obs"].tolist() == [True, False] and info["measurements"].tolist() == [1, 3]


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="hold="):
        SelfTriggerVectorEnv(2, "two_link", hold="feedback", compile=False)
    with pytest.raises(ValueError, match="robot"):
        SelfTriggerVectorEnv(2)
    with pytest.raises(ValueError, match="num_envs"):
        SelfTriggerVectorEnv(0, "two_link", compile=False)
    vec = SelfTriggerVectorEnv(2, "two_link", compile=False, max_hold=5)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="0..4"):
        vec.step(np.array([0, 5]))
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.array([0]))


def _fail_solves(monkeypatch: pytest.MonkeyPatch, mpc, lanes) -> None:
    """Every OCP solve fails (no plan, no warm start), the tube's rescue finds nothing."""
    real = mpc.solve

    def failing(x, *, shift=1, warm_start=True, relaxed=False):
        plan = real(x, shift=shift, warm_start=warm_start, relaxed=relaxed)
        if relaxed:
            return plan
        mpc.reset()
        return dataclasses.replace(plan, success=False, status="Maximum_Iterations_Exceeded")

    monkeypatch.setattr(mpc, "solve", failing)
    for lane in lanes:
        monkeypatch.setattr(lane, "_rescue", lambda x: None)


def test_failed_measurements_equal_the_single_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """After a failed solve the decision holds one step and measures again, as the single environment."""
    kwargs = {"mpc_settings": {"tightening": "feedback"}, "disturbance": "uniform", "disturbance_bound": 0.02}
    single = gym.make("etmpc_gym/TwoLinkArmSelfTrigger-v0", report_timing=False, **kwargs).unwrapped
    vec = SelfTriggerVectorEnv(1, "two_link", compile=False, report_timing=False, **kwargs)
    assert vec.mpc.ancillary is not None
    single.reset(seed=2)
    vec.reset(seed=2)
    for action in (1, 2, 4, 0, 3):
        if action == 2:  # from the measurement after this hold on, every solve fails
            _fail_solves(monkeypatch, single.mpc, [single.trigger])
            _fail_solves(monkeypatch, vec.mpc, vec.lanes)
        obs, reward, _, _, info = single.step(action)
        vobs, vreward, _, _, vinfo = vec.step(np.array([action]))
        _close(vobs[0], obs)
        assert vreward[0] == pytest.approx(reward, rel=1e-9)
        for key in ("steps", "forced", "solve_failed", "solves"):
            assert vinfo[key][0] == info[key], key
        _close(vinfo["inputs"][0], info["inputs"])
    assert info["solve_failed"] and info["forced"] == "solve_failed" and info["steps"] == 1


def test_every_self_triggered_id_has_its_batch_in_the_table() -> None:
    """The table the registration reads names a batch of the right kind for every self-triggered id."""
    import importlib

    for env_id in etmpc_gym.SELF_TRIGGER_ENV_IDS:
        module, name = etmpc_gym._VECTOR_ENVS[env_id].split(":")
        cls = getattr(importlib.import_module(module), name)
        expected = ReachSelfTriggerVectorEnv if "Reach" in env_id else SelfTriggerVectorEnv
        assert cls is expected
        assert gym.spec(env_id).vector_entry_point == etmpc_gym._VECTOR_ENVS[env_id]  # registered


def test_make_vec_builds_the_self_triggered_batch() -> None:
    envs = gym.make_vec(
        "etmpc_gym/TwoLinkArmSelfTrigger-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        mpc_settings={"horizon": 5},
        disturbance="uniform",
        disturbance_bound=0.01,
    )
    assert isinstance(envs, SelfTriggerVectorEnv) and envs.num_envs == 2
    envs.reset(seed=0)
    _, _, _, _, info = envs.step(np.array([1, 2]))
    np.testing.assert_array_equal(info["k"], [2, 3])


def test_array_holds_agree_with_the_lanes_code() -> None:
    """The held steps as arrays against every held step through the lanes, a batch of 4 with resets."""
    kwargs = {**DISTURBED, "episode_steps": 40, "report_timing": False}
    fast = SelfTriggerVectorEnv(4, "two_link", compile=False, **kwargs)
    slow = SelfTriggerVectorEnv(4, "two_link", compile=False, fast_holds=False, **kwargs)
    assert fast.trigger_batch.hold_arrays is not None and slow.trigger_batch.hold_arrays is None
    a, _ = fast.reset(seed=5)
    b, _ = slow.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(3)
    ends = 0
    for _ in range(25):
        actions = rng.integers(fast.max_hold, size=4)
        a, ra, ta, tra, ia = fast.step(actions)
        b, rb, tb, trb, ib = slow.step(actions)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(ra, rb, rtol=1e-12, atol=1e-14)
        assert (ta == tb).all() and (tra == trb).all() and (ia["steps"] == ib["steps"]).all()
        for i in np.flatnonzero(ia["_states"]):  # the environments that decided (not those reset)
            np.testing.assert_allclose(ia["states"][i], ib["states"][i], rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(ia["violation_U"][i], ib["violation_U"][i], rtol=1e-12, atol=1e-14)
        ends += int(tra.sum())
    assert ends >= 4
