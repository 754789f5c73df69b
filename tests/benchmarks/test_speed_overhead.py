from __future__ import annotations

from benchmarks.speed.overhead import main, measure


def test_measure_times_the_three_calls_interleaved() -> None:
    row = measure("two_link", steps=6, repeats=2, horizon=5)
    assert row["loop"] == "uniform 0.01" and measure("two_link", 4, 1, 5, bound=None)["loop"] == "nominal"
    assert len(row["repeats"]) == 2 and row["repeats"][0]["steps"] == 6
    for key in ("solve_median", "analysis_median", "check_median"):
        assert row[key] > 0
        low, high = row[key + "_range"]
        assert low <= row[key] <= high
    ratios = sorted(r["analysis_ratio"] for r in row["repeats"])
    assert ratios[0] <= row["analysis_ratio"] <= ratios[-1]


def test_main_writes_the_table(tmp_path) -> None:
    main(["--quick", "--steps", "5", "--repeats", "1", "--out", str(tmp_path)])
    assert "analysis / solve" in (tmp_path / "trigger_overhead.md").read_text()


def test_speed_runs_it_with_overhead(tmp_path) -> None:
    from benchmarks.speed import main as speed

    out = speed(["--overhead", "--quick", "--steps", "4", "--repeats", "1", "--out", str(tmp_path)])
    assert [r["loop"] for r in out["rows"]] == ["nominal", "uniform 0.01"]


def test_step_costs_time_holds_and_solves_against_the_torque_step() -> None:
    from benchmarks.speed.overhead import STEP_VARIANTS, step_costs, step_markdown

    result = step_costs("two_link", repeats=2, episodes=1, period=3)
    for key in ("torque", "mpc_overhead"):  # the torque step, and solving by hand before it
        assert result[key] > 0 and result[key + "_range"][0] <= result[key] <= result[key + "_range"][1]
    for name in STEP_VARIANTS:
        row = result[name]
        assert row["hold"] > 0 and row["solve_overhead"] > 0
        for ratio in ("hold_over_torque", "overhead_over_torque", "overhead_over_mpc"):
            low, high = row[ratio + "_range"]
            assert 0 < low <= row[ratio] <= high
        for ratio in ("hold_over_torque", "overhead_over_torque"):
            assert row[ratio + "_ok"] == (row[ratio] <= 1.5)
    assert "hold / torque" in step_markdown(result) and "by hand" in step_markdown(result)


def test_main_with_step_costs_writes_its_table(tmp_path) -> None:
    main(["--step-costs", "--quick", "--repeats", "1", "--out", str(tmp_path)])
    assert "(solve step - solve) / torque" in (tmp_path / "trigger_steps.md").read_text()
