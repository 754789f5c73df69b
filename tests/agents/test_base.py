from __future__ import annotations

import inspect

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401
from agents import PeriodicMPC, Policy, TriggerAgent
from etmpc_gym.mpc.controller import NMPCController
from etmpc_gym.mpc.settings import MPCSettings


@pytest.fixture(scope="module")
def env():
    return gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(horizon=15))


def test_a_subclass_without_decide_cannot_be_instantiated(env) -> None:
    class Undecided(TriggerAgent):
        pass

    with pytest.raises(TypeError, match="abstract.*decide"):
        Undecided(env)

    class Always(TriggerAgent):
        def decide(self, observation: np.ndarray) -> bool:
            return True

    agent = Always(env)
    obs = np.zeros(env.observation_space.shape)
    assert agent.predict(obs)[0] == 1
    np.testing.assert_array_equal(agent.predict(np.stack([obs, obs]))[0], [1, 1])


def test_predict_resets_where_an_episode_starts(env) -> None:
    class Counting(TriggerAgent):
        resets = 0

        def reset(self) -> None:
            self.resets += 1

        def decide(self, observation: np.ndarray) -> bool:
            return False

    agent = Counting(env)
    obs = np.zeros((3, *env.observation_space.shape))
    action, state = agent.predict(obs, state="kept", episode_start=np.array([False, True, False]))
    assert agent.resets == 1 and state == "kept" and action.dtype == np.int64
    agent.predict(obs, episode_start=np.zeros(3, bool))
    assert agent.resets == 1


def test_agents_and_the_nmpc_controller_share_the_predict_protocol(env) -> None:
    assert isinstance(PeriodicMPC(env), Policy)
    assert not isinstance(object(), Policy)
    protocol = inspect.signature(Policy.predict).parameters
    for cls in (TriggerAgent, NMPCController):
        parameters = inspect.signature(cls.predict).parameters
        assert list(parameters) == list(protocol), cls
        assert [p.default for p in parameters.values()] == [p.default for p in protocol.values()], cls
