from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from etmpc_gym.mpc.compiled import compiled_nlpsol, nlp_cache_dir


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
    with pytest.warns(RuntimeWarning, match="compiling the NLP failed"):
        solver, log = compiled_nlpsol("toy", "ipopt", _nlp(), OPTIONS)
    assert not log["compiled"]
    solution = solver(x0=[0, 0], lbg=-10, ubg=10)
    np.testing.assert_allclose(np.asarray(solution["x"]).ravel(), [1, -2], atol=1e-6)
