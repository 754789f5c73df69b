from __future__ import annotations

import json

from benchmarks.solver_speed import main


def test_quick_run_writes_the_two_link_sqp_cell(tmp_path) -> None:
    main(["--quick", "--out", str(tmp_path)])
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
