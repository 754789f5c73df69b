from __future__ import annotations

import gymnasium as gym
import pytest

from agents import EventTriggeredMPC, PeriodicMPC, RandomTrigger, ThresholdTrigger
from agents.specs import AGENT_KINDS, make_agent, parse_agent_spec
from etmpc_gym.mpc.settings import MPCSettings


def test_defaults_values_and_options() -> None:
    spec = parse_agent_spec("cost:2,0.1@feedback+dual")
    assert spec.kind == "cost" and spec.values == (2.0, 0.1)
    expected = {"hold": "feedback", "dual_mode": True, "cost_check": True, "observe_rules": False}
    assert spec.env_kwargs == expected
    assert parse_agent_spec("cost:2").values == (2.0, 0.0)
    assert parse_agent_spec("periodic").values == (1.0,)
    assert parse_agent_spec("et:0.5@box").env_kwargs == {"rule_constants": "box"}
    assert parse_agent_spec("et_continuous:0.3").env_kwargs == {"time_model": "continuous"}
    # Agents that never read the rules' ratios run without them; the rules' agents keep them.
    for blind in ("periodic:2", "threshold:0.02", "random:0.3", "cost:1"):
        assert parse_agent_spec(blind).env_kwargs["observe_rules"] is False
    assert "observe_rules" not in parse_agent_spec("et:0.5").env_kwargs
    # Options in any order give the same environment.
    assert (
        parse_agent_spec("et:0.5@dual+feedback").env_options
        == parse_agent_spec("et:0.5@feedback+dual").env_options
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("magic:1", "unknown agent 'magic:1'"),
        ("et:1.5", "sigma must be in"),
        ("et:abc", "is not a number"),
        ("periodic:2.5", "integer >= 1"),
        ("periodic:0", "integer >= 1"),
        ("random:2", r"\[0, 1\]"),
        ("threshold:-1", ">= 0"),
        ("cost:0", "sigma must be > 0"),
        ("cost:1,-1", "level >= 0"),
        ("cost:1,2,3", "at most 2"),
        ("et:nan", "finite"),
        ("et:0.5@sideways", "unknown option 'sideways'"),
        ("et:0.5@feedback+open_loop", "sets hold twice"),
        ("et_continuous:0.5@discrete", "continuous time model"),
        ("learned:", "model folder"),
        ("learned:/no/such/folder", "no model at"),
        ("", "non-empty"),
    ],
)
def test_bad_specs_say_what_is_allowed(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_agent_spec(text)


def test_every_kind_is_documented() -> None:
    import agents.specs

    for kind in AGENT_KINDS:
        assert f"`{kind}`" in agents.specs.__doc__


def test_build_on_a_matching_environment() -> None:
    settings = MPCSettings(horizon=5)
    spec = parse_agent_spec("cost:2,0.1@feedback+dual")
    env = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0",
        mpc_settings=settings,
        disturbance="uniform",
        disturbance_bound=0.01,
        **spec.env_kwargs,
    )
    agent = make_agent(spec, env)
    assert isinstance(agent, EventTriggeredMPC) and agent.rule == "cost" and agent.level == 0.1
    assert env.unwrapped.hold_mode == "feedback" and env.unwrapped.dual_mode
    assert isinstance(make_agent("periodic:3", env), PeriodicMPC)
    assert isinstance(make_agent("threshold:0.02", env), ThresholdTrigger)
    assert isinstance(make_agent("random:0.3", env, seed=4), RandomTrigger)


def test_self_ball_spec() -> None:
    from agents.specs import parse_agent_spec

    spec = parse_agent_spec("self:ball,3,0.9")
    assert spec.kind == "self" and spec.values == (3.0, 3.0, 0.9)
    assert dict(spec.env_options).get("self_triggered") is True
    for bad in ("self:ball", "self:ball,0", "self:ball,3,-1", "self:ball,1,2,3"):
        with pytest.raises(ValueError, match="self:ball"):
            parse_agent_spec(bad)
