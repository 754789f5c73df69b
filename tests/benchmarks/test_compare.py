from __future__ import annotations

import csv
import re

import pytest

from agents.specs import make_agent
from benchmarks.compare import cell_settings, main, parse_disturbance


def test_quick_comparison_writes_its_outputs(tmp_path) -> None:
    out = main(["--quick", "--agents", "periodic:1", "et:0.5", "threshold:0.02", "--out", str(tmp_path)])
    agents = {row["agent"] for row in out["rows"]}
    assert agents == {"periodic:1", "et:0.5", "threshold:0.02"}
    baseline = next(r for r in out["rows"] if r["agent"] == "periodic:1")
    assert baseline["solves"] == 60 and baseline["solves_saved_pct"] == 0.0 and baseline["cost_ratio"] == 1.0
    threshold = next(r for r in out["rows"] if r["agent"] == "threshold:0.02")
    assert threshold["solves"] < 60
    with open(tmp_path / "compare.csv") as handle:
        assert len(list(csv.DictReader(handle))) == 3
    assert (tmp_path / "pareto.png").stat().st_size > 0
    assert "threshold:0.02" in (tmp_path / "compare.md").read_text()


def test_specs() -> None:
    assert parse_disturbance("uniform:0.01") == ("uniform", 0.01)
    assert parse_disturbance("none") == ("none", None)
    with pytest.raises(ValueError, match="unknown agent 'magic:1'"):
        make_agent("magic:1", None, 0)
    with pytest.raises(ValueError, match="sigma must be in"):
        main(["--quick", "--agents", "et:1.5", "--out", "unused"])  # before any cell runs


def test_hold_modes_run_on_their_own_environments(tmp_path) -> None:
    agents = ["periodic:2", "periodic:2@feedback", "cost:2,0.1@feedback+dual"]
    argv = ["--seeds", "0", "--steps", "30", "--horizon", "8", "--agents", *agents, "--out", str(tmp_path)]
    out = main([*argv, "--tightening", "lipschitz"])  # the tube's holds apply its feedback in both modes
    rows = {row["agent"]: row for row in out["rows"]}
    assert set(rows) == {"periodic:1", *agents}
    assert rows["periodic:2"]["steps"] == 30
    assert rows["periodic:2"]["solves"] >= 15 and rows["periodic:2@feedback"]["solves"] >= 15
    assert rows["periodic:2"]["cost"] != rows["periodic:2@feedback"]["cost"]  # the hold law acts
    assert rows["cost:2,0.1@feedback+dual"]["check_time_mean"] > 0
    assert rows["periodic:1"]["check_time_mean"] >= 0
    assert "check ms per step" in (tmp_path / "compare.md").read_text()


def test_rerun_skips_finished_cells(tmp_path) -> None:
    argv = [
        "--quick",
        "--agents",
        "periodic:1",
        "threshold:0.02",
        "--out",
        str(tmp_path),
        "--backend",
        "serial",
    ]
    main(argv)
    cells = sorted((tmp_path / "cells").glob("*.json"))
    assert len(cells) == 2  # one cell per (agent, scenario), every seed: the benchmark's cells
    stamps = [cell.stat().st_mtime_ns for cell in cells]
    again = main(argv)
    assert [cell.stat().st_mtime_ns for cell in cells] == stamps  # not recomputed
    assert {r["agent"] for r in again["rows"]} == {"periodic:1", "threshold:0.02"}


def test_the_feedback_tightening_gives_a_valid_robust_bound(tmp_path, capsys) -> None:
    out = main(["--quick", "--agents", "periodic:1", "--tightening", "feedback", "--out", str(tmp_path)])
    (row,) = out["rows"]
    assert row["robust_bound"] > 0.01  # uniform:0.01 is within the guarantee (about 0.048 on the 2-link arm)
    printed = capsys.readouterr().out
    assert re.search(r"uniform:0.01 +\(0.01 <= robust bound 0\.0[1-9]\d*\)", printed), printed
    assert "(0.01 <= robust bound 0.0" in (tmp_path / "compare.md").read_text()


