from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from benchmarks.cli import main as cli_main
from benchmarks.peers import acados_compare, acados_process
from benchmarks.peers.sx_codec import decode_sx_function, encode_sx_function
from benchmarks.speed import main
from benchmarks.speed.report import acados_lines, acados_rows
from etmpc_gym.errors import GuaranteeWarning


def test_quick_run_writes_the_two_link_sqp_cell(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.delenv(acados_process.ENV_VAR, raising=False)
    main(["--quick", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    # progress before each of the cell's two processes, then its result
    assert "[1/1" in printed and "two_link sqp: first build (empty cache) ..." in printed
    assert "two_link sqp: cached build, then a 80-step closed loop ..." in printed
    results = json.loads((tmp_path / "solver_speed.json").read_text())
    cells = {(c["robot"], c["backend"]): c for c in results["cells"]}
    assert set(cells) == {("two_link", "sqp")}
    cell = cells["two_link", "sqp"]
    assert "error" not in cell
    assert cell["converged"] and cell["final_distance"] < 1e-3
    assert cell["failures"] == 0
    assert len(cell["samples"]["wall"]) == results["steps"]
    for key in ("cold_wall", "cold_solver", "warm_wall_median", "warm_wall_p95", "warm_solver_median"):
        assert cell[key] > 0, key
    for build in ("first_build", "cached_build"):
        assert cell[build]["build_time"] > 0 and cell[build]["construct_time"] > 0
        assert cell[build]["held_mb"] > 0
    assert not cell["first_build"]["cache_hit"]
    if cell["first_build"]["compiled"]:  # with a C compiler: the second process loads the library
        assert cell["cached_build"]["cache_hit"]
    assert "two_link" in (tmp_path / "solver_speed.md").read_text()
    assert results["dompc"] is None  # do-mpc is a slow reference: only with --slow
    # without an acados interpreter the peer is skipped, and says how to name one
    assert "acados: skipped: no acados interpreter (--acados-python PATH or $ETMPC_ACADOS_PYTHON" in printed
    assert results["acados"]["skipped"].startswith("skipped: no acados interpreter")
    assert "acados: not run (skipped: no acados interpreter" in (tmp_path / "solver_speed.md").read_text()


def test_slow_references_run_only_with_slow(tmp_path, capsys) -> None:
    results = main(["--robots", "panda", "--backends", "ipopt", "--out", str(tmp_path)])
    assert results["skipped"] == [["panda", "ipopt"]] and results["cells"] == []
    assert "panda      ipopt            skipped: a slow reference (--slow runs it)" in capsys.readouterr().out
    assert all(t["ok"] is None for t in results["targets"])  # nothing ran, nothing judged


def test_qp_comparison_interleaves_variants_and_times_the_trigger_steps(tmp_path) -> None:
    from benchmarks.speed import main

    args = ["--qp", "--robots", "two_link", "--horizons", "15", "--steps", "30", "--repeats", "1"]
    results = main([*args, "--backends", "sqp", "--out", str(tmp_path)])
    rows = results["rows"]
    assert {r["variant"] for r in rows} == {"qrqp", "hpipm", "qrqp_rti", "hpipm_rti"}
    assert {r["loop"] for r in rows} == {"nominal", "perturbed"}
    for row in rows:
        assert row["failures"] == 0
        assert row["cost_rel_diff"] <= 1e-4  # same OCP, same loop: the modes differ only in convergence
    trigger = results["trigger_steps"]  # `trigger_overhead.step_costs`: the same measurement as there
    for variant in ("rules", "no_rules"):
        steps = trigger[variant]
        assert 0 < trigger["torque"] < steps["hold"] and steps["solve_overhead"] > 0
        assert steps["hold_over_torque"] == pytest.approx(steps["hold"] / trigger["torque"], rel=0.5)
    assert (tmp_path / "qp_speed.json").is_file()


# -- acados: everything that needs neither acados nor its venv ------------------------------------------


@pytest.mark.parametrize(
    ("make_path", "message"),
    [
        (lambda tmp: tmp / "missing" / "python", "no such file"),
        (lambda tmp: tmp, "is a folder"),
        (lambda tmp: _plain_file(tmp / "python"), "is not executable"),
    ],
)
def test_a_wrong_acados_python_is_an_error_before_any_work(tmp_path, capsys, make_path, message) -> None:
    path = make_path(tmp_path)
    out = tmp_path / "out"
    code = cli_main(["speed", "--quick", "--acados-python", str(path), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"etmpc speed: error: --acados-python {path}")
    assert message in err and "comma-deps-acados" in err
    assert not (out / "solver_speed.json").exists()


def _plain_file(path):
    path.write_text("#!/bin/sh\n")
    path.chmod(0o644)
    if os.access(path, os.X_OK):  # some file systems report every file executable
        pytest.skip("this file system reports a plain file as executable")
    return path


def test_an_interpreter_without_acados_is_named_with_the_reason(tmp_path, capsys) -> None:
    # etmpc_gym's own interpreter runs the peer's script but has no acados: the check says so
    code = cli_main(["speed", "--acados-only", "--acados-python", sys.executable, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert f"{sys.executable} cannot run the acados peer" in err
    assert "No module named 'acados'" in err and "pip install comma-deps-acados" in err


def test_acados_only_needs_an_interpreter(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.delenv(acados_process.ENV_VAR, raising=False)
    code = cli_main(["speed", "--acados-only", "--out", str(tmp_path)])
    assert code == 2
    assert "--acados-only needs the acados interpreter: --acados-python PATH or $ETMPC_ACADOS_PYTHON" in (
        capsys.readouterr().err
    )


def test_the_option_wins_over_the_environment_variable(tmp_path) -> None:
    environ = {acados_process.ENV_VAR: sys.executable}
    assert acados_process.resolve_python(None, environ) == acados_process.Path(sys.executable)
    assert acados_process.resolve_python(None, {}) is None
    with pytest.raises(ValueError, match=r"^--acados-python .*: no such file"):
        acados_process.resolve_python(str(tmp_path / "nope"), environ)
    with pytest.raises(ValueError, match=r"^ETMPC_ACADOS_PYTHON .*: no such file"):
        acados_process.resolve_python(None, {acados_process.ENV_VAR: str(tmp_path / "nope")})


def test_the_peer_answers_every_request_on_its_own_line_and_errors_as_answers(tmp_path) -> None:
    # The protocol without acados: the peer's script under this interpreter, requests that need no build.
    script = acados_process.PEER_SCRIPT
    requests = [
        {"op": "reset", "name": "two_link"},
        {"op": "teleport"},
        {"op": "solve", "name": "ur5", "variant": "sqp", "x": [0.0]},
        {"op": "quit"},
        {"op": "reset", "name": "after quit: never read"},
    ]
    out = subprocess.run(
        [sys.executable, str(script), str(tmp_path)],
        input="".join(json.dumps(r) + "\n" for r in requests),
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    answers = [json.loads(line) for line in out.stdout.splitlines()]
    assert [a["ok"] for a in answers] == [False, False, False]
    assert answers[0]["error"] == "ValueError: no OCP named 'two_link' was built (built: [])"
    assert answers[1]["error"].startswith("ValueError: unknown op 'teleport'; known: hello, build, reset")
    assert "no OCP named 'ur5'" in answers[2]["error"]


def _nmpc(**overrides):
    import gymnasium as gym

    import etmpc_gym  # noqa: F401
    from etmpc_gym.mpc.nmpc import RobustNMPC

    env = gym.make(acados_compare.ENV_IDS["two_link"])
    x0 = env.reset(seed=0)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return RobustNMPC.for_env(env, horizon=acados_compare.HORIZON, **overrides), x0


def test_the_exported_problem_is_the_nmpcs_ocp_as_plain_data() -> None:
    mpc, x0 = _nmpc()
    problem = json.loads(json.dumps(acados_compare.export_problem(mpc, x0)))  # what crosses the pipe
    n, nx, nu = mpc.settings.horizon, mpc.robot.nx, mpc.robot.nu
    assert problem["horizon"] == n and problem["dt"] == mpc.settings.dt
    assert np.array_equal(problem["x_start"], x0)
    lower, upper = mpc.state_bounds()
    assert np.array(problem["lbx"]).shape == (n + 1, nx) and np.array(problem["lbu"]).shape == (n, nu)
    assert np.array_equal(np.array(problem["lbx"])[1:], lower[1:])  # tightened per stage
    assert np.array_equal(np.array(problem["ubx"])[1:], upper[1:])
    assert np.all(np.diff(np.array(problem["ubx"])[1:, 0]) <= 0)  # the tightening grows along the horizon
    assert problem["alpha_v"] == pytest.approx(mpc.terminal.alpha_v)
    assert np.array_equal(problem["P"], mpc.terminal.P) and np.array_equal(problem["K"], mpc.terminal.K)
    # the decoded RK4 map is the NMPC's, to round-off, at random states and inputs
    F = decode_sx_function(problem["F"])
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, u = rng.uniform(-1, 1, nx), rng.uniform(-5, 5, nu)
        expected = np.asarray(mpc.F(x, u)).ravel()
        assert np.allclose(np.asarray(F(x, u)).ravel(), expected, rtol=1e-14, atol=1e-14)
    f = decode_sx_function(problem["f"])  # acados' ERK integrates the continuous dynamics itself
    assert np.allclose(np.asarray(f(x, u)).ravel(), np.asarray(mpc.f(x, u)).ravel(), rtol=1e-14, atol=1e-12)
    # our fastest mode solves the same OCP (one export serves both)
    fast, _ = _nmpc(qp_solver="hpipm", real_time_iteration=True)
    assert acados_compare._same_ocp(problem, acados_compare.export_problem(fast, x0))
    parametric, _ = _nmpc(parametric=True)
    with pytest.raises(ValueError, match="needs terminal='set' and parametric=False"):
        acados_compare.export_problem(parametric, x0)


def test_the_sx_encoding_names_operations_and_refuses_what_it_cannot_rebuild() -> None:
    import casadi as ca

    x, y = ca.SX.sym("x", 2), ca.SX.sym("y")
    fun = ca.Function("g", [x, y], [ca.vertcat(ca.sin(x[0]) * y / x[1], 2 * ca.sqrt(y) - x[0] ** 3)])
    data = encode_sx_function(fun)
    assert data["inputs"] == [["i0", 2], ["i1", 1]] and data["outputs"] == [["o0", 2]]
    assert {"OP_SIN", "OP_SQRT", "OP_DIV"} <= {op for op, *_ in data["instructions"]}
    rebuilt = decode_sx_function(json.loads(json.dumps(data)))
    point = ([0.3, -0.7], 2.5)
    assert np.array_equal(np.asarray(rebuilt(*point)), np.asarray(fun(*point)))
    with pytest.raises(ValueError, match="uses OP_FABS, which the acados peer cannot rebuild"):
        encode_sx_function(ca.Function("h", [x], [ca.fabs(x)]))
    with pytest.raises(ValueError, match="needs an SX function, got MXFunction"):
        encode_sx_function(ca.Function("m", [ca.MX.sym("z")], [ca.MX.sym("z") * 0]))


def _round(wall: float, own: float, cost: float, parts: dict | None = None) -> dict:
    return {
        "wall_median": wall,
        "wall_p95": 2 * wall,
        "own_median": own,
        "own_p95": 2 * own,
        "iterations_mean": 1.0,
        "cold_wall": 10 * wall,
        "cost": cost,
        "failures": 0,
        "parts_median": parts or {},
    }


def _recorded() -> dict:
    """Three interleaved rounds as `compare` records them (made-up numbers, ratios chosen per round)."""
    runs = {
        "ours": [_round(1e-3, 0.5e-3, 2.0), _round(2e-3, 1e-3, 2.0), _round(1e-3, 0.5e-3, 2.0)],
        "ours_fast": [_round(0.5e-3, 0.25e-3, 2.0), _round(1e-3, 0.5e-3, 2.0), _round(0.6e-3, 0.3e-3, 2.0)],
        "acados_sqp": [_round(2e-3, 0.4e-3, 2.0 + 2e-6, {"lin": 1e-4, "qp": 2e-4})] * 3,
        "acados_rti": [_round(1e-3, 0.2e-3, 2.0)] * 3,
    }
    rows = acados_compare.summarize_rounds(runs)
    for row in rows:
        row.update(robot="two_link", loop="nominal")
    versions = {"acados_package": "0.2.2", "casadi": "3.6.7", "interface": "cython"}
    return {"versions": versions, "qp_solver": "PARTIAL_CONDENSING_HPIPM", "hpipm_mode": "SPEED"} | {
        "integrator": "ERK",
        "interface": "cython",
        "steps": 150,
        "repeats": 3,
        "rows": rows,
    }


def test_rounds_are_compared_round_by_round_with_the_counterpart() -> None:
    rows = {r["variant"]: r for r in _recorded()["rows"]}
    assert "vs" not in rows["ours"]
    sqp = rows["acados_sqp"]
    # acados' rounds took 2 ms against ours' 1, 2 and 1 ms: per-round ratios 2, 1, 2
    assert sqp["vs"] == "ours" and sqp["ratio"] == pytest.approx(2.0)
    assert sqp["ratio_spread"] == pytest.approx([1.0, 2.0])
    assert sqp["ratio_own"] == pytest.approx(0.8)
    assert sqp["cost_rel_diff"] == pytest.approx(1e-6)
    assert sqp["own_parts_ms"] == pytest.approx({"lin": 0.1, "qp": 0.2})  # acados' own split
    assert "own_parts_ms" not in rows["ours"]
    rti = rows["acados_rti"]
    assert rti["vs"] == "ours_fast" and rti["ratio"] == pytest.approx(1 / 0.6)
    assert rti["ratio_spread"] == pytest.approx([1.0, 2.0])
    assert rows["ours"]["wall_median_ms"] == pytest.approx(1.0)
    assert rows["ours"]["wall_spread_ms"] == pytest.approx([1.0, 2.0])
    assert rows["ours"]["wall_p95_ms"] == pytest.approx(2.0)


def test_the_report_rows_of_recorded_acados_numbers() -> None:
    recorded = _recorded()
    rows = {r[2]: r for r in acados_rows(recorded)}
    assert rows["acados_sqp"][3] == "2.000 [2.000, 2.000]"
    assert rows["acados_sqp"][6] == "0.21"  # the figure quoted from another machine, beside this run's
    assert rows["acados_sqp"][7:10] == ["ours", "2.00 [1.00, 2.00]", "0.80"]
    assert rows["acados_sqp"][12] == "1.0e-06"
    assert rows["ours"][6:10] == ["-", "-", "-", "-"]
    text = "\n".join(acados_lines(recorded))
    assert "PARTIAL_CONDENSING_HPIPM" in text and "cython interface" in text and "3 rounds" in text
    assert "ERK dynamics" in text
    markdown = acados_lines(recorded, markdown=True)
    assert markdown[2].startswith("| robot | loop | variant |") and len(markdown) == 2 + 2 + 4
    assert acados_lines({"error": "the peer has stopped"}) == [
        "acados: not run (error: the peer has stopped)"
    ]


def test_vector_throughput_rows_and_table() -> None:
    """`etmpc throughput --vector`'s measurement on the 2-link ids: one row per cell, ratios per round."""
    from benchmarks.speed.vector_throughput import vector_markdown, vector_rates

    ids = ("etmpc_gym/TwoLinkArmTrigger-v0", "etmpc_gym/TwoLinkArm-v0")
    results = vector_rates((1, 2), (0.0, 1.0), 16, 2, 0, False, ids=ids)
    cells = {(row["env_id"], row["B"], row["solve_rate"]) for row in results["rows"]}
    assert cells == {(ids[0], b, p) for b in (1, 2) for p in (0.0, 1.0)} | {(ids[1], b, 0.0) for b in (1, 2)}
    for row in results["rows"]:
        assert len(row["rates"]) == len(row["single_rates"]) == 2 and row["ratio"] > 0
        lo, hi = row["ratio_range"]
        assert lo <= row["ratio"] <= hi
    (hold,) = results["hold"]
    assert hold["B"] == 2 and hold["batch_seconds"] > 0 and hold["single_seconds"] > 0
    table = vector_markdown(results, 2)
    assert "TwoLinkArmTrigger-v0` | 2 | 100%" in table and "hold step per env" in table
