"""The goal-conditioned trigger vector environment: the single environment for B = 1, each lane's own task."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import etmpc_gym
from etmpc_gym.vector.reach import ReachTriggerVectorEnv

ENV_ID = "etmpc_gym/TwoLinkArmReachTrigger-v0"
DISTURBED = {"disturbance": "uniform", "disturbance_bound": 0.01}
pytestmark = pytest.mark.filterwarnings("ignore::etmpc_gym.errors.GuaranteeWarning")


def _vec(num_envs: int = 1, **kwargs):
    kwargs.setdefault("report_timing", False)
    return gym.make_vec(
        ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", compile=False, **kwargs
    )


def _assert_obs(vobs: np.ndarray, obs: np.ndarray) -> None:
    np.testing.assert_allclose(vobs, obs, rtol=1e-7, atol=1e-9)


def _compare(steps: int, p: float, **kwargs) -> dict[str, int]:
    """Same seed, same actions: the B = 1 batch steps as the single environment, across autoresets.

    Returns counts of what happened (solves, goal switches, episode ends) for the caller to assert on.
    """
    kwargs.setdefault("report_timing", False)
    single, vec = gym.make(ENV_ID, **kwargs), _vec(**kwargs)
    rng = np.random.default_rng(5)
    obs, info = single.reset(seed=3)
    vobs, vinfo = vec.reset(seed=3)
    _assert_obs(vobs[0], obs)
    np.testing.assert_array_equal(vinfo["goal"][0], info["goal"])
    seen = {"solved": 0, "switched": 0, "ends": 0}
    for _ in range(steps):
        action = int(rng.uniform() < p)
        obs, reward, terminated, truncated, info = single.step(action)
        vobs, vreward, vterm, vtrunc, vinfo = vec.step(np.array([action]))
        _assert_obs(vobs[0], obs)
        assert vreward[0] == pytest.approx(reward, rel=1e-9, abs=1e-12)
        assert (vterm[0], vtrunc[0]) == (terminated, truncated)
        assert set(info) <= set(vinfo), set(info) - set(vinfo)  # every key of the single env
        for key in ("solved", "forced", "hold_source", "plan_age", "n_solves", "goal_switched"):
            assert vinfo[key][0] == info[key], key
        for key in ("distance", "reward_state", "reward_control", "prediction_error", "L_Zj_e_j"):
            assert vinfo[key][0] == pytest.approx(info[key], rel=1e-7, abs=1e-9), key
        np.testing.assert_allclose(vinfo["goal"][0], info["goal"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(vinfo["applied_input"][0], info["applied_input"], rtol=1e-7, atol=1e-8)
        assert bool(vinfo["dual_mode_invariant"][0]) == info["dual_mode_invariant"]
        seen["solved"] += info["solved"]
        seen["switched"] += info["goal_switched"]
        if terminated or truncated:
            seen["ends"] += 1
            obs, info = single.reset()
            vobs, _, _, _, vinfo = vec.step(np.array([action]))  # NEXT_STEP: the reset's step
            _assert_obs(vobs[0], obs)
            np.testing.assert_array_equal(vinfo["goal"][0], info["goal"])
    return seen


def test_reaching_with_goal_switches_and_a_disturbance_equals_the_single_env() -> None:
    seen = _compare(70, 0.2, goal_period=0.6, max_episode_steps=30, **DISTURBED)
    assert seen["switched"] >= 3 and seen["ends"] >= 2 and seen["solved"] > 10


def test_reaching_until_the_goal_is_reached_equals_the_single_env() -> None:
    seen = _compare(50, 0.5, goal_tolerance=0.3, max_episode_steps=25)
    assert seen["switched"] >= 1 and seen["ends"] >= 1


def test_tracking_equals_the_single_env() -> None:
    seen = _compare(45, 0.3, task="track", max_episode_steps=20, **DISTURBED)
    assert seen["ends"] >= 2 and seen["solved"] > 5


def test_tracking_with_the_moving_terminal_set_and_dual_mode_equals_the_single_env() -> None:
    seen = _compare(25, 0.3, task="track", dual_mode=True, max_episode_steps=12)
    assert seen["ends"] >= 1


def test_reaching_with_the_cost_check_equals_the_single_env() -> None:
    seen = _compare(30, 0.2, cost_check=True, goal_period=0.5, max_episode_steps=40)
    assert seen["switched"] >= 2


@pytest.mark.parametrize("task", ["reach", "track"])
def test_every_lane_follows_its_own_task(task: str) -> None:
    """Nominal: lane i of a batch of 2 is the single environment on the i-th task drawn from the seed."""
    steps = 30
    actions = (np.random.default_rng(1).uniform(size=(steps, 2)) < [0.15, 0.6]).astype(np.int64)
    vec = _vec(2, task=task)
    vobs, vinfo = vec.reset(seed=4)
    lanes = vec.unwrapped.lanes
    rows, goals, bounds = [vobs], [vinfo["goal"]], [None]
    for a in actions:
        vobs, *_, vinfo = vec.step(a)
        rows.append(vobs)
        goals.append(vinfo["goal"])
        # the plan analysis on each lane's own reference (the rules' ratios read 0 without a disturbance)
        bounds.append(
            [np.concatenate([lane.rule_bounds.sensitivity, lane.rule_bounds.curvature]) for lane in lanes]
        )
    assert not np.allclose(goals[0][0], goals[0][1])  # two different tasks
    for i in range(2):
        single = gym.make(ENV_ID, task=task, report_timing=False)
        obs, info = single.reset(seed=4)
        if i == 1:  # the generator's second task (the nominal reset draws nothing else)
            obs, info = single.reset()
        _assert_obs(rows[0][i], obs)
        for k, a in enumerate(actions[:, i]):
            obs, *_, info = single.step(int(a))
            _assert_obs(rows[k + 1][i], obs)
            np.testing.assert_allclose(goals[k + 1][i], info["goal"], rtol=1e-12, atol=1e-12)
            plan = single.unwrapped.rule_bounds
            expected = np.concatenate([plan.sensitivity, plan.curvature])
            np.testing.assert_allclose(bounds[k + 1][i], expected, rtol=1e-7, atol=1e-9)


def test_seeding_spaces_and_info() -> None:
    vec = _vec(3, max_episode_steps=5)
    env = vec.unwrapped
    assert isinstance(env, ReachTriggerVectorEnv)
    obs, info = vec.reset(seed=9)
    again, info_again = vec.reset(seed=9)
    np.testing.assert_array_equal(obs, again)
    np.testing.assert_array_equal(info["goal"], info_again["goal"])
    assert obs in vec.observation_space and obs.shape == (3, vec.single_observation_space.shape[0])
    np.testing.assert_array_equal(obs[:, env.obs_slices["goal"]], info["goal"])
    assert info["_goal"].all() and info["n_solves"].tolist() == [0, 0, 0]
    other, _ = vec.reset(seed=10)
    assert not np.allclose(other[:, env.obs_slices["goal"]], obs[:, env.obs_slices["goal"]])
    obs, reward, terminated, truncated, info = vec.step(np.array([1, 0, 1]))
    assert obs in vec.observation_space and reward.dtype == np.float64 and terminated.dtype == np.bool_
    assert info["forced"].all() and info["goal_switched"].dtype == np.bool_ and info["_goal_switched"].all()
    for _ in range(4):
        obs, reward, terminated, truncated, info = vec.step(np.zeros(3, dtype=np.int64))
    assert truncated.all()
    goals = obs[:, env.obs_slices["goal"]].copy()
    obs, reward, terminated, truncated, info = vec.step(np.ones(3, dtype=np.int64))  # the autoreset step
    assert (reward == 0).all() and not truncated.any() and info["_goal"].all()
    assert info["n_solves"].tolist() == [0, 0, 0]  # the reset's info; the actions were ignored
    assert not np.allclose(obs[:, env.obs_slices["goal"]], goals)  # new tasks


def test_same_step_autoreset_reports_the_final_observation() -> None:
    vec = _vec(2, max_episode_steps=3, autoreset_mode=AutoresetMode.SAME_STEP)
    vec.reset(seed=0)
    for _ in range(2):
        vec.step(np.array([0, 1]))
    obs, _, _, truncated, info = vec.step(np.array([0, 1]))
    assert truncated.all() and info["_final_obs"].all()
    slices = vec.unwrapped.obs_slices["goal"]
    assert not np.allclose(info["final_obs"][0][slices], obs[0, slices])  # the next episode's goal
    np.testing.assert_array_equal(obs[:, slices], info["goal"])  # the reset info's goals


def test_the_reach_ids_are_registered_with_their_vector_twin() -> None:
    for env_id in etmpc_gym.ENV_IDS:
        spec = gym.spec(env_id)
        if env_id.endswith("ReachTrigger-v0"):
            assert spec.vector_entry_point == "etmpc_gym.vector.reach:ReachTriggerVectorEnv"


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="solve_threads"):
        ReachTriggerVectorEnv(2, "two_link", solve_threads=2, compile=False)
    with pytest.raises(ValueError, match="solve_threads"):
        ReachTriggerVectorEnv(2, "two_link", solve_threads=0, compile=False)
    with pytest.raises(ValueError, match="env="):
        ReachTriggerVectorEnv(2, env=object())
    with pytest.raises(ValueError, match="task"):
        ReachTriggerVectorEnv(1, "two_link", task="wander", compile=False)
    vec = _vec(1)
    with pytest.raises(ValueError, match="reset options"):
        vec.reset(seed=0, options={"goal": np.zeros(2)})


@pytest.mark.parametrize(
    "settings",
    [{"goal_period": 0.6}, {"goal_tolerance": 0.25}, {"mpc_settings": {"tightening": "lipschitz"}}],
    ids=["goal_period", "goal_tolerance", "open_loop"],
)
def test_array_holds_with_a_goal_per_environment_agree_with_the_lanes_code(settings: dict) -> None:
    """The holds as arrays (each environment its goal and Phi) against every step through the lanes."""
    kwargs = {**DISTURBED, "max_episode_steps": 30, **settings}
    fast, slow = _vec(4, **kwargs), _vec(4, fast_holds=False, **kwargs)
    assert fast.unwrapped.hold_arrays is not None and slow.unwrapped.hold_arrays is None
    a, _ = fast.reset(seed=2)
    b, _ = slow.reset(seed=2)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(0)
    held = switches = 0
    for _ in range(70):
        actions = (rng.uniform(size=4) < 0.15).astype(np.int64)
        a, ra, ta, tra, ia = fast.step(actions)
        b, rb, tb, trb, ib = slow.step(actions)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ra, rb, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(ia["goal"], ib["goal"], rtol=0, atol=0)
        for key in ("hold_source", "n_solves", "plan_age", "goal_switched", "solved"):
            assert (ia[key] == ib[key]).all(), key
        for key in ("distance", "L_Zj_e_j", "S_j_over_sigma", "prediction_error", "reward_state"):
            np.testing.assert_allclose(ia[key], ib[key], rtol=1e-10, atol=1e-13, err_msg=key)
        held += int((~ia["solved"] & ia["_solved"]).sum())
        switches += int(ia["goal_switched"].sum())
    assert held > 150 and (switches >= 3 or "mpc_settings" in settings)
