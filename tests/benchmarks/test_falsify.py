"""`etmpc falsify`: the cells, the counts, resuming, the output files and the argument checks."""

from __future__ import annotations

import json

import pytest

from benchmarks.cli import main as cli
from benchmarks.falsify import falsify, main
from benchmarks.falsify_cells import COUNTS, episodes, parse_kind


def _cell(**changes) -> dict:
    cell = {
        "robot": "two_link",
        "kind": "adversarial",
        "agent": "periodic:2",
        "bound": 0.01,
        "seeds": [0, 1],
        "steps": 6,
        "horizon": 20,
        "tightening": "default",
        "input_fraction": None,
    }
    return cell | changes


def test_parse_kind() -> None:
    assert parse_kind("uniform") == ("uniform", {})
    assert parse_kind("adversarial") == ("adversarial", {})
    assert parse_kind("adversarial:deviation") == ("adversarial", {"objective": "deviation"})
    with pytest.raises(ValueError, match="unknown adversary objective"):
        parse_kind("adversarial:chaos")
    with pytest.raises(ValueError, match="takes no option"):
        parse_kind("uniform:0.1")
    with pytest.raises(ValueError, match="unknown disturbance 'storm'.*corners"):
        parse_kind("storm")


def test_a_design_run_beyond_its_bound_is_caught() -> None:
    # An NMPC designed for 0.01 against an adversary of 1.5 rad/s per step on the velocities: X breaks.
    result = episodes(_cell(bound=1.5, design_bound=0.01, agent="periodic:1", steps=8))
    assert result["episodes"] == 1 and result["steps"] >= 1
    assert result["x_violations"] >= 1 and result["episodes_violating"] == 1
    assert result["worst_x_excess"] > 1e-9 and result["min_x_margin"] < 0
    assert any(what == "X" and seed == 0 for seed, _, what in result["examples"])
    # The same episode at the design's own bound stays inside X: the adversary drives the state onto the
    # boundary the tightening allows (to round-off), no further.
    inside = episodes(_cell(bound=0.01, agent="periodic:1", steps=8))
    assert inside["x_violations"] == 0 and inside["min_x_margin"] > -1e-12


def test_start_noise_makes_the_adversarys_episodes_differ() -> None:
    # The adversary is deterministic: without noise on the start every seed gives the same episode.
    def margin(first: int, noise: float) -> float:
        return episodes(_cell(seeds=[first, first + 1], reset_noise=noise))["min_x_margin"]

    assert margin(0, 0.0) == margin(1, 0.0)
    assert margin(0, 0.05) != margin(1, 0.05)


def test_feedback_holds_are_checked_before_clipping() -> None:
    result = episodes(
        _cell(tightening="feedback", input_fraction=[1.0, 0.3], bound=0.03, agent="periodic:4", steps=9)
    )
    assert result["steps"] == 9 and result["solves"] == 3 and result["largest_hold"] == 3
    assert result["x_violations"] == result["u_violations"] == result["failed"] == 0
    assert result["worst_u_excess"] <= 1e-6 and result["worst_e"] > 0


