from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import etmpc_gym
from agents import EventTriggeredMPC, PeriodicMPC
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger import HOLD, RECOMPUTE, TriggerEnv, make_trigger_env
from etmpc_gym.trigger.rules import RATIO_CAP

SMALL = MPCSettings(horizon=15)  # the shortest horizon that reaches X_f from the start
# With a disturbance above the (tiny) robust bound the tightened problem is infeasible from the start:
# the tests of the trigger mechanics under disturbance use the nominal OCP.
UNTIGHTENED = MPCSettings(horizon=15, robust=False)

TRIGGER_CASES = [
    ("etmpc_gym/TwoLinkArmTrigger-v0", {}),
    ("etmpc_gym/UR5Trigger-v0", {}),
    ("etmpc_gym/PandaTrigger-v0", {}),
    ("etmpc_gym/ManipulatorTrigger-v0", {"robot": "z1"}),
    ("etmpc_gym/TwoLinkArmReachTrigger-v0", {"goal_period": 0.5}),
    ("etmpc_gym/UR5ReachTrigger-v0", {}),
    ("etmpc_gym/PandaReachTrigger-v0", {"task": "track"}),
    ("etmpc_gym/ManipulatorReachTrigger-v0", {"robot": "z1"}),
]


def test_every_trigger_id_is_covered() -> None:
    assert {case[0] for case in TRIGGER_CASES} == {i for i in etmpc_gym.ENV_IDS if "Trigger" in i}


@pytest.mark.parametrize(("env_id", "kwargs"), TRIGGER_CASES)
def test_check_env(env_id: str, kwargs: dict) -> None:
    # The API is under test, not the speed: skip compiling the 6-7 DoF solvers.
    settings = MPCSettings(horizon=4, constants_samples=200, compile=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            env_id,
            mpc_settings=settings,
            disturbance="uniform",
            disturbance_bound=0.001,
            report_timing=False,  # wall-clock solve times would make the infos differ between runs
            **kwargs,
        )
    gym_check_env(env.unwrapped, skip_render_check=True)
    goal = env.unwrapped.nx if "Reach" in env_id else 0  # the reach twins append the goal
    assert env.observation_space.shape == (2 * env.unwrapped.nx + 12 + goal,)


def _run(env: gym.Env, actions) -> tuple[list[dict], np.ndarray]:
    obs, _ = env.reset(seed=0)
    infos, observations = [], [obs]
    for action in actions:
        obs, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        observations.append(obs)
        if terminated or truncated:
            break
    return infos, np.array(observations)


def test_first_step_and_exhausted_plan_force_a_solve() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL)
    infos, _ = _run(env, [HOLD] * 35)
    solved = [i["solved"] for i in infos]
    assert np.flatnonzero(solved).tolist() == [0, 15, 30]
    assert all(infos[k]["forced"] for k in (0, 15, 30))
    assert [i["plan_age"] for i in infos[:17]] == [*range(1, 16), 1, 2]


def test_hold_replays_the_plan_exactly() -> None:
    env = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0",
        mpc_settings=UNTIGHTENED,
        disturbance="uniform",
        disturbance_bound=0.01,
    )
    base = env.unwrapped
    infos, _ = _run(env, [HOLD] * 15)
    plan = base.plan
    applied = np.array([i["applied_input"] for i in infos])
    np.testing.assert_array_equal(applied, plan.u)


# The plan's prediction is one compiled rollout of the plant's RK4 map, the plant steps in Python: the
# nominal prediction error is round-off, documented below this floor (measured: about 1e-15).
E_FLOOR = 1e-12


def test_nominal_prediction_error_is_round_off() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL)
    infos, observations = _run(env, [HOLD] * 35)
    base = env.unwrapped
    assert all(i["prediction_error"] <= E_FLOOR for i in infos)
    assert any(i["solved"] for i in infos[1:])  # a forced solve at exhaustion starts a new rollout
    s = base.obs_slices
    np.testing.assert_allclose(observations[:, s["xhat"]], observations[:, s["x"]], rtol=0, atol=E_FLOOR)


