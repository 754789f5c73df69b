"""Self-triggering agents: the certified hold's tube holds under sampled and adversarial disturbances."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.self_triggered import FixedHoldMPC, SelfTriggeredMPC
from agents.specs import make_agent, make_self_trigger_env, parse_agent_spec
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings

KWARGS = {
    "disturbance": "uniform",
    "disturbance_bound": 0.01,
    "mpc_settings": MPCSettings(horizon=6),
    "report_timing": False,
}


@pytest.fixture(scope="module")
def env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make("etmpc_gym/TwoLinkArmSelfTrigger-v0", **KWARGS).unwrapped


def test_bad_arguments(env):
    with pytest.raises(ValueError, match="k must be an integer"):
        FixedHoldMPC(env, 7)
    with pytest.raises(ValueError, match="rule must be one of"):
        SelfTriggeredMPC(env, "nope")
    with pytest.raises(ValueError, match="sigma"):
        SelfTriggeredMPC(env, "paper", 1.5)
    with pytest.raises(ValueError, match="level"):
        SelfTriggeredMPC(env, "tube", 0.5, -1.0)
    with pytest.raises(TypeError, match="SelfTriggerEnv"), warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        FixedHoldMPC(gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(horizon=6)), 1)


def _adversarial_hold(env, k, b, sign_seed):
    """Hold `k` steps with the disturbance at the bound, pushing each step along the tube's growth."""
    plant = env.torque_env.plant
    x = env.trigger._x.copy()
    u = env.plan_inputs
    xhat = env.plan_states
    rng = np.random.default_rng(sign_seed)
    nv = env.torque_env.robot.nv
    errors = []
    for j in range(k):
        nominal = plant.nominal_step(x, u[j])
        # push the velocity error away from the prediction (or in a random direction at the bound)
        direction = (x - xhat[j])[-nv:] if j and rng.random() < 0.7 else rng.normal(size=nv)
        norm = np.linalg.norm(direction)
        w = 0.01 * direction / norm if norm > 0 else np.zeros(nv)
        x = nominal.copy()
        x[-nv:] += w
        errors.append(np.abs(x - xhat[j + 1]))
    return np.array(errors)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), level=st.sampled_from([0.0, 0.1, 0.3, 1.0]), warm=st.integers(0, 6))
def test_certified_hold_tube_contains_sampled_and_adversarial_errors(env, seed, level, warm):
    agent = SelfTriggeredMPC(env, "tube", 0.5, level)
    obs, _ = env.reset(seed=seed)
    for _ in range(warm):  # some decisions along the episode, not only the first
        obs, *_ = env.step(agent.predict(obs)[0])
    k = agent.hold()
    assert 1 <= k <= env.max_hold
    b = agent.certificate.last.get("b")
    if b is None:
        return
    lower, upper = env.torque_env.robot.x_min, env.torque_env.robot.x_max
    # adversarial: at the bound, growing the error, from the decision state (a model of the plant)
    errors = _adversarial_hold(env, k, b, seed)
    assert np.all(errors <= b[1 : k + 1] + 1e-12)
    # sampled: the plant itself
    _, _, _, _, info = env.step(k - 1)
    states = info["states"]
    assert np.all(states >= lower - 1e-12) and np.all(states <= upper + 1e-12)
    assert info["max_violation_X"] == 0.0 and info["max_violation_U"] == 0.0


@pytest.fixture(scope="module")
def adversarial_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make(
            "etmpc_gym/TwoLinkArmSelfTrigger-v0",
            **{**KWARGS, "disturbance": "adversarial", "mpc_settings": MPCSettings(horizon=8)},
            episode_steps=30,
        ).unwrapped


def _certified_holds_stay_in_x_and_u(env, agent, seed):
    """Run an episode; every hold the certificate lengthened (`k >= 2`) stays in X and its inputs in U."""
    obs, _ = env.reset(seed=seed)
    lengthened = 0
    while True:
        valid = env.decision_valid
        action, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        if valid and info["k"] >= 2:
            lengthened += 1
            assert info["max_violation_X"] == 0.0, (seed, info["k"], info["violation_X"])
            assert info["max_violation_U"] == 0.0, (seed, info["k"], info["violation_U"])
        if terminated or truncated:
            return lengthened


