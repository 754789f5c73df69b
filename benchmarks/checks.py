"""Checks of the command line's arguments, run before any work starts.

Each check raises `ValueError` (or gymnasium's `DependencyNotInstalled` for a missing extra) with one line
that names the argument, what was wrong and what is allowed; `etmpc` turns it into exit code 2.
"""

from __future__ import annotations

import importlib
import math
import re
import tempfile
from pathlib import Path

__all__ = ["RL_EXTRA", "agent_spec", "backend_available", "output_dir", "require_rl"]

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


def _number(spec: str, value: str, default: float) -> float:
    if not value:
        return default
    try:
        number = float(value)
    except ValueError:
        raise ValueError(f"agent {spec!r}: {value!r} is not a number") from None
    if not math.isfinite(number):
        raise ValueError(f"agent {spec!r}: the value must be finite, got {value!r}")
    return number


def agent_spec(spec: str, horizon: int) -> None:
    """Check the value of an agent spec `kind:value` of `benchmarks.compare` (unknown kinds pass).

    The same rules as the agents' constructors: `periodic:K` an integer in `[1, horizon]`, `et:SIGMA`
    and `et_continuous:SIGMA` in `(0, 1)`, `threshold:EPS` >= 0, `random:P` in `[0, 1]`, `learned:PATH`
    an existing model folder or `.zip` with the `rl` extra installed. Only the leading value is read, so
    that suffixes of a spec (e.g. a hold mode) are left to the spec's own parser.

    Raises:
        ValueError: A value outside its range (the message names the spec and the allowed range).
        gymnasium.error.DependencyNotInstalled: `learned:` without the `rl` extra.
    """
    kind, _, rest = spec.partition(":")
    if kind == "learned":
        if not rest:
            raise ValueError("learned agents need a path: learned:PATH")
        if not Path(rest).exists():
            raise ValueError(f"agent {spec!r}: no model at {rest} (a run folder, best/, final/ or a .zip)")
        require_rl(f"agent {spec!r}")
        return
    value = re.split(r"[:@,+]", rest, maxsplit=1)[0]
    if kind == "periodic":
        period = _number(spec, value, 1.0)
        if period != int(period) or not 1 <= period <= horizon:
            raise ValueError(f"agent {spec!r}: the period must be an integer in [1, N={horizon}]")
    elif kind in ("et", "et_continuous"):
        if not 0 < _number(spec, value, 0.5) < 1:
            raise ValueError(f"agent {spec!r}: sigma must be in (0, 1), e.g. et:0.5")
    elif kind == "threshold":
        if _number(spec, value, 0.01) < 0:
            raise ValueError(f"agent {spec!r}: the threshold must be >= 0, e.g. threshold:0.01")
    elif kind == "random" and not 0 <= _number(spec, value, 0.5) <= 1:
        raise ValueError(f"agent {spec!r}: the probability must be in [0, 1], e.g. random:0.3")
