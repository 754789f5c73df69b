"""NLP solvers whose functions are generated C, compiled once and cached on disk.

CasADi's own `jit` recompiles in every process (17-66 s per solver measured here) and keeps no cache.
`compiled_nlpsol` generates the C code of the NLP's functions (`generate_dependencies`), compiles it with
the system C compiler into `$ETMPC_GYM_CACHE/nlp/<name>_<hash>.so` (the hash covers the generated source,
the flags, the compiler command and the CasADi version), and loads the solver from the library. The write
is atomic (temporary file, fsync, `os.replace`, then an integrity record of its size and sha256,
`etmpc_gym.cache`), and a cached library is loaded only after it matches that record: a truncated or
damaged one is deleted and compiled again, with a `CacheWarning`, instead of failing to load (or crashing
the process with SIGBUS).
Flags that tune the code for the compiling machine's CPU (`-march=native`, `-mcpu=native`,
`-mtune=native`) add the CPU (its model and feature flags) to the hash, so that a cache shared between
machines never hands one a library built for another's instruction set.
`$CC` may carry arguments (`CC="gcc -O2"`). Without a C compiler, or when compiling fails, it warns
(`CompilerFallbackWarning`) and returns the interpreted solver: slower, same results; no temporary file
is left behind.
"""

from __future__ import annotations

import atexit
import functools
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.cache import UnsafeCacheError, commit, remove_entry, section, verified
from etmpc_gym.cache_keys import content_key
from etmpc_gym.errors import CacheWarning, CompilerFallbackWarning

__all__ = [
    "COMPILE_FLAGS",
    "BufferedFunction",
    "CompilerFallbackWarning",
    "compiled_function",
    "compiled_nlpsol",
    "compiler_command",
    "nlp_cache_dir",
]

COMPILE_FLAGS = ("-O1",)


