"""Goal-conditioned tasks: sampling, options, switches, tracking and the trigger twin (the parametric NMPC
itself: `tests/mpc/test_parametric.py`)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym
from etmpc_gym.envs.reach import ReachEnv
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot
from etmpc_gym.trigger.reach import ReachTriggerEnv


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


def test_ids_are_registered() -> None:
    for name in ("TwoLinkArm", "UR5", "Panda", "Manipulator"):
        assert f"etmpc_gym/{name}Reach-v0" in etmpc_gym.ENV_IDS
        assert f"etmpc_gym/{name}ReachTrigger-v0" in etmpc_gym.ENV_IDS


def test_reset_samples_seeded_tasks_inside_the_workspace(two_link) -> None:
    env = ReachEnv(two_link)
    starts, goals = [], []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        assert obs.shape == env.observation_space.shape == (8,)
        np.testing.assert_array_equal(obs[env.obs_slices["goal"]], info["goal"])
        starts.append(obs[:2])
        goals.append(info["goal"][:2])
        assert np.all(info["goal"][2:] == 0) and np.all(obs[2:4] == 0)
    starts, goals = np.array(starts), np.array(goals)
    low, high = env.sampler.low, env.sampler.high
    assert np.all((starts >= low) & (starts <= high)) and np.all((goals >= low) & (goals <= high))
    assert np.all(np.abs(goals - starts) <= env.sampler.reach + 1e-12)
    assert np.unique(goals.round(6), axis=0).shape[0] == 20  # a new goal every episode
    first, _ = env.reset(seed=3)
    again, _ = ReachEnv(two_link).reset(seed=3)
    np.testing.assert_array_equal(first, again)


def test_options_set_the_goal_and_reward_follows_it(two_link) -> None:
    env = ReachEnv(two_link)
    obs, info = env.reset(seed=0, options={"goal": [0.3, -0.2], "state": [0.0, 0.0, 0.0, 0.0]})
    np.testing.assert_array_equal(info["goal"], [0.3, -0.2, 0.0, 0.0])
    np.testing.assert_array_equal(obs[:4], 0.0)
    u_goal = env.reference[1]
    _, reward, *_ = env.step(u_goal)
    assert reward == pytest.approx(-(0.3**2 + 0.2**2) * env.dt)
    with pytest.raises(ValueError, match="goal"):
        env.reset(options={"goal": [0.1, 0.2, 0.3]})
    with pytest.raises(ValueError, match="reset_noise_scale does not apply"):
        ReachEnv(two_link, reset_noise_scale=0.1)
    with pytest.raises(ValueError, match="start_fraction does not apply"):
        ReachEnv(two_link, start_fraction=0.5)


def test_goal_period_switches_goals(two_link) -> None:
    env = ReachEnv(two_link, goal_period=1.0)
    env.reset(seed=1)
    switches, goals = [], []
    for k in range(60):
        _, _, _, _, info = env.step(np.zeros(2))
        if info["goal_switched"]:
            switches.append(k + 1)
            goals.append(info["goal"])
    assert switches == [20, 40, 60]
    assert len({tuple(g) for g in goals}) == 3


def test_tracking_reference_is_consistent(two_link) -> None:
    env = ReachEnv(two_link, task="track")
    obs, _ = env.reset(seed=2)
    task = env.task
    x0, _ = task.reference(two_link, 0.0)
    np.testing.assert_array_equal(obs[:4], x0)  # starts on the trajectory
    t = np.linspace(0, 5, 501)
    x, u = task.reference(two_link, t)
    np.testing.assert_allclose(np.gradient(x[:, 0], t), x[:, 2], atol=2e-3)  # v_ref = dq_ref/dt
    # u_ref is the inverse dynamics: the forward dynamics under it give the reference's acceleration.
    import pinocchio as pin

    data = two_link.model.createData()
    accel = np.array([pin.aba(two_link.model, data, xi[:2], xi[2:], ui).copy() for xi, ui in zip(x, u)])
    np.testing.assert_allclose(accel[1:-1], np.gradient(x[:, 2:], t, axis=0)[1:-1], atol=2e-3)
    assert np.all(np.abs(x[:, :2] - task.goal[:2]) <= env.sampler.amplitude + 1e-12)
    with pytest.raises(ValueError, match="reach"):
        ReachEnv(two_link, task="track", goal_period=1.0)


def test_reach_trigger_env(two_link) -> None:
    env = gym.make("etmpc_gym/TwoLinkArmReachTrigger-v0", report_timing=False, goal_period=2.0)
    base = env.unwrapped
    assert isinstance(base, ReachTriggerEnv)
    obs, info = env.reset(seed=4)
    assert obs.shape == base.observation_space.shape
    np.testing.assert_array_equal(obs[base.obs_slices["goal"]], base.reach_env.task.goal)
    solver = base.mpc._solver
    forced_after_switch, goals = [], set()
    switched = False
    for _ in range(200):
        obs, _, term, trunc, info = env.step(0)
        assert not info["solve_failed"]
        if switched:
            forced_after_switch.append(info["forced"])
        switched = info["goal_switched"]
        goals.add(tuple(info["goal"]))
        if term or trunc:
            break
    assert base.mpc._solver is solver
    assert len(goals) >= 5 and all(forced_after_switch)
    assert info["distance"] < 0.05  # it reached the last goal (2 s after the switch)
    # Same seed, same trajectory.
    first = [env.reset(seed=9)[0]] + [env.step(1)[0] for _ in range(5)]
    second = [env.reset(seed=9)[0]] + [env.step(1)[0] for _ in range(5)]
    np.testing.assert_array_equal(np.array(first), np.array(second))


def test_reach_trigger_tracks(two_link) -> None:
    env = ReachTriggerEnv("two_link", task="track", report_timing=False)
    env.reset(seed=0)
    errors = []
    for _ in range(100):
        _, _, _, _, info = env.step(1)
        assert not info["solve_failed"]
        errors.append(info["distance"])
    assert np.median(errors[20:]) < 0.05
    assert env.track_terminal == "cost" and env.moving_terminal is None  # the terminal cost only
    with pytest.raises(ValueError, match="track_terminal"):
        ReachTriggerEnv("two_link", track_terminal="moving")  # reaching: no reference to move with
    with pytest.raises(ValueError, match="track_terminal"):
        ReachTriggerEnv("two_link", task="track", track_terminal="set")


def test_the_task_distribution_arguments_are_the_samplers() -> None:
    import inspect

    from etmpc_gym.envs.reach import TASK_DISTRIBUTION_ARGS, ReachEnv
    from etmpc_gym.tasks import TaskSampler

    params = inspect.signature(TaskSampler).parameters
    assert TASK_DISTRIBUTION_ARGS == (
        "spread",
        "reach",
        "margin",
        "amplitude",
        "frequency_range",
        "n_components",
    )
    env = ReachEnv("two_link", reach=0.2, spread=0.5)
    assert env.sampler.reach == 0.2 and params["reach"].default == 0.8
    with pytest.raises(TypeError):
        ReachEnv("two_link", no_such_argument=1)


def test_the_rules_measure_against_the_new_goal_after_a_switch() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            "etmpc_gym/TwoLinkArmReachTrigger-v0", mpc_settings=MPCSettings(horizon=10), goal_period=0.2
        ).unwrapped
    env.reset(seed=1)
    switched = False
    for _ in range(12):
        obs, _, _, _, info = env.step(0)
        switched |= info["goal_switched"]
        goal = env.reach_env.cost.x_goal
        np.testing.assert_array_equal(env.rules.x_goal, goal)
        assert obs[env.obs_slices["distance"]] == pytest.approx(
            np.linalg.norm(obs[: env.nx] - goal), rel=1e-12
        )
    assert switched


@pytest.mark.parametrize("task", ["reach", "track"])
def test_the_cost_check_runs_on_the_tasks_reference(task: str) -> None:
    kwargs = {"goal_period": 0.5} if task == "reach" else {}
    env = ReachTriggerEnv("two_link", task=task, cost_check=True, report_timing=False, **kwargs)
    s = env.obs_slices
    obs, _ = env.reset(seed=2)
    switched = False
    for k in range(14):
        obs, _, _, _, info = env.step(1 if k % 3 == 0 else 0)
        switched |= bool(info.get("goal_switched"))
        feasible = obs[s["candidate_feasible"]]
        candidate, plan = obs[s["cost_candidate"]], obs[s["cost_plan"]]
        assert np.isfinite(candidate) and candidate > 0 and feasible in (0.0, 1.0)
        fresh = info["solved"] and not info["solve_failed"] and not info.get("goal_switched")
        if task == "reach" and fresh:
            # Nominal and one step after the solve: the candidate (the plan's rest, then h) costs at
            # most J* (the decrease of the proofs), on the goal the NMPC has. Tracking has no terminal
            # set and a moving reference: no such decrease, the check is a heuristic there.
            assert feasible == 1.0 and candidate <= plan * (1 + 1e-9)
    assert switched or task == "track"


def test_tracking_distance_is_to_the_reference_at_the_states_own_time(two_link) -> None:
    # x_{k+1} is measured against x_ref(t_{k+1}) (the reference the observation and info["goal"] show),
    # not against x_ref(t_k) of the step's start, which lags by one step of the trajectory's motion.
    env = ReachEnv(two_link, task="track")
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, _, _, _, info = env.step(np.zeros(2))
        x_ref, _ = env.task.reference(two_link, env.time)
        np.testing.assert_array_equal(info["goal"], x_ref)
        assert info["distance"] == pytest.approx(np.linalg.norm(obs[:4] - x_ref), rel=1e-12)


def test_tracking_trigger_rules_measure_the_state_against_the_reference_at_its_time() -> None:
    env = ReachTriggerEnv("two_link", task="track", report_timing=False, mpc_settings=MPCSettings(horizon=10))
    s, c = env.obs_slices, env.mpc.constants
    env.reset(seed=0)
    errors = []
    for _ in range(30):
        obs, _, _, _, info = env.step(1)
        error = np.linalg.norm(obs[s["x"]] - obs[s["goal"]])
        assert info["distance"] == pytest.approx(error, rel=1e-12)
        # One step after a solve the sum of (24a) has one term: ||x_{k+1} - x_ref(t_{k+1})||^omega.
        assert info["S_j_over_sigma"] == pytest.approx(c.alpha_cost * error**c.omega, rel=1e-12)
        errors.append(error)
    assert max(errors[15:]) < 2e-3  # periodic NMPC follows the reference closely


def test_a_goal_switch_inside_phi_restarts_the_cost_checks_reference() -> None:
    # Dual mode: the arm rests at its goal under the local controller; the new goal is next to it, so
    # the local controller goes on (no solve). The check's J* and its sum of stage costs were the old
    # goal's: after the switch the reference is the local controller's candidate for the new goal.
    from agents import EventTriggeredMPC

    env = ReachTriggerEnv(
        "two_link", goal_period=2.0, dual_mode=True, cost_check=True, hold="feedback", report_timing=False
    )
    s = env.obs_slices
    env.reset(seed=0, options={"goal": [0.3, -0.2]})
    env.reach_env.sampler.next_goal = lambda rng, about: np.r_[env.reach_env.state[:2] + 0.01, 0.0, 0.0]
    agent = EventTriggeredMPC(env, "cost", sigma=1.0, level=0.0)
    for _ in range(40):
        obs, _, _, _, info = env.step(0)
        if info["goal_switched"]:
            break
    assert info["goal_switched"] and obs[s["in_terminal_set"]] == 1.0
    assert obs[s["cost_plan"]] == obs[s["cost_candidate"]] > 0 and obs[s["cost_since_solve"]] == 0.0
    assert agent.predict(obs)[0] == 0  # the local controller's own candidate: hold
    obs, _, _, _, info = env.step(0)
    assert info["hold_source"] == "local" and 0 < obs[s["cost_since_solve"]] < obs[s["cost_plan"]]
