from __future__ import annotations

import json

from benchmarks.solver_speed import main


def test_quick_run_writes_the_two_link_sqp_cell(tmp_path, capsys) -> None:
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


def test_slow_references_run_only_with_slow(tmp_path, capsys) -> None:
    results = main(["--robots", "panda", "--backends", "ipopt", "--out", str(tmp_path)])
    assert results["skipped"] == [["panda", "ipopt"]] and results["cells"] == []
    assert "panda      ipopt            skipped: a slow reference (--slow runs it)" in capsys.readouterr().out
    assert all(t["ok"] is None for t in results["targets"])  # nothing ran, nothing judged


def test_qp_comparison_interleaves_variants_and_times_the_trigger_steps(tmp_path) -> None:
    from benchmarks.solver_speed import main

    args = ["--qp", "--robots", "two_link", "--horizons", "15", "--steps", "30", "--repeats", "1"]
    results = main([*args, "--backends", "sqp", "--out", str(tmp_path)])
    rows = results["rows"]
    assert {r["variant"] for r in rows} == {"qrqp", "hpipm", "qrqp_rti", "hpipm_rti"}
    assert {r["loop"] for r in rows} == {"nominal", "perturbed"}
    for row in rows:
        assert row["failures"] == 0
        assert row["cost_rel_diff"] <= 1e-4  # same OCP, same loop: the modes differ only in convergence
    trigger = results["trigger_steps"]
    for variant in ("rules", "no_rules"):
        steps = trigger[variant]
        assert 0 < trigger["torque"] < steps["hold"] and 0 < steps["solve"] < steps["solve_step"]
    assert (tmp_path / "qp_speed.json").is_file()