AGENTS = {
    "tube": {"rule": "tube", "sigma": 0.5, "level": 0.3},
    "cost": {"rule": "cost", "sigma": 0.9, "level": 0.12},
    "ball": {"rule": "tube", "sigma": 0.5, "ball": 3.5, "spread": 2.0},
}


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), name=st.sampled_from(sorted(AGENTS)))
def test_certified_holds_never_leave_x_or_u_under_the_adversary(adversarial_env, seed, name):
    agent = SelfTriggeredMPC(adversarial_env, **AGENTS[name])
    _certified_holds_stay_in_x_and_u(adversarial_env, agent, seed)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), name=st.sampled_from(sorted(AGENTS)))
def test_certified_holds_never_leave_x_or_u_under_sampled_disturbances(env, seed, name):
    _certified_holds_stay_in_x_and_u(env, SelfTriggeredMPC(env, **AGENTS[name]), seed)


def test_ball_holds_longer_far_from_the_goal_and_checks_its_arguments(env):
    with pytest.raises(ValueError, match="ball must be None or a finite number > 0"):
        SelfTriggeredMPC(env, "tube", ball=0.0)
    with pytest.raises(ValueError, match="spread must be a finite number >= 0"):
        SelfTriggeredMPC(env, "tube", ball=3.0, spread=-0.1)
    plain = SelfTriggeredMPC(env, "tube", 0.5, 0.0)
    ball = SelfTriggeredMPC(env, "tube", 0.5, 0.0, ball=3.0, spread=2.0)
    env.reset(seed=5)
    # the ball only adds holds: wherever the decrease certifies k, the ball's rule certifies at least k
    for _ in range(8):
        k_plain, k_ball = plain.hold(), ball.hold()
        assert k_ball >= k_plain
        assert k_ball <= ball.certificate.last.get("k_F", 1) or k_ball == 1
        _, _, terminated, truncated, _ = env.step(k_ball - 1)
        if terminated or truncated:
            break


def test_realised_error_inside_tube(env):
    agent = SelfTriggeredMPC(env, "tube", 0.5, 1.0)
    for seed in (11, 23):
        obs, _ = env.reset(seed=seed)
        for _ in range(10):
            xhat = env.plan_states.copy()
            k = agent.hold()
            b = agent.certificate.last.get("b")
            obs, _, terminated, truncated, info = env.step(k - 1)
            if b is not None and info["steps"] == k:
                err = np.abs(info["states"] - xhat[: info["steps"] + 1])
                assert np.all(err <= b[: info["steps"] + 1] + 1e-12)
            if terminated or truncated:
                break


def test_levels_trade_holds_for_bound(env):
    def holds(agent):
        obs, _ = env.reset(seed=37)
        ks = []
        for _ in range(30):
            obs, _, terminated, truncated, info = env.step(agent.predict(obs)[0])
            ks.append(info["k"])
            if terminated or truncated:
                break
        return np.mean(ks)

    assert holds(SelfTriggeredMPC(env, "tube", 0.5, 0.0)) <= holds(SelfTriggeredMPC(env, "tube", 0.5, 1.0))
    assert holds(FixedHoldMPC(env, 3)) == 3


