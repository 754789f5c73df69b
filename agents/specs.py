"""Agent specs: one string names a triggering agent and the trigger environment it runs on.

    KIND[:VALUES][@OPTION+OPTION...]

| kind | values | agent |
|---|---|---|
| `periodic` | `K` (int >= 1, default 1) | `PeriodicMPC(env, K)` |
| `et` | `SIGMA` in (0, 1) (default 0.5) | `EventTriggeredMPC(env, "discrete", SIGMA)` |
| `et_continuous` | `SIGMA` in (0, 1) (default 0.5) | `EventTriggeredMPC(env, "continuous", SIGMA)` |
| `cost` | `SIGMA[,LEVEL]` (> 0, >= 0; default 1,0) | `EventTriggeredMPC(env, "cost", SIGMA, LEVEL)` |
| `threshold` | `EPS` >= 0 (default 0.01) | `ThresholdTrigger(env, EPS)` |
| `random` | `P` in [0, 1] (default 0.5) | `RandomTrigger(env, P, seed=...)` |
| `learned` | `PATH` | `LearnedTrigger(env, PATH)` (the `rl` extra) |
| `self` | `RULE[,SIGMA[,LEVEL]]` (see below) | `SelfTriggeredMPC(env, RULE, SIGMA, LEVEL)` |
| `every` | `K` (int >= 1, default 1) | `FixedHoldMPC(env, K)`: measure and solve every K steps |

`self` takes `tube` or `cost` (`SIGMA > 0`, `LEVEL >= 0`; default 0.5, 0), `paper[,SIGMA]` (in (0, 1)) or
`ball,RADIUS[,SPREAD]` (`RADIUS > 0`, `SPREAD >= 0`, default 0): the tube rule held to a ball of `RADIUS`
times the disturbance's ultimate scale about the goal, `SelfTriggeredMPC(env, "tube", 0.5, 0, ball=RADIUS,
spread=SPREAD)`.

`self` and `every` are self-triggered agents: they run on the self-triggered twin (`SelfTriggerEnv`, the
spec's `env_options` carry `self_triggered=True`, which `SELF_TRIGGER_KINDS` lists), where one step is a
hold of `k` plant steps without a measurement; `every:K` is that twin's fixed schedule (unlike
`periodic:K`, which measures every step and only skips solves).

Options after `@` choose the trigger environment (joined with `+`, any order):

- hold law: `open_loop` (default) or `feedback`;
- `dual`: dual mode (the local controller inside the terminal region);
- rule constants: `plan` (default), `box` or `terminal`;
- time model of the plant: `discrete` (default) or `continuous`.

`cost` agents always run with the environment's candidate check (`cost_check=True`), and `et_continuous`
with `time_model="continuous"`. Agents that never read the rules' ratios (`RULE_BLIND_KINDS`: periodic,
cost, threshold, random) run with `observe_rules=False`, so that their check time is their own.
Examples: `et:0.5`, `et:0.5@box`, `cost:2,0.1@feedback+dual`,
`threshold:0.02@feedback`. `parse_agent_spec` checks a spec completely (the values' ranges, the options,
a learned model's folder) before anything is built, so that a sweep fails before its first cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from etmpc_gym.envs.reach import TASK_DISTRIBUTION_ARGS

__all__ = [
    "AGENT_KINDS",
    "REACH_ARGS",
    "RULE_BLIND_KINDS",
    "SELF_SPEC_RULES",
    "SELF_TRIGGER_KINDS",
    "SPEC_OPTIONS",
    "AgentSpec",
    "make_agent",
    "make_self_trigger_env",
    "parse_agent_spec",
    "parse_options",
]

AGENT_KINDS = ("periodic", "et", "et_continuous", "cost", "threshold", "random", "learned", "self", "every")
#: The kinds that run on the self-triggered twin of the trigger environment (`self_triggered=True`).
SELF_TRIGGER_KINDS = ("self", "every")
#: The rules of a `self` spec, in order of its first value.
SELF_SPEC_RULES = ("tube", "cost", "paper", "ball")
#: The kinds whose agents never read the rules' ratios: they run with `observe_rules=False` (the
#: trigger environment then skips the plan analysis and the per-step rule updates; same trajectory).
RULE_BLIND_KINDS = ("periodic", "cost", "threshold", "random", "every")
#: The environment arguments that only the goal-conditioned environments (`...Reach...-v0`) take.
REACH_ARGS = frozenset({"task", "goal_period", "goal_tolerance", "track_terminal", *TASK_DISTRIBUTION_ARGS})
#: The options after `@`, by the trigger-environment keyword they set.
SPEC_OPTIONS: dict[str, tuple[str, ...]] = {
    "hold": ("open_loop", "feedback"),
    "dual_mode": ("dual",),
    "rule_constants": ("plan", "box", "terminal"),
    "time_model": ("discrete", "continuous"),
}
_USAGE = (
    "KIND[:VALUES][@OPTIONS] with KIND one of "
    + ", ".join(AGENT_KINDS)
    + " and OPTIONS '+'-joined from open_loop|feedback, dual, plan|box|terminal, discrete|continuous"
)


@dataclass(frozen=True)
class AgentSpec:
    """A parsed agent spec.

    Attributes:
        text: The spec as written.
        kind: One of `AGENT_KINDS`.
        values: The numbers after `:` (defaults filled in); empty for `learned`.
        path: The model folder of a `learned` agent, else `None`.
        env_options: The trigger-environment keywords the spec sets, as sorted `(name, value)` pairs
            (`hold`, `dual_mode`, `rule_constants`, `time_model`, `cost_check`, `observe_rules`);
            agents with equal options share one environment.
    """

    text: str
    kind: str
    values: tuple[float, ...]
    path: str | None
    env_options: tuple[tuple[str, Any], ...]

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """`env_options` as keyword arguments of the trigger environment."""
        return dict(self.env_options)

    def build(self, env: gym.Env, seed: int = 0) -> Any:
        """The agent on `env` (a trigger environment made with `env_kwargs`)."""
        from agents import EventTriggeredMPC, PeriodicMPC, RandomTrigger, ThresholdTrigger

        v = self.values
        if self.kind == "periodic":
            return PeriodicMPC(env, int(v[0]))
        if self.kind == "et":
            return EventTriggeredMPC(env, "discrete", v[0])
        if self.kind == "et_continuous":
            return EventTriggeredMPC(env, "continuous", v[0])
        if self.kind == "cost":
            return EventTriggeredMPC(env, "cost", v[0], v[1])
        if self.kind == "threshold":
            return ThresholdTrigger(env, v[0])
        if self.kind == "random":
            return RandomTrigger(env, v[0], seed=seed)
        if self.kind in SELF_TRIGGER_KINDS:
            from agents.self_triggered import FixedHoldMPC, SelfTriggeredMPC

            if self.kind == "every":
                return FixedHoldMPC(env, int(v[0]))
            rule = SELF_SPEC_RULES[int(v[0])]
            if rule == "ball":
                return SelfTriggeredMPC(env, "tube", 0.5, 0.0, ball=v[1], spread=v[2])
            return SelfTriggeredMPC(env, rule, v[1], v[2] if rule != "paper" else 0.0)
        from agents.learned import LearnedTrigger  # torch loads only when a learned agent is asked for

        return LearnedTrigger(env, self.path)


def parse_agent_spec(text: str) -> AgentSpec:
    """Parse and check an agent spec (see the module docstring for the grammar).

    Raises:
        ValueError: An unknown kind or option, a value out of its range, or a missing learned model;
            the message says what is allowed.
    """
    if not isinstance(text, str) or not text:
        raise ValueError(f"an agent spec must be a non-empty string ({_USAGE}), got {text!r}")
    body, at, options = text.rpartition("@") if "@" in text else (text, "", "")
    kind, _, raw = body.partition(":")
    if kind not in AGENT_KINDS:
        raise ValueError(f"unknown agent {text!r}; use {_USAGE}")
    env = parse_options(options, text) if at else {}
    if kind in SELF_TRIGGER_KINDS:
        if (
            env.get("hold", "open_loop") != "open_loop"
            or env.get("dual_mode")
            or env.get("time_model") == "continuous"
        ):
            raise ValueError(
                f"agent {text!r}: a self-triggered hold runs open loop in discrete time (no feedback, dual "
                "mode or continuous time)"
            )
        env["self_triggered"] = True
        if kind == "self":
            return AgentSpec(text, kind, _self_values(text, raw), None, tuple(sorted(env.items())))
    if kind == "cost":
        env["cost_check"] = True
    if kind in RULE_BLIND_KINDS:
        env["observe_rules"] = False  # the agent never reads the rules' ratios: skip computing them
    if kind == "et_continuous":
        if env.get("time_model", "continuous") != "continuous":
            raise ValueError(f"agent {text!r}: the continuous rule (19) needs the continuous time model")
        env["time_model"] = "continuous"
    if kind == "learned":
        if not raw:
            raise ValueError(f"learned agents need a model folder: learned:PATH (got {text!r})")
        if not Path(raw).exists():
            raise ValueError(f"agent {text!r}: no model at {raw} (a run folder, best/, final/ or a .zip)")
        return AgentSpec(text, kind, (), raw, tuple(sorted(env.items())))
    return AgentSpec(text, kind, _values(text, kind, raw), None, tuple(sorted(env.items())))


def parse_options(options: str, text: str | None = None) -> dict[str, Any]:
    """The trigger-environment keywords of a spec's options, e.g. `"feedback+dual"`.

    Args:
        options: The text after `@`.
        text: The whole spec, for the messages (default: `options`).

    Raises:
        ValueError: An unknown option, or two options that set the same keyword.
    """
    text = options if text is None else text
    env: dict[str, Any] = {}
    for option in options.split("+"):
        key = next((k for k, allowed in SPEC_OPTIONS.items() if option in allowed), None)
        if key is None:
            allowed = ", ".join(o for group in SPEC_OPTIONS.values() for o in group)
            raise ValueError(f"unknown option {option!r} in agent {text!r}; options are {allowed}")
        if key in env:
            raise ValueError(f"agent {text!r} sets {key} twice")
        env[key] = True if key == "dual_mode" else option
    return env


def make_agent(spec: str | AgentSpec, env: gym.Env, seed: int = 0) -> Any:
    """Build the agent of `spec` on `env` (which must have been made with the spec's `env_kwargs`)."""
    parsed = spec if isinstance(spec, AgentSpec) else parse_agent_spec(spec)
    return parsed.build(env, seed)


def _values(text: str, kind: str, raw: str) -> tuple[float, ...]:
    """The numbers of a spec, with defaults, checked against their ranges."""
    defaults = {
        "periodic": (1.0,),
        "et": (0.5,),
        "et_continuous": (0.5,),
        "cost": (1.0, 0.0),
        "threshold": (0.01,),
        "random": (0.5,),
        "every": (1.0,),
    }[kind]
    parts = [p for p in raw.split(",")] if raw else []
    if len(parts) > len(defaults):
        raise ValueError(f"agent {text!r} takes at most {len(defaults)} value(s) after ':'")
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"agent {text!r}: {raw!r} is not a number") from None
    values = (*numbers, *defaults[len(numbers) :])
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"the values of agent {text!r} must be finite")
    first = values[0]
    checks = {
        "periodic": (first >= 1 and first == int(first), "the period must be an integer >= 1"),
        "et": (0 < first < 1, "sigma must be in (0, 1), e.g. et:0.5"),
        "et_continuous": (0 < first < 1, "sigma must be in (0, 1), e.g. et_continuous:0.5"),
        "cost": (first > 0 and values[-1] >= 0, "sigma must be > 0 and the level >= 0"),
        "threshold": (first >= 0, "the threshold must be >= 0, e.g. threshold:0.01"),
        "random": (0 <= first <= 1, "the probability must be in [0, 1], e.g. random:0.3"),
        "every": (first >= 1 and first == int(first), "the hold must be an integer >= 1, e.g. every:2"),
    }
    ok, rule = checks[kind]
    if not ok:
        raise ValueError(f"agent {text!r}: {rule}")
    return values


