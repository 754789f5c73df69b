"""`etmpc falsify --start feasible`: the bisection, the start it finds, the episodes from it, the report."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks import falsify as falsify_module
from benchmarks.falsify import falsify, main
from benchmarks.falsify_cells import _start_options, episodes
from benchmarks.falsify_start import bisect_feasible, feasible_start, robot_start

# Designed for 0.05 the 2-link tube's OCP has no first plan from the robot's start (test_falsify).
DESIGN = {"robot": "two_link", "bound": 0.05, "horizon": 20, "tightening": "feedback", "input_fraction": None}


@settings(max_examples=80, deadline=None)
@given(st.floats(0.0, 0.999), st.integers(0, 12))
def test_the_bisection_brackets_the_edge_of_a_feasible_interval(edge: float, steps: int) -> None:
    calls = []

    def feasible(t: float) -> bool:
        calls.append(t)
        return t <= edge

    fraction, tried = bisect_feasible(feasible, steps=steps)
    assert fraction <= edge and edge - fraction <= 2.0**-steps
    assert [t for t, _ in tried] == calls and len(calls) == steps + 2
    assert all(ok == (t <= edge) for t, ok in tried)


def test_the_bisection_takes_a_feasible_end_and_rejects_an_infeasible_goal() -> None:
    assert bisect_feasible(lambda t: True) == (1.0, [(1.0, True)])
    with pytest.raises(ValueError, match="fraction 0, the goal"):
        bisect_feasible(lambda t: False)
    for steps in (-1, 1.5, True):
        with pytest.raises(ValueError, match="steps must be an integer >= 0"):
            bisect_feasible(lambda t: True, steps=steps)


@pytest.fixture(scope="module")
def start() -> dict:
    return feasible_start(DESIGN, steps=5)


def test_the_feasible_start_lies_on_the_segment_and_its_first_solve_succeeds(start) -> None:
    from benchmarks.falsify_cells import _make_env

    own = robot_start("two_link")
    assert own["kind"] == "robot" and own["fraction"] == 1.0
    assert start["kind"] == "feasible" and 0 < start["fraction"] < 1
    env = _make_env({"kind": "uniform", "steps": 1, "agent": "periodic:1", **DESIGN}, {})
    mpc = env.unwrapped.mpc
    goal = mpc.problem.x_goal
    x = np.asarray(start["state"])
    np.testing.assert_allclose(x, goal + start["fraction"] * (np.asarray(own["state"]) - goal))
    assert start["distance"] == pytest.approx(np.linalg.norm(x - goal))
    assert start["distance"] == pytest.approx(start["fraction"] * own["distance"])
    assert [1.0, False] in start["tried"] and [start["fraction"], True] in start["tried"]
    mpc.reset()
    assert mpc.solve(x).success
    env.close()


def test_episodes_start_there_plus_the_seeded_noise(start) -> None:
    cell = {"start": start["state"], "reset_noise": 0.05}
    x0, x0_again, x1 = (_start_options(cell, s)["state"] for s in (0, 0, 1))
    np.testing.assert_array_equal(x0, x0_again)
    assert not np.array_equal(x0, x1)
    assert np.all(np.abs(x0 - np.asarray(start["state"])) <= 0.05)
    assert _start_options({"reset_noise": 0.05}, 0) is None  # the robot's start: the environment's noise
    # From the feasible start no solve fails (from the robot's start the first ones do, test_falsify).
    result = episodes(
        {"kind": "adversarial", "agent": "periodic:1", "seeds": [0, 1], "steps": 4, **DESIGN}
        | {"start": start["state"], "reset_noise": 0.0}
    )
    assert result["start_failed"] == result["failed"] == 0 and result["solves"] == 4
    assert result["x_violations"] == result["u_violations"] == 0


def test_the_run_reports_the_start_and_keeps_it(tmp_path, monkeypatch, start) -> None:
    calls = []

    def found(design: dict) -> dict:
        calls.append(design)
        return start

    monkeypatch.setattr(falsify_module, "feasible_start", found)
    args = [
        "--robots", "two_link", "--tightening", "feedback", "--bound", "0.05", "--disturbances", "uniform",
        "--agents", "periodic:1", "--episodes", "1", "--steps", "2", "--backend", "serial",
        "--out", str(tmp_path), "--start", "feasible", "--reset-noise", "0",
    ]  # fmt: skip
    rows = main(args)
    assert len(calls) == 1 and rows[0]["start"] == start and rows[0]["start_failed"] == 0
    saved = json.loads((tmp_path / "falsify.json").read_text())
    assert saved["settings"]["start"] == "feasible"
    assert saved["settings"]["starts"]["two_link"]["distance"] == start["distance"]
    table = (tmp_path / "falsify.md").read_text()
    assert f"two_link: the feasible start, {start['fraction']:.3g} of the way" in table
    assert f"{start['distance']:.4g} from the goal" in table
    cells = [json.loads(p.read_text()) for p in (tmp_path / "cells").glob("*.json")]
    assert [c["cell"]["start"] for c in cells] == [start["state"]]
    assert main(args) == rows and len(calls) == 1  # the start is read back from out/starts


def test_without_the_option_the_cells_keep_their_keys(tmp_path) -> None:
    rows = falsify(
        ["two_link"], tmp_path, kinds=("uniform",), agents=("periodic:1",), episodes_per=1, steps=1,
        tightening="lipschitz", backend="serial",
    )  # fmt: skip
    assert rows[0]["start"] == robot_start("two_link")
    (cell,) = [json.loads(p.read_text())["cell"] for p in (tmp_path / "cells").glob("*.json")]
    assert "start" not in cell
    with pytest.raises(ValueError, match="start must be one of robot, feasible"):
        falsify(["two_link"], tmp_path, start="goal")


def test_a_seed_stride_gives_every_agent_seeds_of_its_own(tmp_path) -> None:
    def run(stride: int, episodes: int) -> list[dict]:
        return falsify(
            ["two_link"], tmp_path, kinds=("uniform",), agents=("periodic:1", "periodic:2"),
            episodes_per=episodes, steps=1, chunk=1, tightening="lipschitz", backend="serial",
            seed_stride=stride,
        )  # fmt: skip

    rows = run(5, 2)
    assert [(r["agent"], r["first_seed"], r["episodes"]) for r in rows] == [
        ("periodic:1", 0, 2),
        ("periodic:2", 5, 2),
    ]
    seeds = sorted(json.loads(p.read_text())["cell"]["seeds"] for p in (tmp_path / "cells").glob("*.json"))
    assert seeds == [[0, 1], [1, 2], [5, 6], [6, 7]]
    assert [r["first_seed"] for r in run(0, 1)] == [0, 0]  # the default: the same seeds (read back)
    assert len(list((tmp_path / "cells").glob("*.json"))) == 5
    with pytest.raises(ValueError, match="seed_stride must be an integer >= 0"):
        run(-1, 1)