def test_cell_settings() -> None:
    assert cell_settings("two_link", 12).tightening == "auto"
    assert cell_settings("two_link", 12, "lipschitz").tightening == "lipschitz"
    feedback = cell_settings("ur5", 12, "feedback")
    # the library's self-designing tube: no hand-tuned fraction per robot
    assert (feedback.tightening, feedback.horizon, feedback.feedback_input_fraction) == ("feedback", 12, None)
    assert cell_settings("/some/arm.urdf", 20, "feedback") == cell_settings("two_link", 20, "feedback")
    with pytest.raises(ValueError, match="tightening must be one of lipschitz, feedback, auto, got 'tube'"):
        cell_settings("two_link", 20, "tube")


def test_a_urdf_path_gets_a_figure_of_its_own(tmp_path) -> None:
    # A robot given by its URDF path: the per-robot figure is named after the file, not written into
    # a folder named after the path (which does not exist: the run failed after the whole sweep).
    from etmpc_gym.robot_catalog import ROBOTS, example_robot_data_dir

    urdf = example_robot_data_dir() / ROBOTS["double_pendulum_simple"].urdf
    argv = ["--robots", str(urdf), "two_link", "--seeds", "0", "--steps", "3", "--horizon", "5"]
    main([*argv, "--agents", "periodic:2", "--backend", "serial", "--out", str(tmp_path)])
    figures = sorted(path.name for path in tmp_path.glob("pareto_*.png"))
    assert figures == ["pareto_double_pendulum_simple.png", "pareto_two_link.png"]


def test_compare_is_the_benchmarks_runner_on_a_scenario_set(tmp_path) -> None:
    import benchmarks.compare as compare
    from benchmarks.bench import load_results
    from benchmarks.bench.scenarios import compare_taskset

    assert not hasattr(compare, "make_env") and not hasattr(compare, "run_cell")  # one make_env, one cell
    argv = ["--seeds", "0", "1", "--steps", "12", "--backend", "serial"]
    out = main([*argv, "--agents", "periodic:2", "every:2", "--out", str(tmp_path)])
    doc = load_results(tmp_path / "bench.json")  # the benchmark's results document, validated
    taskset = compare_taskset(["two_link"], ["uniform:0.01"], [0, 1], 12, cell_settings("two_link", 20))
    assert doc["benchmark"]["name"] == "compare" and doc["benchmark"]["hash"] == taskset.content_hash()
    assert out["results"]["benchmark"] == doc["benchmark"]
    assert set(doc["agents"]) == set(out["results"]["agents"]) == {"periodic:1", "periodic:2", "every:2"}
    assert "`every:2`" in (tmp_path / "bench.md").read_text()
    rows = {(r["agent"], r["seed"]): r for r in out["rows"]}
    # a self-triggered agent runs on the self-triggered twin: it measures once per hold of 2 steps
    assert rows["every:2", 0]["measurements"] == 6 and rows["every:2", 0]["measurements_saved_pct"] == 50.0
    assert rows["periodic:2", 0]["measurements_saved_pct"] == 0.0  # measures every step, solves every 2nd
    assert rows["periodic:2", 0]["solves"] == rows["every:2", 0]["solves"] == 6
    # the rows carry the benchmark's score of the same episode
    card = doc["agents"]["every:2"]["tasks"]["two_link/uniform:0.01"]
    assert [e["score"] for e in card["episodes"]] == [rows["every:2", s]["score"] for s in (0, 1)]


def test_video_writes_one_episode_per_agent(tmp_path) -> None:
    pytest.importorskip("imageio", reason="the viewer extra writes the videos")
    argv = ["--quick", "--agents", "periodic:2", "every:2", "--steps", "6", "--video", "--out", str(tmp_path)]
    main(argv)
    names = sorted(p.name for p in (tmp_path / "video").iterdir())
    assert names == ["comparison.gif", "periodic_1.gif", "periodic_2.gif"]  # every:2 is self-triggered