def test_rollout_is_the_plant_map() -> None:
    base = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL).unwrapped
    base.reset(seed=0)
    plant, x = base.torque_env.plant, base.torque_env.state
    rng = np.random.default_rng(0)
    robot = base.torque_env.robot
    u = rng.uniform(robot.u_min, robot.u_max, size=(base.horizon, robot.nu))
    expected = [x]
    for u_k in u:
        expected.append(plant.nominal_step(expected[-1], u_k))
    np.testing.assert_allclose(base.mpc.nominal_rollout(x, u), np.array(expected), rtol=1e-13, atol=1e-13)


def test_nominal_event_triggered_solves_only_at_start_and_exhaustion() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL)
    agent = EventTriggeredMPC(env, rule="discrete", sigma=0.5)
    obs, _ = env.reset(seed=0)
    solves = []
    for _ in range(50):
        action, _ = agent.predict(obs)
        assert action == HOLD or solves == []
        obs, _, _, _, info = env.step(action)
        solves.append(info["solved"])
    assert np.flatnonzero(solves).tolist() == [0, 15, 30, 45]


def test_nominal_continuous_rule_holds_too() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL, time_model="continuous", substeps=4)
    agent = EventTriggeredMPC(env, rule="continuous", sigma=0.5)
    obs, _ = env.reset(seed=0)
    solves = []
    for _ in range(32):
        action, _ = agent.predict(obs)
        obs, _, _, _, info = env.step(action)
        solves.append(info["solved"])
        assert info["prediction_error"] <= E_FLOOR and info["rule_19_lhs"] <= 1e3 * E_FLOOR
    assert np.flatnonzero(solves).tolist() == [0, 15, 30]


def test_rule_terms_match_a_hand_computation() -> None:
    env = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0",
        mpc_settings=UNTIGHTENED,
        disturbance="uniform",
        disturbance_bound=1e-3,
        rule_constants="box",
    )
    base = env.unwrapped
    c = base.mpc.constants
    infos, observations = _run(env, [HOLD] * 3)
    s = base.obs_slices
    goal = base.torque_env.cost.x_goal
    norms = [float(np.linalg.norm(o[s["x"]] - goal)) ** 2 for o in observations[1:4]]
    e = [i["prediction_error"] for i in infos]
    # Step 3: j = 2 since the solve at step 0 ("k - 1"), states x_k, x_{k+1}, x_{k+2}.
    lhs_a = c.L_Z(2, 15) * e[2]
    sum_a = c.alpha_cost * sum(norms)
    assert math.isclose(infos[2]["L_Zj_e_j"], lhs_a, rel_tol=1e-12)
    assert math.isclose(infos[2]["S_j_over_sigma"], sum_a, rel_tol=1e-12)
    assert math.isclose(observations[3][s["ratio_24a"]], min(lhs_a / sum_a, RATIO_CAP), rel_tol=1e-12)
    lhs_b = lhs_a - c.L_Z(1, 15) * e[1]
    assert math.isclose(infos[2]["rule_24b_lhs"], lhs_b, rel_tol=1e-12)
    expected_b = max(min(lhs_b / (c.alpha_cost * norms[0]), RATIO_CAP), -RATIO_CAP)
    assert math.isclose(observations[3][s["ratio_24b"]], expected_b, rel_tol=1e-12)
    assert observations[1][s["ratio_24b"]] == 0.0  # (24b) does not apply at j = 0


def test_reward_has_a_solve_price() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL, solve_penalty=0.5)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(RECOMPUTE)
    assert info["reward_solve"] == -0.5
    assert math.isclose(reward, info["reward_cost"] - 0.5)
    _, reward, _, _, info = env.step(HOLD)
    assert info["reward_solve"] == 0.0 and reward == info["reward_cost"]


