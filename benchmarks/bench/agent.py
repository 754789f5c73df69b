"""The agents of `etmpc bench`: built-in specs and user factories `package.module:factory`."""

from __future__ import annotations

import importlib
import inspect
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.bench.tasks import TaskSet, make_env
from benchmarks.checks import agent_spec, learned_model

__all__ = [
    "BUILTIN_AGENTS",
    "DEFAULT_AGENTS_OF",
    "FACTORY",
    "SELF_TRIGGERED_AGENTS",
    "BenchAgent",
    "check_agent",
    "check_model",
    "check_predict",
    "module_fingerprint",
    "parse_bench_agent",
    "resolve_factory",
]

#: The scoreboard's agents (the table of docs/benchmark.md): periodic, every-k, thresholds, random, the
#: paper's rule, the certified cost check and the hold modes.
BUILTIN_AGENTS = (
    "periodic:1",
    "periodic:2",
    "periodic:4",
    "threshold:0.005",
    "threshold:0.02",
    "threshold:0.02@feedback+dual",
    "random:0.3",
    "et:0.5",
    "et:0.5@feedback",
    "et:0.5@feedback+dual",
    "cost:2,0.1@feedback+dual",
    "cost:1,0.1@open_loop+dual",
)
#: The self-triggered agents v2's scoreboard adds (on each task's self-triggered twin): the fixed schedule,
#: the tube's certified hold and the cost certificate (`agents.specs`).
SELF_TRIGGERED_AGENTS = ("every:2", "every:3", "self:tube,0.5,0.3", "self:cost,0.9,0.12")
#: The scoreboard of each task set by name (`BUILTIN_AGENTS` for the others).
DEFAULT_AGENTS_OF = {"etmpc-bench-v2": BUILTIN_AGENTS + SELF_TRIGGERED_AGENTS}
#: A user factory's path, `package.module:factory`.
FACTORY = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")


# -- agents ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BenchAgent:
    """An agent of the benchmark: a built-in spec or a user factory `package.module:factory`."""

    text: str
    factory: bool

    def env_options(self) -> dict[str, Any]:
        """The trigger-environment options of a built-in spec (a factory gets the default environment)."""
        if self.factory:
            return {}
        from agents.specs import parse_agent_spec

        return parse_agent_spec(self.text).env_kwargs

    def model_path(self) -> str | None:
        """The model folder of a `learned:` spec, else `None`."""
        if self.factory:
            return None
        from agents.specs import parse_agent_spec

        return parse_agent_spec(self.text).path

    def source_fingerprint(self) -> str | None:
        """sha256 (16 hex digits) of a factory's module source, else `None`: an edit makes new cells."""
        if not self.factory:
            return None
        return module_fingerprint(self.text.partition(":")[0])

    def build(self, env: Any, seed: int) -> Any:
        """The agent on `env`, with a `reset()` (a factory's object may lack one)."""
        if not self.factory:
            from agents.specs import parse_agent_spec

            return parse_agent_spec(self.text).build(env, seed)
        return _Adapter(resolve_factory(self.text)(env), self.text)


class _Adapter:
    """A factory's object as an agent: deterministic `predict` when it takes the flag, `reset` if any."""

    def __init__(self, inner: Any, text: str) -> None:
        check_predict(inner, text)
        self.inner = inner
        try:
            self._deterministic = "deterministic" in inspect.signature(inner.predict).parameters
        except (TypeError, ValueError):
            self._deterministic = False

    def reset(self) -> None:
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()

    def predict(self, obs: Any) -> tuple[Any, Any]:
        if self._deterministic:
            return self.inner.predict(obs, deterministic=True)
        return self.inner.predict(obs)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def check_predict(obj: Any, text: str) -> None:
    """Make sure a factory's result has a callable `predict`.

    Raises:
        ValueError: It has none.
    """
    if not callable(getattr(obj, "predict", None)):
        raise ValueError(
            f"agent {text!r}: the factory returned a {type(obj).__name__} without a predict(obs) method; "
            "it must return an object with SB3's predict(obs) -> (action, state)"
        )