@functools.cache
def _cpu() -> str:
    """The CPU's model and feature flags (Linux `/proc/cpuinfo`; elsewhere what `platform` knows)."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "flags", "Features", "CPU part") and key not in fields:
                    fields[key] = " ".join(sorted(value.split()))
    except OSError:
        pass
    return " | ".join([platform.machine(), platform.processor(), *(f"{k}: {v}" for k, v in fields.items())])


def _machine_part(flags: tuple[str, ...]) -> list[str]:
    """The CPU, for the cache key of code compiled for it (a `native` flag); nothing otherwise."""
    return [_cpu()] if any(flag.endswith("=native") for flag in flags) else []


def nlp_cache_dir() -> Path:
    """`$ETMPC_GYM_CACHE/nlp` (default `~/.cache/etmpc_gym/nlp`), created 0700 (`etmpc_gym.cache`)."""
    return section("nlp")


def compiler_command() -> tuple[list[str] | None, str]:
    """The C compiler as an argument list (`$CC` split like a shell does, else `gcc` or `cc`).

    Returns:
        The command (or `None`) and why there is none (empty when there is one).
    """
    spec = os.environ.get("CC")
    if spec:
        try:
            command = shlex.split(spec)
        except ValueError as err:
            return None, f"CC={spec!r} cannot be split into a command ({err})"
        if not command:
            return None, "CC is empty"
        if shutil.which(command[0]) is None:
            return None, f"CC={spec!r}: no program {command[0]!r} on PATH"
        return command, ""
    found = shutil.which("gcc") or shutil.which("cc")
    return ([found], "") if found else (None, "no C compiler (gcc or cc, or set CC)")


def _compile(name: str, source: bytes, flags: tuple[str, ...]) -> tuple[Path | None, bool, str]:
    """Compile C `source` into the cache (atomically); return `(library or None, cache_hit, reason)`.

    A cached library is loaded only once it matches its integrity record (`etmpc_gym.cache.verified`):
    a damaged one is deleted, with a `CacheWarning`, and compiled again. The C file and the partial
    library live in a private temporary folder inside the cache, removed whatever happens. A cache that
    cannot be written (read-only, full, or a folder that cannot be created) still serves the libraries it
    verifies; a missing one is then compiled into a private temporary folder outside it and loaded from
    there, with a `CacheWarning`: compiled, but not cached.
    """
    command, missing = compiler_command()
    if command is None:
        return None, False, missing
    key = content_key(source, list(flags), command, ca.__version__, *_machine_part(flags))[:20]
    try:
        folder = nlp_cache_dir()
    except UnsafeCacheError:
        raise  # a cache others can write is refused, not worked around
    except OSError as err:
        return _compile_uncached(command, name, key, source, flags, err)
    library = folder / f"{name}_{key}.so"
    if verified(library, "compiled solver", stacklevel=3):
        return library, True, ""
    try:
        _build(command, name, key, source, flags, folder, library)
    except subprocess.CalledProcessError as err:
        detail = err.stderr or b""
        return None, False, f"{err}; {detail.decode(errors='replace')[:200]}".rstrip("; ")
    except OSError as err:  # the cache cannot be written: compile outside it
        return _compile_uncached(command, name, key, source, flags, err)
    return library, False, ""


def _build(
    command: list[str],
    name: str,
    key: str,
    source: bytes,
    flags: tuple[str, ...],
    folder: Path,
    library: Path,
) -> None:
    """Compile `source` in a private temporary folder inside `folder` and commit it as `library`."""
    with tempfile.TemporaryDirectory(prefix=f".{name}_{key}.", dir=folder) as work:
        c_file = Path(work) / f"{name}_{key}.c"
        c_file.write_bytes(source)
        partial = Path(work) / f"{name}_{key}.so"
        subprocess.run(
            [*command, "-shared", "-fPIC", *flags, str(c_file), "-o", str(partial), "-lm"],
            check=True,
            capture_output=True,
        )
        staged = folder / f".{name}_{key}.so.{os.getpid()}.tmp"
        shutil.move(partial, staged)
        commit(staged, library)


def _compile_uncached(
    command: list[str], name: str, key: str, source: bytes, flags: tuple[str, ...], why: OSError
) -> tuple[Path | None, bool, str]:
    """Compile into a private temporary folder (removed at exit) when the cache cannot be written."""
    try:
        folder = Path(tempfile.mkdtemp(prefix="etmpc_gym-uncached-"))
        atexit.register(shutil.rmtree, folder, True)
        library = folder / f"{name}_{key}.so"
        c_file = folder / f"{name}_{key}.c"
        c_file.write_bytes(source)
        subprocess.run(
            [*command, "-shared", "-fPIC", *flags, str(c_file), "-o", str(library), "-lm"],
            check=True,
            capture_output=True,
        )
    except subprocess.CalledProcessError as err:
        detail = err.stderr or b""
        return None, False, f"{err}; {detail.decode(errors='replace')[:200]}".rstrip("; ")
    except OSError as err:
        reason = f"the cache cannot be written ({why.strerror or why}) nor a temporary folder ({err})"
        return None, False, reason
    warnings.warn(
        f"the etmpc_gym cache cannot be written ({why.strerror or why}): {name} compiled into a temporary "
        "folder, not cached (it is compiled again next time)",
        CacheWarning,
        stacklevel=4,
    )
    return library, False, ""


def _generated(write: Any, file_name: str) -> bytes:
    """Run `write(file_name)` (a CasADi code generator) in a temporary folder; return the source."""
    with tempfile.TemporaryDirectory() as tmp:
        here = os.getcwd()
        os.chdir(tmp)  # CasADi's generators write into the working directory
        try:
            write(file_name)
            return Path(file_name).read_bytes()
        finally:
            os.chdir(here)


def _load(name: str, source: bytes, flags: tuple[str, ...], load: Any) -> tuple[Any, bool, str]:
    """Compile (or find) the library of `source` and `load(path)` it; one rebuild if the load fails.

    Returns:
        The loaded object (or `None`), whether it came from the cache, and why not (if so).
    """
    reason = ""
    for _ in range(2):
        library, hit, reason = _compile(name, source, flags)
        if library is None:
            return None, False, reason
        try:
            return (load(str(library)), library), hit, ""
        except RuntimeError as err:  # a library that verifies but does not load: rebuild it once
            remove_entry(library)
            reason = f"cannot load {library}: {str(err).strip().splitlines()[0]}"
            warnings.warn(f"{reason}; deleted, rebuilding it", CacheWarning, stacklevel=3)
    return None, False, reason


def compiled_nlpsol(
    name: str,
    plugin: str,
    nlp: dict[str, Any],
    options: dict[str, Any],
    flags: tuple[str, ...] = COMPILE_FLAGS,
) -> tuple[ca.Function, dict[str, Any]]:
    """Build `nlpsol(name, plugin, nlp, options)` on compiled NLP functions, caching the library.

    Without a working compiler, or when compiling fails, it warns (`CompilerFallbackWarning`, which the
    warning filters of `RuntimeWarning` do not hide) and returns the interpreted solver.

    Returns:
        The solver and a log: `compiled` (bool), `cache_hit` (bool), `library` (path or None), `reason`
        (why it is not compiled, if so).
    """
    interpreted = ca.nlpsol(name, plugin, nlp, options)
    command, missing = compiler_command()
    reason = missing
    if command is not None:
        source = _generated(interpreted.generate_dependencies, f"{name}_nlp.c")
        loaded, hit, reason = _load(name, source, flags, lambda path: ca.nlpsol(name, plugin, path, options))
        if loaded is not None:
            solver, library = loaded
            return solver, {"compiled": True, "cache_hit": hit, "library": str(library), "reason": ""}
    warnings.warn(
        f"compiling the NLP failed ({reason}): using the interpreted solver (same results, slower)",
        CompilerFallbackWarning,
        stacklevel=2,
    )
    return interpreted, {"compiled": False, "cache_hit": False, "library": None, "reason": reason}


def compiled_function(
    fun: ca.Function, flags: tuple[str, ...] = COMPILE_FLAGS, fallback_flags: tuple[str, ...] | None = None
) -> ca.Function:
    """`fun` as generated C, compiled once and cached like the NLP solvers; `fun` itself without a compiler.

    Used for the per-plan analysis and the candidate simulation of the trigger environments, which run
    once per solve or per step and must cost a small fraction of a solve, and for the NMPC's
    linearisation (`MPCSettings.linearisation_flags`).

    Args:
        fun: The function.
        flags: The compiler's flags.
        fallback_flags: Flags to compile with when `flags` fail (a compiler that rejects one of them,
            e.g. `-march=native`), before falling back to the interpreted `fun`.
    """
    name = fun.name()
    if compiler_command()[0] is None:
        return fun  # compiled_nlpsol has already said so
    source = _generated(lambda file_name: fun.generate(file_name), f"{name}.c")
    loaded, reason = None, ""
    for attempt in (flags, fallback_flags):
        if attempt is None:
            continue
        loaded, _, reason = _load(name, source, attempt, lambda path: ca.external(name, path))
        if loaded is not None:
            break
    if loaded is None:
        warnings.warn(
            f"compiling {name} failed ({reason}): interpreted", CompilerFallbackWarning, stacklevel=2
        )
        return fun
    return loaded[0]


class BufferedFunction:
    """A CasADi function called through its buffer interface: numpy arrays bound once, no conversions.

    A plain call converts every numpy argument to a CasADi matrix (about 0.1 ms each here), which costs
    more than a warm solve of the 2-link arm. Write the inputs into `inputs[name]` (flat, column-major),
    call the object, read `outputs[name]`.

    Args:
        fun: The function (an `nlpsol`, a compiled `external`, any `casadi.Function`).
    """

    def __init__(self, fun: ca.Function) -> None:
        self.function = fun
        self.inputs = {name: np.zeros(fun.nnz_in(i)) for i, name in enumerate(fun.name_in())}
        self.outputs = {name: np.zeros(fun.nnz_out(i)) for i, name in enumerate(fun.name_out())}
        self.buffer, self._trigger = fun.buffer()
        for i, name in enumerate(fun.name_in()):
            self.buffer.set_arg(i, memoryview(self.inputs[name]))
        for i, name in enumerate(fun.name_out()):
            self.buffer.set_res(i, memoryview(self.outputs[name]))

    def __call__(self) -> None:
        """Evaluate on the current `inputs`, into `outputs`."""
        self._trigger()