def test_same_seed_same_trajectory_and_instants() -> None:
    def run() -> tuple[np.ndarray, list[bool]]:
        env = gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0",
            mpc_settings=SMALL,
            disturbance="uniform",
            disturbance_bound=0.02,
        )
        agent = PeriodicMPC(env, period=3)
        obs, _ = env.reset(seed=5)
        states, solves = [obs], []
        for _ in range(30):
            action, _ = agent.predict(obs)
            obs, _, _, _, info = env.step(action)
            states.append(obs)
            solves.append(info["solved"])
        return np.array(states), solves

    a, b = run(), run()
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]


def test_failed_solve_holds_and_flags() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL)
    base = env.unwrapped
    env.reset(seed=0)
    env.step(RECOMPUTE)
    plan = base.plan
    real = base.mpc.solve
    base.mpc.solve = lambda x, **kw: real(np.full(4, np.nan))
    _, _, _, _, info = env.step(RECOMPUTE)
    assert info["solve_failed"] and info["solved"]
    np.testing.assert_array_equal(info["applied_input"], plan.u[1])
    _, _, _, _, info = env.step(HOLD)
    assert info["forced"]  # after a failure the next step retries


def test_bad_action() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="0 \\(hold\\) or 1 \\(recompute\\)"):
        env.unwrapped.step(2)


def test_make_trigger_env_from_a_torque_env() -> None:
    torque = gym.make("etmpc_gym/UR5-v0", dt=0.05)
    env = make_trigger_env(torque, MPCSettings(horizon=3, constants_samples=100, compile=False))
    assert isinstance(env, TriggerEnv) and env.torque_env is torque.unwrapped
    with pytest.raises(ValueError, match="robot="):
        TriggerEnv()
    with pytest.raises(ValueError, match="solve_penalty"):
        TriggerEnv("two_link", solve_penalty=-1.0, mpc_settings=SMALL)


def test_make_trigger_env_of_a_goal_conditioned_task_is_its_trigger_twin() -> None:
    from etmpc_gym.envs.reach import ReachEnv
    from etmpc_gym.trigger.reach import ReachTriggerEnv

    reach = ReachEnv("two_link", goal_period=1.0)
    env = make_trigger_env(reach, SMALL)
    assert isinstance(env, ReachTriggerEnv) and env.torque_env is reach
    env.reset(seed=0)
    env.step(RECOMPUTE)
    # TriggerEnv itself would follow the robot's own goal while the task moves it: refused, with the fix.
    with pytest.raises(TypeError, match="ReachTriggerEnv"):
        TriggerEnv(env=ReachEnv("two_link"), mpc_settings=SMALL)


@pytest.mark.parametrize("name", ["dual_mode", "cost_check", "observe_rules", "report_timing"])
@pytest.mark.parametrize("value", ["yes", 1, None])
def test_switches_must_be_booleans(name: str, value: object) -> None:
    with pytest.raises(TypeError, match=f"{name} must be True or False"):
        TriggerEnv("two_link", mpc_settings=SMALL, **{name: value})


@pytest.mark.parametrize("hold", ["open_loop", "feedback"])
def test_applied_input_is_not_a_view_of_the_plan(hold: str) -> None:
    env = TriggerEnv("two_link", mpc_settings=SMALL, hold=hold, report_timing=False)
    env.reset(seed=0)
    for action in (RECOMPUTE, HOLD):
        _, _, _, _, info = env.step(action)
        plan = env.plan.u.copy()
        info["applied_input"][:] = 1e3  # a caller's scratch use of its info
        np.testing.assert_array_equal(env.plan.u, plan)


def test_the_rollout_is_built_with_the_environment() -> None:
    # Compiled (or loaded) in __init__, so that the first solve step's check_time does not count it.
    env = TriggerEnv("two_link", mpc_settings=SMALL)
    assert env.torque_env.plant.substeps in env.mpc._rollouts