def _self_values(text: str, raw: str) -> tuple[float, ...]:
    """`(rule index, sigma, level)` of a `self:RULE[,SIGMA[,LEVEL]]` spec, checked (ball: radius, spread)."""
    parts = raw.split(",") if raw else ["tube"]
    rule = parts[0]
    if rule not in SELF_SPEC_RULES:
        raise ValueError(
            f"agent {text!r}: the rule must be one of {', '.join(SELF_SPEC_RULES)}, e.g. self:tube"
        )
    if rule == "ball" and len(parts) < 2:
        raise ValueError(f"agent {text!r}: self:ball takes a radius, e.g. self:ball,3,0.9")
    most = 2 if rule == "paper" else 3
    if len(parts) > most:
        raise ValueError(f"agent {text!r}: self:{rule} takes at most {most - 1} value(s) after the rule")
    try:
        numbers = [float(p) for p in parts[1:]]
    except ValueError:
        raise ValueError(f"agent {text!r}: {raw!r} has a value that is not a number") from None
    defaults = (0.5, 0.0)
    sigma, level = (*numbers, *defaults[len(numbers) :])
    if not (math.isfinite(sigma) and math.isfinite(level)):
        raise ValueError(f"the values of agent {text!r} must be finite")
    if rule == "ball" and not (sigma > 0 and level >= 0):
        raise ValueError(f"agent {text!r}: the radius must be > 0 and the spread >= 0, e.g. self:ball,3,0.9")
    if rule == "paper" and not 0 < sigma < 1:
        raise ValueError(f"agent {text!r}: sigma must be in (0, 1), e.g. self:paper,0.5")
    if rule != "paper" and not (sigma > 0 and level >= 0):
        raise ValueError(f"agent {text!r}: sigma must be > 0 and the level >= 0, e.g. self:tube,0.5,0.2")
    return (float(SELF_SPEC_RULES.index(rule)), sigma, level)


def make_self_trigger_env(robot: str, spec: AgentSpec, **kwargs: Any) -> gym.Env:
    """The environment a spec's agent runs on: the self-triggered twin or the trigger environment.

    With a task's argument among `kwargs` (`task="reach"` or `"track"`, `goal_period`, `spread`, ...:
    `REACH_ARGS`) it is the goal-conditioned one (`...ReachSelfTrigger-v0`, `...ReachTrigger-v0`), else the
    fixed goal's.

    Args:
        robot: Robot name or URDF path.
        spec: The parsed spec.
        **kwargs: Arguments of the environment (`disturbance`, `mpc_settings`, `task`, ...).
    """
    options = spec.env_kwargs
    self_triggered = options.pop("self_triggered", False)
    reach = "Reach" if REACH_ARGS.intersection(kwargs) else ""
    env_id = f"etmpc_gym/Manipulator{reach}{'SelfTrigger' if self_triggered else 'Trigger'}-v0"
    return gym.make(env_id, robot=robot, **kwargs, **options)