def test_specs_build_self_agents(env):
    for text, cls in (
        ("self:tube,0.5,0.2", SelfTriggeredMPC),
        ("self:paper,0.5", SelfTriggeredMPC),
        ("every:2", FixedHoldMPC),
    ):
        spec = parse_agent_spec(text)
        assert spec.env_kwargs["self_triggered"] is True
        agent = make_agent(spec, env)
        assert isinstance(agent, cls)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        built = make_self_trigger_env("two_link", parse_agent_spec("every:2"), **KWARGS)
    assert built.unwrapped.max_hold == 6
    with warnings.catch_warnings():  # a task's argument: the goal-conditioned twin and trigger environment
        warnings.simplefilter("ignore", GuaranteeWarning)
        twin = make_self_trigger_env("two_link", parse_agent_spec("every:2"), task="track", **KWARGS)
        trigger = make_self_trigger_env("two_link", parse_agent_spec("periodic:2"), goal_period=1.0, **KWARGS)
    assert (
        type(twin.unwrapped).__name__ == "ReachSelfTriggerEnv"
        and twin.unwrapped.torque_env.task_mode == "track"
    )
    assert type(trigger.unwrapped).__name__ == "ReachTriggerEnv"


def test_learned_self_trigger_trains_on_discrete_k(tmp_path):
    pytest.importorskip("stable_baselines3")
    from agents.learned import LearnedTrigger, TrainConfig, train

    config = TrainConfig(
        env_id="etmpc_gym/TwoLinkArmSelfTrigger-v0",
        env_kwargs={**KWARGS, "episode_steps": 30, "max_hold": 4},
        algo="dqn",
        total_timesteps=64,
        n_envs=1,
        eval_freq=0,
        checkpoint_freq=0,
        algo_kwargs={
            "learning_starts": 16,
            "buffer_size": 500,
            "train_freq": 4,
            "target_update_interval": 16,
        },
        tensorboard=False,
    )
    result = train(config, tmp_path / "run")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make("etmpc_gym/TwoLinkArmSelfTrigger-v0", **KWARGS, max_hold=4).unwrapped
    agent = LearnedTrigger(env, result.model)
    obs, _ = env.reset(seed=1)
    action, _ = agent.predict(obs)
    assert 0 <= int(action) < 4
    env.step(action)


def test_feedback_candidate_certifies_at_least_the_open_loop_one_here(env):
    closed = SelfTriggeredMPC(env, "tube", 0.9, 0.1)
    opened = SelfTriggeredMPC(env, "tube", 0.9, 0.1, candidate="open_loop")
    obs, _ = env.reset(seed=11)
    pairs = []
    for _ in range(12):
        pairs.append((closed.hold(), opened.hold()))
        obs, *_ = env.step(0)
    assert all(1 <= a <= env.max_hold and 1 <= b <= env.max_hold for a, b in pairs)
    assert sum(a for a, _ in pairs) >= sum(b for _, b in pairs)


# -- tracking a moving reference: the certificate against the moving terminal ingredients -------------
TRACK = {**KWARGS, "task": "track", "track_terminal": "moving", "episode_steps": 30}


def _make_track(**kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make("etmpc_gym/TwoLinkArmReachSelfTrigger-v0", **{**TRACK, **kwargs}).unwrapped


@pytest.fixture(scope="module")
def track_env():
    return _make_track()


@pytest.fixture(scope="module")
def track_adversarial_env():
    return _make_track(disturbance="adversarial", mpc_settings=MPCSettings(horizon=8))


def test_the_certificate_needs_the_moving_terminal_set_while_tracking(track_env):
    from etmpc_gym.envs.reach import ReachEnv

    assert track_env.trigger.track_terminal == "moving"
    SelfTriggeredMPC(track_env, "tube")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        wrapped = gym.make(
            "etmpc_gym/ManipulatorReachSelfTrigger-v0",
            env=ReachEnv("two_link", task="track", disturbance="uniform", disturbance_bound=0.01),
            mpc_settings=MPCSettings(horizon=6),
            track_terminal="moving",
        ).unwrapped
    assert wrapped.trigger.track_terminal == "moving"
    for cost_only in (_make_track(track_terminal="cost"), _make_track(track_terminal=None)):
        assert cost_only.trigger.track_terminal == "cost"  # the default: the terminal cost only
        for rule in ("tube", "cost"):
            with pytest.raises(ValueError, match="track_terminal='moving'"):
                SelfTriggeredMPC(cost_only, rule)
        # every:K and the paper's rule need no terminal set
        assert FixedHoldMPC(cost_only, 2).hold() == 2
        SelfTriggeredMPC(cost_only, "paper", 0.5)


def _episode(env, agent, seed):
    obs, _ = env.reset(seed=seed)
    ks, states = [], []
    while True:
        obs, _, terminated, truncated, info = env.step(agent.predict(obs)[0])
        ks.append(info["steps"])
        states.append(info["states"])
        if terminated or truncated:
            return ks, np.concatenate(states)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), name=st.sampled_from(sorted(AGENTS)))
