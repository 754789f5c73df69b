"""Checks of the command line's arguments, run before any work starts.

Each check raises `ValueError` (or gymnasium's `DependencyNotInstalled` for a missing extra) with one line
that names the argument, what was wrong and what is allowed; `etmpc` turns it into exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path

__all__ = [
    "RL_EXTRA",
    "agent_spec",
    "backend_available",
    "explicit_options",
    "learned_model",
    "output_dir",
    "parse_disturbance",
    "require_rl",
]

#: How to install the extra of the learned triggers.
RL_EXTRA = "pip install -e '.[rl]'"


def output_dir(path: Path | str, flag: str = "--out") -> Path:
    """Create the output folder `path` now and make sure files can be written into it.

    Raises:
        ValueError: `path` is a file, cannot be created, or is not writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file: pass a folder (it is created if missing)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as err:
        raise ValueError(
            f"{flag} {path} cannot be used as the output folder ({err.strerror or err}): "
            "pass a writable folder"
        ) from None
    return path


def require_rl(what: str) -> None:
    """Make sure the `rl` extra (stable-baselines3, torch) imports.

    Raises:
        gymnasium.error.DependencyNotInstalled: It does not; the message names the extra to install.
    """
    from gymnasium.error import DependencyNotInstalled

    for module in ("torch", "stable_baselines3"):
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise DependencyNotInstalled(
                f"{what} needs the 'rl' extra (stable-baselines3 and torch), which is not installed "
                f"({err}): {RL_EXTRA}"
            ) from None


def backend_available(backend: str) -> None:
    """Make sure the sweep backend's package imports (`ray` needs the `distributed` extra).

    Raises:
        ValueError: It does not.
    """
    if backend != "ray":
        return
    try:
        importlib.import_module("ray")
    except ImportError as err:
        raise ValueError(
            f"--backend ray needs the 'distributed' extra ({err}): pip install -e '.[distributed]'"
        ) from None


def agent_spec(spec: str, horizon: int) -> None:
    """Check an agent spec completely, with what depends on the run.

    `agents.specs.parse_agent_spec` checks the kind, values and options; here also a period `K <= N`, and
    the `rl` extra for `learned:` agents.

    Raises:
        ValueError: An unknown kind or option, a value outside its range (the message names the spec and
            what is allowed), a missing model.
        gymnasium.error.DependencyNotInstalled: `learned:` without the `rl` extra.
    """
    from agents.specs import parse_agent_spec

    parsed = parse_agent_spec(spec)
    if parsed.kind == "periodic" and parsed.values[0] > horizon:
        raise ValueError(f"agent {spec!r}: the period must be an integer in [1, N={horizon}]")
    if parsed.kind == "learned":
        require_rl(f"agent {spec!r}")


def learned_model(text: str, path: str | Path, robots: Sequence[str]) -> None:
    """Make sure a `learned:` agent's model runs on `robots`, before any cell runs.

    A model set (one run per robot, `PATH/ROBOT`) must hold a model of every robot; a single model must be
    of one of them (on the others' tasks it is not applicable).

    Raises:
        ValueError: A model set without some robot's model (the message lists what it holds), no model at
            `path`, an unreadable model, or a single model of none of `robots`.
    """
    from agents.learned.storage import load_metadata

    trained = set()
    for robot in robots:
        try:
            trained.add(load_metadata(path, robot)["robot"])
        except (ValueError, FileNotFoundError) as err:
            raise ValueError(f"agent {text!r}: {err}") from None
        except (OSError, KeyError, TypeError) as err:  # an unreadable or foreign metadata file
            raise ValueError(f"agent {text!r}: the model at {path} cannot be read ({err})") from None
    if not trained & set(robots):
        raise ValueError(
            f"agent {text!r}: the model at {path} was trained on robot {', '.join(sorted(trained))}, and "
            f"the run has {', '.join(robots)}: give a model of one of them, or a model set with one run "
            "per robot (PATH/ROBOT)"
        )


def parse_disturbance(spec: str) -> tuple[str, float | None]:
    """`"uniform:0.01"` -> `("uniform", 0.01)`; `"none"` -> `("none", None)`.

    Raises:
        ValueError: An unknown disturbance name (the message lists them), a bound that is not a number,
            a named disturbance without a bound, or `none` with one (what the environments refuse, so
            that a sweep fails here and not in every cell).
    """
    from etmpc_gym.disturbances import DISTURBANCES

    name, _, bound = spec.partition(":")
    if name not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {name!r} in {spec!r}; use one of {', '.join(DISTURBANCES)}")
    try:
        value = float(bound) if bound else None
    except ValueError:
        raise ValueError(f"disturbance bound in {spec!r} must be a number, e.g. uniform:0.01") from None
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise ValueError(f"disturbance bound in {spec!r} must be finite and >= 0")
    if name == "none" and value is not None:
        raise ValueError(f"disturbance 'none' takes no bound: write none, not {spec!r}")
    if name != "none" and value is None:
        raise ValueError(f"disturbance {name!r} needs a bound, e.g. {name}:0.01 (got {spec!r})")
    return name, value


def explicit_options(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> dict[str, str]:
    """The options given on the command line `argv` (not taken from their defaults), by `dest`.

    So that `--quick` sets only what was not given, and options that do not go together are refused even
    when their value equals the default. `argv` must already parse (call after `parser.parse_args`).

    Returns:
        `dest -> the option's first spelling` (e.g. `"agents" -> "--agent"`), for every option given.
    """
    saved = [(action, action.default) for action in parser._actions]
    try:
        for action, _ in saved:
            action.default = argparse.SUPPRESS
        given = vars(parser.parse_args(argv))
    finally:
        for action, default in saved:
            action.default = default
    spelling = {a.dest: (a.option_strings or [a.dest])[0] for a, _ in saved}
    return {dest: spelling[dest] for dest in given}
