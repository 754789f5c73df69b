"""Faults at the environments' edges: huge states, bad user disturbances, bad dt, bad actions, pickling."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401
from etmpc_gym.disturbance_context import is_state_aware
from etmpc_gym.disturbances import DISTURBANCES, make_disturbance, safe_norm
from etmpc_gym.dynamics import Plant
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings

TINY = MPCSettings(horizon=4, constants_samples=50, compile=False)


def _trigger(**kwargs) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=TINY, **kwargs).unwrapped


@pytest.mark.parametrize("state", [[0, 0, 1e160, 0], [0, 0, 1e300, 0], [1e200, 0, 0, 0], [0, 0, 0, -1.7e308]])
def test_a_huge_finite_state_ends_the_episode(state) -> None:
    env = ManipulatorEnv("two_link")
    env.reset(options={"state": state})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy's own overflow notes
        _, reward, terminated, truncated, info = env.step(env.cost.u_goal)
    assert terminated and info["diverged"] and not truncated
    assert reward == -np.inf or np.isfinite(reward)


def test_a_huge_finite_state_ends_the_trigger_episode() -> None:
    env = _trigger()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env.reset(options={"state": [0, 0, 1e160, 0]})
        _, _, terminated, _, info = env.step(1)
    assert terminated and info["diverged"]


class _User:
    """A user disturbance whose `sample` returns whatever it was given."""

    def __init__(self, value, bound: float = 0.1) -> None:
        self.value, self.bound = value, bound

    def reset(self, rng, dim: int) -> None:
        pass

    def sample(self, rng, t: float):
        return self.value

    def __repr__(self) -> str:
        return "_User()"


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (0.05, r"shape \(\), expected a finite array of shape \(2,\)"),
        (np.array([0.05]), r"shape \(1,\)"),
        (None, "no array|shape"),
        ("ab", "no array"),
        (np.array([np.nan, 0.0]), "non-finite"),
        (np.array([100.0, 0.0]), r"\|\|w\|\| = 100 exceeds its declared bound 0.1"),
    ],
)
def test_a_bad_user_disturbance_names_itself_and_what_it_returned(value, message) -> None:
    env = ManipulatorEnv("two_link", disturbance=_User(value))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=f"disturbance _User\\(\\) returned .*{message}"):
        env.step(env.cost.u_goal)


def test_a_good_user_disturbance_is_applied() -> None:
    env = ManipulatorEnv("two_link", disturbance=_User([0.06, -0.08]))
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.cost.u_goal)
    np.testing.assert_allclose(info["disturbance"], [0, 0, 0.06, -0.08])


# The state-aware adversary is sampled with a state: `tests/test_adversary.py` covers its huge bounds.
@pytest.mark.parametrize(
    "name", [n for n in DISTURBANCES if n != "none" and not is_state_aware(DISTURBANCES[n])]
)
def test_builtin_disturbances_with_a_huge_bound_are_not_zero(name) -> None:
    kwargs = {"rate": 1.0} if name == "impulse" else {}
    disturbance = make_disturbance(name, 1e300, **kwargs)
    rng = np.random.default_rng(0)
    disturbance.reset(rng, 3)
    norms = [safe_norm(disturbance.sample(rng, 0.1 * k + 0.05)) for k in range(5)]
    assert max(norms) > 1e299 and max(norms) <= 1e300 * (1 + 1e-12), norms


@pytest.mark.parametrize("dt", [np.float32(0.05), np.float64(0.05), 0.05, 1, np.int64(1)])
def test_dt_accepts_any_real_number(dt) -> None:
    assert ManipulatorEnv("two_link", dt=dt).dt == pytest.approx(float(dt))
    assert MPCSettings(dt=dt).dt == pytest.approx(float(dt))


@pytest.mark.parametrize("dt", [True, np.True_, "0.05", None, 0.0, -1.0, float("inf")])
def test_dt_refuses_bools_strings_and_bad_values(dt) -> None:
    env = ManipulatorEnv("two_link")
    with pytest.raises(ValueError, match="dt must be"):
        Plant(env.robot.model, dt)
    with pytest.raises(ValueError, match="dt must be"):
        MPCSettings(dt=dt)


@pytest.fixture(scope="module")
def trigger_env() -> gym.Env:
    return _trigger()


@pytest.mark.parametrize("action", [None, "1", b"1", "hold", [0, 1], 0.5, np.nan, object()])
def test_a_bad_trigger_action_is_a_clear_value_error(trigger_env, action) -> None:
    trigger_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be 0 \(hold\) or 1 \(recompute\)"):
        trigger_env.step(action)


@pytest.mark.parametrize("action", [0, 1, np.int64(1), np.array(1), np.array([0]), True, 1.0])
def test_good_trigger_actions(trigger_env, action) -> None:
    trigger_env.reset(seed=0)
    trigger_env.step(action)


def test_pickling_a_trigger_env_says_why_not(trigger_env) -> None:
    with pytest.raises(TypeError, match="cannot be pickled: it holds compiled CasADi solvers"):
        pickle.dumps(trigger_env)
    wrapped = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=TINY)
    with pytest.raises(TypeError, match="build one in each process"):
        pickle.dumps(wrapped)
