"""The trigger environments' interface: the action's decoding, the observation's layout and assembly."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.interface import (
    OBS_NAMES,
    STEP_INFO_KEYS,
    decode_action,
    observation,
    observation_layout,
)
from etmpc_gym.trigger.rules import RULE_INFO_KEYS


@pytest.mark.parametrize(
    ("action", "recompute"),
    [
        (0, False),
        (1, True),
        (np.int64(1), True),
        (np.int32(0), False),
        (True, True),
        (1.0, True),
        (np.float32(0.0), False),
        (np.array(1), True),
        (np.array([0]), False),
        ([1], True),
    ],
)
def test_every_form_of_0_and_1_is_decoded(action: object, recompute: bool) -> None:
    assert decode_action(action) is recompute


@pytest.mark.parametrize("action", [2, -1, np.int64(3), 0.5, math.nan, "1", b"0", None, np.array([0, 1])])
def test_anything_else_is_refused_with_what_is_allowed(action: object) -> None:
    with pytest.raises(ValueError, match=r"0 \(hold\) or 1 \(recompute\)"):
        decode_action(action)


def test_layout_and_assembly_agree() -> None:
    space, slices = observation_layout(4)
    assert space.shape == (8 + len(OBS_NAMES),)
    x, xhat, scalars = [1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [float(i) for i in range(len(OBS_NAMES))]
    obs = observation(x, xhat, *scalars)
    assert obs.dtype == np.float64 and space.contains(obs)
    np.testing.assert_array_equal(obs[slices["x"]], x)
    np.testing.assert_array_equal(obs[slices["xhat"]], xhat)
    assert [obs[slices[name]] for name in OBS_NAMES] == scalars


@pytest.mark.parametrize("kwargs", [{}, {"time_model": "continuous", "cost_check": True}])
def test_a_step_adds_the_documented_info_keys_in_order(kwargs: dict) -> None:
    """`info` is the torque environment's keys, then `STEP_INFO_KEYS` in order, on solves and holds."""
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(horizon=15), **kwargs)
    torque = env.unwrapped.torque_env
    torque_keys = list(torque.step(np.zeros(torque.robot.nu))[4])
    env.reset(seed=0)
    for action in (1, 0, 0):
        info = env.step(action)[4]
        assert list(info) == [*torque_keys, *STEP_INFO_KEYS]
        assert info["solved"] is (action == 1) and not info["solve_failed"]
        rules = dict(zip(RULE_INFO_KEYS, env.unwrapped.rules.terms))
        assert {key: info[key] for key in RULE_INFO_KEYS} == rules == env.unwrapped.rules.info