def test_quick_run_writes_the_summary_and_resumes(tmp_path, capsys) -> None:
    def args(episodes: int) -> list[str]:
        return [
            "--robots", "two_link", "--disturbances", "adversarial", "uniform", "--agents", "periodic:2",
            "threshold:0.05", "--episodes", str(episodes), "--chunk", "1", "--steps", "5", "--backend",
            "serial", "--out", str(tmp_path), "--quick", "--tightening", "lipschitz",
        ]  # fmt: skip

    rows = main(args(2))
    assert len(rows) == 4
    for row in rows:
        assert row["episodes"] == 2 and row["steps"] == 10 and row["bound"] == 0.01
        assert set(COUNTS) <= set(row)
    cells = sorted((tmp_path / "cells").glob("*.json"))
    assert len(cells) == 8  # 2 disturbances x 2 agents x 2 chunks
    stamps = [path.stat().st_mtime_ns for path in cells]
    saved = json.loads((tmp_path / "falsify.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(rows))
    assert (tmp_path / "falsify.csv").read_text().count("\n") == 5
    table = (tmp_path / "falsify.md").read_text()
    assert "| two_link | 0.01 (0.01) | adversarial | `periodic:2` | 2 |" in table
    assert "falsify.md" in capsys.readouterr().out
    assert main(args(2)) == rows  # resumed: every cell read back, none run again
    assert [path.stat().st_mtime_ns for path in cells] == stamps
    more = main(args(3))  # one more seed: 4 new cells
    assert len(list((tmp_path / "cells").glob("*.json"))) == 12
    assert [path.stat().st_mtime_ns for path in cells] == stamps
    assert all(row["episodes"] == 3 for row in more)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--disturbances", "storm"], "unknown disturbance 'storm'"),
        (["--agents", "et:1.5"], r"sigma must be in \(0, 1\)"),
        (["--bound", "-1"], "--bound must be finite and >= 0"),
        (["--input-fraction", "0.5"], "pass --tightening feedback too"),
        (["--tightening", "feedback", "--input-fraction", "1.5"], r"must be in \(0, 1\]"),
        (["--episodes", "0"], "--episodes must be an integer >= 1"),
        (["--reset-noise", "-0.1"], "--reset-noise must be finite and >= 0"),
        (["--robots", "no_such_arm"], "no_such_arm"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, args, message) -> None:
    import re

    code = cli(["falsify", "--quick", "--out", str(tmp_path / "out"), *args])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith("etmpc falsify: error: ") and re.search(message, err)


def test_help(capsys) -> None:
    assert cli(["falsify", "--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: etmpc falsify ")
    options = (
        "--bound",
        "--design-bound",
        "--reset-noise",
        "--start",
        "--disturbances",
        "--agents",
        "--quick",
    )
    for option in options:
        assert option in text


def test_falsify_raises_on_failed_cells(tmp_path) -> None:
    with pytest.raises(RuntimeError, match="cells failed"):
        falsify(["two_link"], tmp_path, kinds=("uniform",), agents=("periodic:99",), episodes_per=1,
                steps=2, backend="serial")  # fmt: skip


def test_failures_from_an_infeasible_start_are_counted_apart() -> None:
    # Designed for a large bound (0.05) the tube's tightened OCP cannot reach its terminal set from the
    # robot's start: the first solves fail there (no guarantee covers a start outside the feasible set);
    # once a solve succeeds, recursive feasibility holds and no solve fails again.
    bound = 0.05
    result = episodes(_cell(tightening="feedback", bound=bound, agent="periodic:1", steps=8))
    assert result["start_failed"] >= 1 and result["failed"] == 0
    assert result["solves"] == result["steps"] == 8
    assert all(what == "failed start" for _, _, what in result["examples"])


def test_failed_solves_the_certified_candidate_rescues_are_counted_apart(monkeypatch) -> None:
    # Two solver failures, one rescued by the retry at the certified candidate, one by the candidate
    # itself: neither is a failed solve of the target (no plan feasible for the OCP).
    import dataclasses

    from benchmarks import falsify_cells

    make = falsify_cells._make_env
    count = {"solves": 0}

    def make_failing(cell, options):
        env = make(cell, options)
        mpc = env.unwrapped.mpc
        real = mpc.solve

        def solve(x, *, shift=1, warm_start=True, relaxed=False):
            result = real(x, shift=shift, warm_start=warm_start, relaxed=relaxed)
            if relaxed:
                return result
            count["solves"] += shift > 0
            if count["solves"] in (3, 4) and (shift > 0 or count["solves"] == 4):
                mpc.reset()
                return dataclasses.replace(result, success=False, status="Maximum_Iterations_Exceeded")
            return result

        monkeypatch.setattr(mpc, "solve", solve)
        return env

    monkeypatch.setattr(falsify_cells, "_make_env", make_failing)
    result = episodes(
        _cell(tightening="feedback", input_fraction=[1.0, 0.3], bound=0.03, agent="periodic:1", steps=6)
    )
    assert result["rescued_retry"] == 1 and result["rescued_candidate"] == 1
    assert result["failed"] == result["start_failed"] == result["recovered"] == 0
    assert result["x_violations"] == result["u_violations"] == 0 and result["solves"] == 6
    assert [what for _, _, what in result["examples"]] == ["rescued by warm_retry", "rescued by candidate"]
    assert [step for _, step, _ in result["examples"]] == [2, 3]
    assert {"rescued_retry", "rescued_candidate"} <= set(COUNTS)