@pytest.mark.parametrize("bound", [1e300, 5.0])
def test_an_absurd_disturbance_bound_never_raises_and_keeps_observations_finite(bound) -> None:
    # The rules' arithmetic saturates: no OverflowError, no inf or NaN in the observation.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0",
            disturbance="uniform",
            disturbance_bound=bound,
            mpc_settings={"horizon": 4, "compile": False},
        )
        obs, _ = env.reset(seed=0)
        for action in (1, 0, 0, 1, 0, 0, 1):
            obs, reward, terminated, _, _ = env.step(action)
            assert np.all(np.isfinite(obs)) and np.isfinite(reward)
            if terminated:
                break


def test_a_reset_onto_the_goal_gives_finite_ratios() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings={"horizon": 4, "compile": False})
    goal = env.unwrapped.torque_env.cost.x_goal.copy()
    obs, _ = env.reset(seed=0, options={"state": goal})
    for action in (1, 0, 1):
        obs, *_ = env.step(action)
        assert np.all(np.isfinite(obs))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"solve_penalty": "0.1"}, "solve_penalty"),
        ({"solve_penalty": math.nan}, "solve_penalty"),
        ({"solve_penalty": -1.0}, "solve_penalty"),
        ({"solve_penalty": True}, "solve_penalty"),
        ({"curvature_factor": 0.5}, "curvature_factor"),
        ({"curvature_factor": "2"}, "curvature_factor"),
        ({"hold": 1}, "hold"),
        ({"rule_constants": None}, "rule_constants"),
        ({"dual_mode": "yes"}, "dual_mode"),
        ({"observe_rules": 1}, "observe_rules"),
    ],
)
def test_hostile_trigger_arguments_are_refused_by_name_before_the_nmpc_is_built(kwargs, name) -> None:
    with pytest.raises((TypeError, ValueError), match=name):
        TriggerEnv("two_link", **kwargs)


@pytest.mark.parametrize("goal", [np.zeros((2, 2)), "0 0", [0.0, 1j], [0.0, math.inf], [0.0, 0.0, 0.0]])
def test_a_reach_goal_of_another_shape_or_type_is_refused(goal) -> None:
    from etmpc_gym.envs.reach import ReachEnv

    env = ReachEnv("two_link")
    with pytest.raises((TypeError, ValueError), match=r"options\['goal'\]"):
        env.reset(seed=0, options={"goal": goal})
    with pytest.raises(ValueError, match="bogus"):
        env.reset(seed=0, options={"bogus": 1})
    env.reset(seed=0, options={"goal": [0.1, -0.2]})  # a configuration still works


def test_max_hold_forces_a_solve_at_that_plan_age() -> None:
    env = TriggerEnv("two_link", mpc_settings=UNTIGHTENED, max_hold=3, report_timing=False)
    assert env.max_hold == 3
    env.reset(seed=0)
    ages, forced = [], []
    for _ in range(9):
        _, _, _, _, info = env.step(HOLD)
        ages.append(info["plan_age"])
        forced.append(info["forced"])
        assert info["max_hold"] == 3
    assert max(ages) == 3 and forced == [True, False, False] * 3
    for bad in (0, 16, 2.5, True):
        with pytest.raises((TypeError, ValueError), match="max_hold"):
            TriggerEnv("two_link", mpc_settings=UNTIGHTENED, max_hold=bad)


def test_the_tube_holds_no_longer_than_its_robust_bound_covers() -> None:
    # With the feedback tube the robust bound shrinks with the hold's length: the environment solves
    # where the design's bound stops covering the disturbance bound.
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        env = TriggerEnv(
            "two_link", mpc_settings={"tightening": "feedback"}, disturbance="uniform", disturbance_bound=0.03
        )
    mpc = env.mpc
    assert 1 <= env.max_hold < mpc.settings.horizon
    assert env.max_hold == mpc.max_hold(0.03)
    assert mpc.hold_bound(env.max_hold) >= 0.03 > mpc.hold_bound(env.max_hold + 1)
    env.reset(seed=1)
    ages = [env.step(HOLD)[4]["plan_age"] for _ in range(2 * env.max_hold)]
    assert max(ages) == env.max_hold
