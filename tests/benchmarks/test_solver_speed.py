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