def test_tracking_certified_holds_never_leave_x_or_u_under_sampled_disturbances(track_env, seed, name):
    assert _certified_holds_stay_in_x_and_u(track_env, SelfTriggeredMPC(track_env, **AGENTS[name]), seed) >= 1


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), name=st.sampled_from(sorted(AGENTS)))
def test_tracking_certified_holds_never_leave_x_or_u_under_the_adversary(track_adversarial_env, seed, name):
    agent = SelfTriggeredMPC(track_adversarial_env, **AGENTS[name])
    assert _certified_holds_stay_in_x_and_u(track_adversarial_env, agent, seed) >= 1


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), level=st.sampled_from([0.0, 1e-4, 0.3]), warm=st.integers(0, 5))
def test_tracking_hold_tube_contains_sampled_and_adversarial_errors(track_env, seed, level, warm):
    agent = SelfTriggeredMPC(track_env, "tube", 0.5, level)
    obs, _ = track_env.reset(seed=seed)
    for _ in range(warm):
        obs, _, terminated, truncated, _ = track_env.step(agent.predict(obs)[0])
        if terminated or truncated:  # the short episode ended: no decision left to check
            return
    k = agent.hold()
    b = agent.certificate.last.get("b")
    if b is None:
        return
    assert np.all(_adversarial_hold(track_env, k, b, seed) <= b[1 : k + 1] + 1e-12)
    info = track_env.step(k - 1)[4]
    robot = track_env.torque_env.robot
    assert np.all(info["states"] >= robot.x_min - 1e-12) and np.all(info["states"] <= robot.x_max + 1e-12)
    assert info["max_violation_X"] == 0.0 and info["max_violation_U"] == 0.0


def test_tracking_same_seed_same_trajectory(track_env):
    for name in ("tube", "cost"):
        agent = SelfTriggeredMPC(track_env, **AGENTS[name])
        first, again, other = (_episode(track_env, agent, seed) for seed in (5, 5, 6))
        assert first[0] == again[0] and np.array_equal(first[1], again[1])
        assert not np.array_equal(first[1][: len(other[1])], other[1][: len(first[1])])
        assert sum(first[0]) == TRACK["episode_steps"] and max(first[0]) >= 2  # it does hold


def test_tracking_certificate_costs_the_ocp_it_certifies_for():
    """Without a disturbance the hold lands on the prediction: the next OCP's optimum is at most the
    candidate's cost the certificate computed for it, and the plan's cost is the solver's."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            "etmpc_gym/TwoLinkArmReachSelfTrigger-v0",
            task="track",
            disturbance="none",
            mpc_settings=MPCSettings(horizon=6, disturbance_bound=0.01),
            report_timing=False,
            episode_steps=40,
            track_terminal="moving",
        ).unwrapped
    agent = SelfTriggeredMPC(env, "cost", 0.9, 0.12)
    env.reset(seed=3)
    checked = 0
    while True:
        k = agent.hold()
        last = agent.certificate.last
        assert last["J"] == pytest.approx(env.trigger.plan.cost, rel=1e-6, abs=1e-12)
        candidate = float(last["candidate_cost"][k]) if k >= 2 else None
        _, _, terminated, truncated, info = env.step(k - 1)
        if terminated or truncated:
            break
        if candidate is not None and info["steps"] == k and env.decision_valid:
            assert env.trigger.plan.cost <= candidate * (1 + 1e-6) + 1e-12
            checked += 1
    assert checked >= 3
