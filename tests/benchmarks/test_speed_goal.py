from __future__ import annotations

from benchmarks.speed.goal import main, measure


def test_measure_times_set_goal_and_solves_interleaved() -> None:
    row = measure("two_link", goals=3, repeats=3, horizon=5)
    assert len(row["repeats"]) == 3 and row["rebuilt"] is False
    for key in ("set_goal", "cold_solve", "warm_solve"):
        low, high = row[key + "_range"]
        assert 0 < low <= row[key + "_median"] <= high
    assert 0 <= row["cold_success"] <= 1 and row["passed"] is None


def test_main_writes_the_table(tmp_path) -> None:
    main(["--robots", "two_link", "--goals", "2", "--repeats", "1", "--horizon", "5", "--out", str(tmp_path)])
    assert "set_goal ms" in (tmp_path / "goal_speed.md").read_text()


def test_etmpc_speed_reaches_the_goal_measurement(tmp_path) -> None:
    from benchmarks.cli import main as cli_main

    out = tmp_path / "goal"
    assert (
        cli_main(["speed", "--goal", "--quick", "--robots", "two_link", "--repeats", "1", "--out", str(out)])
        == 0
    )
    assert "set_goal ms" in (out / "goal_speed.md").read_text()
