"""Hostile arguments, reset options and actions for the torque environment: a clear error or a valid run."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from etmpc_gym.disturbances import BallUniform
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.robots import load_robot

ROBOT = load_robot("two_link")
HOSTILE = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.complex_numbers(max_magnitude=1e3),
    st.text(max_size=6),
    st.lists(st.floats(allow_nan=True), max_size=5),
    st.dictionaries(st.sampled_from(["rate", "bogus", "frequency"]), st.floats(), max_size=2),
    st.just(BallUniform),  # a class where an object is expected
    st.just(np.ma.masked_array([1.0, 2.0], mask=[True, False])),
)
ARGUMENTS = (
    "dt",
    "time_model",
    "substeps",
    "disturbance",
    "disturbance_bound",
    "disturbance_target",
    "disturbance_kwargs",
    "Q",
    "R",
    "reset_noise_scale",
    "start_fraction",
    "safety_factor",
    "render_mode",
    "width",
    "height",
)
#: Arguments whose message names another (a bound belongs to its disturbance and the other way round).
ALIASES = {
    "disturbance": ("disturbance",),
    "disturbance_bound": ("disturbance_bound", "disturbance", "bound"),
    "disturbance_kwargs": ("disturbance_kwargs", "disturbance", "bad arguments"),
    "substeps": ("substeps",),
}


def _run(env: ManipulatorEnv) -> None:
    obs, _ = env.reset(seed=0)
    for _ in range(2):
        obs, reward, terminated, _, info = env.step(np.zeros(ROBOT.nv))
        # a state that leaves the envelope (a huge start noise) ends the episode; nothing else is non-finite
        assert terminated or (np.all(np.isfinite(obs)) and math.isfinite(reward)), info
        if terminated:
            break


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(ARGUMENTS), value=HOSTILE)
def test_every_argument_is_taken_or_refused_by_name(name, value) -> None:
    kwargs = {name: value}
    if name in ("disturbance_bound", "disturbance_kwargs") and value is not None:
        kwargs.setdefault("disturbance", "uniform")
        kwargs.setdefault("disturbance_bound", 0.01)
    if name == "substeps":
        kwargs["time_model"] = "continuous"
    try:
        env = ManipulatorEnv(ROBOT, **kwargs)
    except (ValueError, TypeError) as err:
        names = ALIASES.get(name, (name,))
        assert any(n in str(err) for n in names), f"{name}={value!r}: {err}"
        return
    _run(env)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"disturbance": BallUniform}, "got the class BallUniform itself"),
        ({"disturbance": "uniform", "disturbance_bound": True}, "disturbance_bound must be a real number"),
        ({"time_model": "continuous", "substeps": 10**7}, "substeps must be at most"),
        ({"reset_noise_scale": "0.1"}, "reset_noise_scale must be a real number"),
        ({"width": 10**6}, "width must be an integer in"),
        ({"disturbance_kwargs": [1]}, "disturbance_kwargs must be a dict"),
    ],
)
def test_the_reported_arguments_are_refused(kwargs, message) -> None:
    with pytest.raises((ValueError, TypeError), match=message):
        ManipulatorEnv(ROBOT, **kwargs)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"bogus": 1}, "unknown reset option\\(s\\) 'bogus'; the options are 'state'"),
        ({"state": np.zeros((2, 2))}, "options\\['state'\\] must have shape \\(4,\\)"),
        ({"state": "0 0 0 0"}, "options\\['state'\\] must be a vector"),
        ({"state": [0, 0, 0, 1j]}, "options\\['state'\\] must be a vector"),
        ({"state": [0.0, 0.0, 0.0, math.nan]}, "options\\['state'\\] must be finite"),
        ([("state", 1)], "reset options must be a dict"),
    ],
)
def test_bad_reset_options_are_refused(options, message) -> None:
    env = ManipulatorEnv(ROBOT)
    with pytest.raises((ValueError, TypeError), match=message):
        env.reset(options=options)


@pytest.mark.parametrize(
    "action",
    [
        "1.0 2.0",
        ["1", "2"],
        np.array([1 + 1j, 0]),
        np.ma.masked_array([1.0, 2.0], mask=[False, True]),
        np.array([True, False]),
        np.zeros((1, 2)),
        None,
    ],
)
def test_bad_actions_are_refused_by_name(action) -> None:
    env = ManipulatorEnv(ROBOT)
    env.reset(seed=0)
    with pytest.raises((ValueError, TypeError), match="action"):
        env.step(action)


def test_good_actions_of_every_kind_still_work() -> None:
    env = ManipulatorEnv(ROBOT)
    env.reset(seed=0)
    for action in ([0, 0], (0.5, -0.5), np.zeros(2, np.float32), np.zeros(2), np.zeros(2, np.int64)):
        obs, *_ = env.step(action)
        assert np.all(np.isfinite(obs))
