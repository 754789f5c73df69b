from __future__ import annotations

import gc
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from etmpc_gym.cache import CacheWarning
from etmpc_gym.mpc.compiled import (
    CompilerFallbackWarning,
    compiled_function,
    compiled_nlpsol,
    compiler_command,
    nlp_cache_dir,
)


def _nlp() -> dict:
    x = ca.MX.sym("x", 2)
    return {"x": x, "f": (x[0] - 1) ** 2 + (x[1] + 2) ** 2, "g": x[0] + x[1]}


OPTIONS = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"}


def test_compiles_once_then_loads_from_the_cache(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    first, log = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    if not log["compiled"]:
        pytest.skip(f"no working C compiler here: {log['reason']}")
    assert not log["cache_hit"] and str(nlp_cache_dir()) in log["library"]
    second, log2 = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert log2["cache_hit"] and log2["library"] == log["library"]
    for solver in (first, second):
        solution = solver(x0=[0, 0], lbg=-10, ubg=10)
        np.testing.assert_allclose(np.asarray(solution["x"]).ravel(), [1, -2], atol=1e-6)


def test_falls_back_to_the_interpreted_solver(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.warns(CompilerFallbackWarning, match="compiling the NLP failed.*no-such-compiler"):
        solver, log = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert not log["compiled"]
    solution = solver(x0=[0, 0], lbg=-10, ubg=10)
    np.testing.assert_allclose(np.asarray(solution["x"]).ravel(), [1, -2], atol=1e-6)
    # the fallback is not a RuntimeWarning, so the benchmarks' filters of those do not hide it
    assert not issubclass(CompilerFallbackWarning, RuntimeWarning)


def _compiled_or_skip(log: dict) -> None:
    if not log["compiled"]:
        pytest.skip(f"no working C compiler here: {log['reason']}")


def test_a_failed_compile_leaves_no_temporary_files(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    if compiler_command()[0] is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("CC", "gcc -Werror=no-such-warning-flag")  # gcc runs, and fails
    with pytest.warns(CompilerFallbackWarning, match="compiling the NLP failed"):
        _, log = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert not log["compiled"]
    left = [p.name for p in tmp_path.rglob("*") if p.is_file() or p.name.startswith(".")]
    assert left == [], left


def test_cc_with_arguments_is_split_like_a_shell(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "gcc -O2")
    command, reason = compiler_command()
    if command is None:
        pytest.skip(reason)
    assert command[1:] == ["-O2"]
    _, log = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert log["compiled"], log["reason"]
    monkeypatch.setenv("CC", "'unterminated")
    assert "cannot be split" in compiler_command()[1]


@pytest.mark.parametrize("fraction", [0.0, 0.5])
def test_a_truncated_library_is_detected_deleted_and_rebuilt(tmp_path, monkeypatch, fraction) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    first, log = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    _compiled_or_skip(log)
    del first  # unloads the library: this process must not hold a mapping of the file it truncates
    gc.collect()
    library = Path(log["library"])
    size = library.stat().st_size
    with open(library, "r+b") as handle:
        handle.truncate(int(size * fraction))
    with pytest.warns(CacheWarning, match="damaged compiled solver.*size"):
        solver, log2 = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert log2["compiled"] and not log2["cache_hit"]
    assert library.stat().st_size == size
    solution = solver(x0=[0, 0], lbg=-10, ubg=10)
    np.testing.assert_allclose(np.asarray(solution["x"]).ravel(), [1, -2], atol=1e-6)


def test_a_library_changed_in_place_fails_its_checksum(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    first, log = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    _compiled_or_skip(log)
    del first
    gc.collect()
    library = Path(log["library"])
    data = bytearray(library.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one byte flipped
    library.write_bytes(bytes(data))
    with pytest.warns(CacheWarning, match="checksum"):
        _, log2 = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert log2["compiled"] and not log2["cache_hit"]
    _, log3 = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert log3["cache_hit"]


def _toy_function() -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function("toy_fun", [x], [ca.vertcat(x[0] * x[1], ca.sin(x[0]))])


def test_rejected_flags_fall_back_to_the_given_ones_without_a_warning(tmp_path, monkeypatch) -> None:
    import warnings

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    if compiler_command()[0] is None:
        pytest.skip("no C compiler")
    with warnings.catch_warnings():
        warnings.simplefilter("error", CompilerFallbackWarning)
        fun = compiled_function(_toy_function(), ("-Werror=no-such-warning-flag",), fallback_flags=("-O1",))
    assert fun.is_a("External")
    np.testing.assert_allclose(np.array(fun([2.0, 3.0])).ravel(), [6.0, np.sin(2.0)])
    libraries = list(nlp_cache_dir().glob("toy_fun_*.so"))
    assert len(libraries) == 1  # only the fallback's build is cached
    with pytest.warns(CompilerFallbackWarning, match="compiling toy_fun failed"):
        interpreted = compiled_function(_toy_function(), ("-Werror=no-such-warning-flag",))
    assert not interpreted.is_a("External")


def test_code_for_the_native_cpu_is_cached_per_cpu(tmp_path, monkeypatch) -> None:
    from etmpc_gym.mpc import compiled

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    assert compiled._machine_part(("-O2",)) == []
    assert compiled._machine_part(("-O2", "-march=native")) == [compiled._cpu()]
    if compiler_command()[0] is None:
        pytest.skip("no C compiler")
    compiled_function(_toy_function(), ("-O1",), fallback_flags=("-O1",))
    monkeypatch.setattr(compiled, "_cpu", lambda: "another cpu")
    compiled_function(_toy_function(), ("-O1", "-mtune=native"), fallback_flags=("-O1",))
    compiled_function(_toy_function(), ("-O1",), fallback_flags=("-O1",))  # no CPU in its key: a hit
    monkeypatch.setattr(compiled, "_cpu", lambda: "a third cpu")
    compiled_function(_toy_function(), ("-O1", "-mtune=native"), fallback_flags=("-O1",))
    assert len(list(nlp_cache_dir().glob("toy_fun_*.so"))) == 3
