"""NLP solvers whose functions are generated C, compiled once and cached on disk.

CasADi's own `jit` recompiles in every process (17-66 s per solver measured here) and keeps no cache.
`compiled_nlpsol` generates the C code of the NLP's functions (`generate_dependencies`), compiles it with
the system C compiler into `$ETMPC_GYM_CACHE/nlp/<name>_<hash>.so` (the hash covers the generated source,
the flags and the CasADi version), and loads the solver from the library. The write is atomic (temporary
file, then `os.replace`), so concurrent builds never see half a library. Without a C compiler, or when
compiling fails, it warns and returns the interpreted solver: slower, same results.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["COMPILE_FLAGS", "BufferedFunction", "compiled_function", "compiled_nlpsol", "nlp_cache_dir"]

COMPILE_FLAGS = ("-O1",)


def nlp_cache_dir() -> Path:
    """`$ETMPC_GYM_CACHE/nlp`, default `~/.cache/etmpc_gym/nlp`."""
    root = os.environ.get("ETMPC_GYM_CACHE") or str(Path("~/.cache/etmpc_gym").expanduser())
    return Path(root).expanduser() / "nlp"


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def _compile(name: str, source: bytes, flags: tuple[str, ...]) -> tuple[Path | None, bool, str]:
    """Compile C `source` into the cache (atomically); return `(library or None, cache_hit, reason)`."""
    compiler = _compiler()
    if compiler is None:
        return None, False, "no C compiler"
    key = hashlib.sha256(source + " ".join(flags).encode() + ca.__version__.encode()).hexdigest()[:20]
    folder = nlp_cache_dir()
    library = folder / f"{name}_{key}.so"
    if library.is_file():
        return library, True, ""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        c_file = folder / f"{name}_{key}.{os.getpid()}.c"
        c_file.write_bytes(source)
        partial = folder / f"{name}_{key}.so.{os.getpid()}.tmp"
        subprocess.run(
            [compiler, "-shared", "-fPIC", *flags, str(c_file), "-o", str(partial), "-lm"],
            check=True,
            capture_output=True,
        )
        os.replace(partial, library)
        c_file.unlink(missing_ok=True)
    except (OSError, subprocess.CalledProcessError) as err:
        detail = getattr(err, "stderr", b"") or b""
        return None, False, f"{err}; {detail.decode(errors='replace')[:200]}"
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


def compiled_nlpsol(
    name: str,
    plugin: str,
    nlp: dict[str, Any],
    options: dict[str, Any],
    flags: tuple[str, ...] = COMPILE_FLAGS,
) -> tuple[ca.Function, dict[str, Any]]:
    """Build `nlpsol(name, plugin, nlp, options)` on compiled NLP functions, caching the library.

    Returns:
        The solver and a log: `compiled` (bool), `cache_hit` (bool), `library` (path or None), `reason`
        (why it is not compiled, if so).
    """
    interpreted = ca.nlpsol(name, plugin, nlp, options)
    if _compiler() is None:
        return interpreted, {
            "compiled": False,
            "cache_hit": False,
            "library": None,
            "reason": "no C compiler",
        }
    source = _generated(interpreted.generate_dependencies, f"{name}_nlp.c")
    library, hit, reason = _compile(name, source, flags)
    if library is None:
        warnings.warn(
            f"compiling the NLP failed ({reason}): using the interpreted solver", RuntimeWarning, stacklevel=3
        )
        return interpreted, {"compiled": False, "cache_hit": False, "library": None, "reason": reason}
    solver = ca.nlpsol(name, plugin, str(library), options)
    return solver, {"compiled": True, "cache_hit": hit, "library": str(library), "reason": ""}


def compiled_function(fun: ca.Function, flags: tuple[str, ...] = COMPILE_FLAGS) -> ca.Function:
    """`fun` as generated C, compiled once and cached like the NLP solvers; `fun` itself without a compiler.

    Used for the per-plan analysis and the candidate simulation of the trigger environments, which run
    once per solve or per step and must cost a small fraction of a solve.
    """
    name = fun.name()
    source = _generated(lambda file_name: fun.generate(file_name), f"{name}.c")
    library, _, reason = _compile(name, source, flags)
    if library is None:
        if reason != "no C compiler":
            warnings.warn(f"compiling {name} failed ({reason}): interpreted", RuntimeWarning, stacklevel=3)
        return fun
    return ca.external(name, str(library))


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
