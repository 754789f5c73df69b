"""Whether the top-level packages `agents` and `benchmarks` that Python imports are etmpc_gym's own.

The distribution installs three top-level packages: `etmpc_gym`, `agents` and `benchmarks`. The last two
have generic names that other distributions install too (`openai-agents` installs a top-level `agents`),
and pip does not warn when one distribution's files overwrite another's in the same environment: after
such an install, `from agents import PeriodicMPC` fails with a puzzling `ImportError`, or imports someone
else's code. etmpc_gym keeps the names (they are the repository's layout and every example's imports)
and protects its users in three ways:

- each of its top-level packages carries the marker `__etmpc_gym__ = True`; `require(name)` imports the
  package and raises an `ImportError` that names the clash and the remedy when the marker is missing
  (the `etmpc` command line calls it before it runs anything);
- `python -m etmpc_gym.installation` lists every installed distribution that provides one of those
  names (exit status 1 if another one does);
- the README installs the project into its own virtual environment.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import sys
from types import ModuleType

__all__ = ["MARKER", "TOP_LEVEL_PACKAGES", "clashes", "require"]

#: The top-level packages of the distribution besides `etmpc_gym`.
TOP_LEVEL_PACKAGES = ("agents", "benchmarks")
#: The attribute every one of them defines.
MARKER = "__etmpc_gym__"
_REMEDY = (
    "install etmpc_gym into a virtual environment of its own "
    "(python -m venv .venv && . .venv/bin/activate && python -m pip install -e .)"
)


def require(name: str) -> ModuleType:
    """Import the top-level package `name` and check that it is etmpc_gym's.

    Raises:
        ValueError: If `name` is not one of `TOP_LEVEL_PACKAGES`.
        ImportError: If it cannot be imported, or if what Python imports under that name is not
            etmpc_gym's package; the message says where it came from and what to do.
    """
    if name not in TOP_LEVEL_PACKAGES:
        raise ValueError(f"name must be one of {TOP_LEVEL_PACKAGES}, got {name!r}")
    try:
        module = importlib.import_module(name)
    except ImportError as err:
        raise ImportError(
            f"etmpc_gym's top-level package {name!r} cannot be imported ({err}); {_REMEDY}"
        ) from err
    if getattr(module, MARKER, False) is not True:
        where = getattr(module, "__file__", None) or "a namespace package"
        raise ImportError(
            f"the top-level package {name!r} that Python imports ({where}) is not etmpc_gym's: another "
            f"distribution installs the same name ({', '.join(providers(name)) or 'unknown'}); {_REMEDY}"
        )
    return module


def providers(name: str) -> list[str]:
    """The installed distributions whose files provide the top-level package `name` (slow: scans all)."""
    return sorted(set(importlib.metadata.packages_distributions().get(name, [])))


def clashes() -> dict[str, list[str]]:
    """Per top-level package of etmpc_gym, the other installed distributions that provide it."""
    found = {}
    for name in TOP_LEVEL_PACKAGES:
        others = [d for d in providers(name) if d.replace("-", "_").lower() != "etmpc_gym"]
        if others:
            found[name] = others
    return found


def main() -> int:
    """Print the clashes; 0 if there are none, 1 otherwise."""
    found = clashes()
    for name, others in found.items():
        print(f"{name}: also installed by {', '.join(others)}")
    if found:
        print(f"etmpc_gym's packages may be overwritten: {_REMEDY}")
        return 1
    print(f"no clash: {', '.join(TOP_LEVEL_PACKAGES)} are etmpc_gym's alone")
    return 0


if __name__ == "__main__":
    sys.exit(main())