def resolve_factory(text: str) -> Callable[[Any], Any]:
    """Import `package.module` and return its callable `factory`.

    Raises:
        ValueError: The module does not import, has no such attribute, or it is not callable.
    """
    module_name, _, attribute = text.partition(":")
    if "" not in sys.path and str(Path.cwd()) not in sys.path:
        sys.path.insert(0, str(Path.cwd()))  # like `python -m`: modules of the current folder import
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"agent {text!r}: cannot import module {module_name!r} ({err})") from None
    except Exception as err:  # the module's own code fails: its error in one line, not a traceback
        raise ValueError(
            f"agent {text!r}: importing module {module_name!r} raised "
            f"{type(err).__name__}: {_first_line(err)}"
        ) from None
    factory = getattr(module, attribute, None)
    if factory is None:
        raise ValueError(f"agent {text!r}: module {module_name!r} has no attribute {attribute!r}")
    if not callable(factory):
        raise ValueError(f"agent {text!r}: {attribute!r} is a {type(factory).__name__}, not a callable")
    return factory


def module_fingerprint(module_name: str) -> str:
    """sha256 (16 hex digits) of the source file of `module_name`, read from disk now (not imported).

    A package hashes its `__init__.py`; a module without a source file (compiled, built-in) hashes its
    name only, since nothing on disk says what runs.

    Raises:
        ValueError: The module cannot be found.
    """
    import hashlib
    import importlib.util

    if "" not in sys.path and str(Path.cwd()) not in sys.path:
        sys.path.insert(0, str(Path.cwd()))
    try:
        spec = importlib.util.find_spec(module_name)
    except (ImportError, ValueError) as err:
        raise ValueError(f"cannot find module {module_name!r} ({err})") from None
    if spec is None:
        raise ValueError(f"cannot find module {module_name!r}")
    digest = hashlib.sha256(module_name.encode())
    origin = Path(spec.origin) if spec.origin and spec.has_location else None
    if origin is not None and origin.is_file():
        digest.update(origin.read_bytes())
    return digest.hexdigest()[:16]


def parse_bench_agent(text: str) -> BenchAgent:
    """Tell a built-in spec from a factory path (no import, no environment).

    Raises:
        ValueError: Neither a known agent kind nor `package.module:factory`.
    """
    from agents.specs import AGENT_KINDS, parse_agent_spec

    kind = text.partition(":")[0].partition("@")[0]
    if kind in AGENT_KINDS:
        parse_agent_spec(text)  # the spec's own errors
        return BenchAgent(text, False)
    if FACTORY.match(text):
        return BenchAgent(text, True)
    raise ValueError(
        f"agent {text!r} is neither a built-in spec (KIND[:VALUES][@OPTIONS], KIND one of "
        f"{', '.join(AGENT_KINDS)}) nor a factory path package.module:factory"
    )


def check_model(text: str, path: str, taskset: TaskSet) -> None:
    """Make sure a `learned:` agent's model runs on the task set's robots (`benchmarks.checks.learned_model`).

    Raises:
        ValueError: A model set without some robot's model, no model at `path`, or a single model of a
            robot the task set does not run.
    """
    from etmpc_gym.robots import load_robot

    robots = dict.fromkeys(task.robot for task in taskset.tasks)
    learned_model(text, path, [load_robot(robot).name for robot in robots])


def check_agent(agent: BenchAgent, taskset: TaskSet) -> None:
    """Check an agent completely before any cell runs.

    A spec goes through `benchmarks.checks.agent_spec`; a factory is imported, called on the default
    environment of the set's first task, and its result checked for `predict`.

    Raises:
        ValueError: A bad spec, an unresolvable factory, or one whose result has no `predict`.
    """
    if not agent.factory:
        agent_spec(agent.text, taskset.settings().horizon)
        path = agent.model_path()
        if path is not None:
            check_model(agent.text, path, taskset)
        return
    factory = resolve_factory(agent.text)
    env = make_env(taskset.tasks[0], taskset)
    try:
        obj = factory(env)
    except ValueError as err:
        raise ValueError(
            f"agent {agent.text!r}: the factory refused {taskset.tasks[0].name}: {_first_line(err)}"
        ) from None
    except Exception as err:  # a factory that crashes is bad input of the run, reported in one line
        raise ValueError(
            f"agent {agent.text!r}: the factory raised {type(err).__name__} on {taskset.tasks[0].name}: "
            f"{_first_line(err)}"
        ) from None
    finally:
        env.close()
    check_predict(obj, agent.text)
