from __future__ import annotations

from benchmarks.rule_study import main, markdown, study, targets


def test_targets_compare_each_rule_with_periodic_in_its_own_time_model() -> None:
    rows = targets("two_link", [0], 25, 0.5, "uniform:0.01", caps=(0.5,), tube=False)
    assert [r["rule"] for r in rows] == ["(24a)/(24b)", "(24a)/(24b), feedback hold", "(19) corrected"]
    for row in rows:
        assert 0 <= row["holds_first_20"] <= 20
        assert row["solves"] + row["holds_first_20"] >= 20 - 5  # holds only count within the first 20
        assert row["violations"] == 0
    # Under disturbance the discrete rule with plan constants holds on the first plan (it would not with
    # the constants over X x U, see below).
    assert rows[0]["holds_first_20"] >= 5


def test_study_rows_and_table() -> None:
    rows = study("two_link", [0], 25, "uniform:0.01", grids=((0.05, 10, 0.5),))
    assert len(rows) == 9  # 3 constants modes x 3 sigmas
    box = [r for r in rows if r["constants"] == "box"]
    assert all(r["holds_first_20"] == 0 for r in box)  # 1e26-size constants never hold
    plan = [r for r in rows if r["constants"] == "plan"]
    assert max(r["holds_first_20"] for r in plan) > 0
    text = markdown([], rows, 0.5)
    assert text.count("| two_link | 0.05 | 10 |") == 9


def test_main_writes_outputs(tmp_path) -> None:
    out = main(["--quick", "--no-study", "--seeds", "1", "--out", str(tmp_path)])
    assert (tmp_path / "rule_study.json").exists() and "(19) corrected" in (
        tmp_path / "rule_study.md"
    ).read_text()
    # two caps x three rules, and the feedback tube with the two discrete rules
    assert out["study"] == [] and len(out["targets"]) == 8
    tube = [r for r in out["targets"] if r["tightening"] == "feedback tube"]
    assert [r["rule"] for r in tube] == ["(24a)/(24b)", "(24a)/(24b), feedback hold"]
    assert all(r["violations"] == 0 for r in tube)


def test_an_explicit_steps_wins_over_quick(tmp_path) -> None:
    out = main(["--quick", "--no-study", "--seeds", "1", "--steps", "5", "--out", str(tmp_path)])
    assert out["steps"] == 5
