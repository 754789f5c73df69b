from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401
from agents import EventTriggeredMPC, PeriodicMPC, RandomTrigger, ThresholdTrigger
from etmpc_gym.mpc.settings import MPCSettings

SMALL = MPCSettings(horizon=15)


@pytest.fixture(scope="module")
def env():
    return gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL)


def _obs(env, **values) -> np.ndarray:
    base = env.unwrapped
    obs = np.zeros(base.observation_space.shape)
    for key, value in values.items():
        obs[base.obs_slices[key]] = value
    return obs


def test_periodic_decisions(env) -> None:
    agent = PeriodicMPC(env, period=3)
    assert [agent.predict(_obs(env, plan_age=m / 15))[0] for m in range(1, 5)] == [0, 0, 1, 1]
    assert PeriodicMPC(env).predict(_obs(env, plan_age=1 / 15))[0] == 1
    with pytest.raises(ValueError, match="period"):
        PeriodicMPC(env, period=16)


def test_discrete_rule_against_hand_values(env) -> None:
    agent = EventTriggeredMPC(env, rule="discrete", sigma=0.4)
    # (24a): L_Zj e_j = 3, alpha sum = 10 -> ratio 0.3 <= 0.4: hold; 5 / 10 = 0.5 > 0.4: recompute.
    assert agent.predict(_obs(env, ratio_24a=3 / 10))[0] == 0
    assert agent.predict(_obs(env, ratio_24a=5 / 10))[0] == 1
    # (24b) violated alone recomputes.
    assert agent.predict(_obs(env, ratio_24a=0.1, ratio_24b=0.41))[0] == 1
    assert agent.predict(_obs(env, ratio_24a=0.4, ratio_24b=0.4))[0] == 0


def test_continuous_rule_needs_continuous_time(env) -> None:
    with pytest.raises(ValueError, match="time_model='continuous'"):
        EventTriggeredMPC(env, rule="continuous")
    cont = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL, time_model="continuous", substeps=4)
    agent = EventTriggeredMPC(cont, rule="continuous", sigma=0.5)
    assert agent.predict(_obs(cont, ratio_19=0.49))[0] == 0
    assert agent.predict(_obs(cont, ratio_19=0.51))[0] == 1


@pytest.mark.parametrize("sigma", [0.0, 1.0, -0.2, float("nan")])
def test_bad_sigma(env, sigma: float) -> None:
    with pytest.raises(ValueError, match="sigma"):
        EventTriggeredMPC(env, sigma=sigma)


def test_threshold_and_random(env) -> None:
    agent = ThresholdTrigger(env, epsilon=0.1)
    assert agent.predict(_obs(env, e=0.1))[0] == 0
    assert agent.predict(_obs(env, e=0.11))[0] == 1
    batch = np.stack([_obs(env, e=0.05), _obs(env, e=0.5)])
    np.testing.assert_array_equal(agent.predict(batch)[0], [0, 1])
    a, b = RandomTrigger(env, p=0.3, seed=1), RandomTrigger(env, p=0.3, seed=1)
    draws = [a.predict(_obs(env))[0] for _ in range(200)]
    assert draws == [b.predict(_obs(env))[0] for _ in range(200)]
    assert 30 < sum(draws) < 90
    with pytest.raises(ValueError, match="epsilon"):
        ThresholdTrigger(env, epsilon=-1.0)


def test_agents_refuse_torque_envs() -> None:
    with pytest.raises(TypeError, match="trigger environments"):
        PeriodicMPC(gym.make("etmpc_gym/TwoLinkArm-v0"))


def test_sb3_evaluate_policy_runs_an_agent(env) -> None:
    evaluation = pytest.importorskip("stable_baselines3.common.evaluation")
    short = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL, max_episode_steps=20)
    mean, _ = evaluation.evaluate_policy(ThresholdTrigger(short, 0.01), short, n_eval_episodes=1, warn=False)
    assert np.isfinite(mean)


@pytest.mark.parametrize("rule", ["discrete", "continuous", "continuous_printed"])
def test_rules_refuse_an_environment_that_does_not_observe_them(rule: str) -> None:
    # With observe_rules=False every ratio reads 0: the rule would hold for ever, silently.
    blind = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0",
        mpc_settings=SMALL,
        observe_rules=False,
        time_model="continuous" if rule.startswith("continuous") else "discrete",
        substeps=4 if rule.startswith("continuous") else None,
    )
    with pytest.raises(ValueError, match="observe_rules=True"):
        EventTriggeredMPC(blind, rule=rule, sigma=0.5)
    checked = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL, observe_rules=False, cost_check=True
    )
    assert EventTriggeredMPC(checked, rule="cost", sigma=1.0).rule == "cost"  # the check needs no ratios
