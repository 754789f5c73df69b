"""The self-trigger benchmark on a tiny case: the counts against periodic NMPC."""

from __future__ import annotations

import json

import pytest

from benchmarks import self_trigger
from benchmarks.self_trigger_report import dominates
from benchmarks.self_trigger_scenario import Scenario, canonical, check_agent


def test_benchmark_counts_measurements_and_solves():
    agents = ["every:1", "every:2", "self:tube,0.5,1", "cost:1,0.01"]
    scenario = Scenario("two_link", steps=20, horizon=5, tightening="lipschitz")
    rows, holds = self_trigger.benchmark(scenario, agents, [11], tail=5)
    by = {r["agent"]: r for r in rows}
    assert by["every:1"]["measurements_saved_pct"] == 0 and by["every:1"]["ultimate_bound_ratio"] == 1
    # one measurement per decision; a failed solve (N = 5, far from the goal) ends its hold after one step
    decisions = len(holds["every:2"])
    assert by["every:2"]["measurements_saved_pct"] == pytest.approx(100 * (1 - decisions / 20))
    assert decisions >= 10
    # a failed solve is retried at the same measurement: solves >= measurements
    assert 0 < by["every:2"]["solves_saved_pct"] <= by["every:2"]["measurements_saved_pct"]
    assert by["cost:1,0.01"]["measurements_saved_pct"] == 0  # event-triggered agents measure every step
    # at N = 5 the first solves fail far from the goal and the recovery leaves X for a few steps (every
    # agent alike); the certified holds add none
    assert by["self:tube,0.5,1"]["violations"] <= by["every:1"]["violations"]
    assert sum(holds["every:2"]) == 20 and set(holds["every:2"]) <= {1, 2}
    assert sum(holds["self:tube,0.5,1"]) == 20
    assert {r["family"] for r in rows} == {"fixed", "self", "event"}


def test_ball_agent_on_the_reach_task():
    scenario = Scenario("two_link", task="reach", steps=15, horizon=5, tightening="lipschitz")
    rows, holds = self_trigger.benchmark(scenario, ["every:2", "ball:3,0.9"], [3], tail=5)
    by = {r["agent"]: r for r in rows}
    assert by["ball:3,0.9"]["family"] == "self" and by["ball:3,0.9"]["task"] == "reach"
    assert sum(holds["ball:3,0.9"]) == 15
    assert by["ball:3,0.9"]["violations"] <= by["every:1"]["violations"]


def test_ball_spec_and_dominance():
    from agents.specs import parse_agent_spec

    assert parse_agent_spec(canonical("ball:3")).values == (3.0, 3.0, 0.0)
    assert parse_agent_spec(canonical("ball:3.2,0.9")).values == (3.0, 3.2, 0.9)
    for bad in ("ball:", "ball:0", "ball:x", "ball:3,-1", "ball:1,2,3"):
        with pytest.raises(ValueError, match="self:ball"):
            check_agent(bad)
    a = {"measurements_saved_pct": 55.0, "ultimate_bound_ratio": 1.5, "cost_ratio": 1.001}
    b = {"measurements_saved_pct": 50.0, "ultimate_bound_ratio": 1.5, "cost_ratio": 1.001}
    assert dominates(a, b) and not dominates(b, a)
    assert not dominates(a, a)
    assert not dominates({**a, "cost_ratio": 1.01}, b)


def test_main_writes_outputs(tmp_path):
    argv = ["--steps", "10", "--seeds", "1", "--horizon", "5", "--tightening", "lipschitz"]
    argv += ["--agents", "every:1", "every:3", "--out"]
    assert self_trigger.main([*argv, str(tmp_path)]) == 0
    data = json.loads((tmp_path / "self_trigger.json").read_text())
    assert [r["agent"] for r in data["rows"]] == ["every:1", "every:3"]
    assert (tmp_path / "self_trigger.md").exists()
    assert "every:3 dominated by" in (tmp_path / "self_trigger.md").read_text()
