"""The self-trigger benchmark on a tiny case: the counts against periodic NMPC."""

from __future__ import annotations

import json

import pytest

from benchmarks import self_trigger


def test_benchmark_counts_measurements_and_solves():
    agents = ["every:1", "every:2", "self:tube,0.5,1", "cost:1,0.01"]
    rows, holds = self_trigger.benchmark("two_link", agents, [11], steps=20, bound=0.01, horizon=5, tail=5)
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


def test_main_writes_outputs(tmp_path):
    argv = ["--steps", "10", "--seeds", "1", "--horizon", "5", "--agents", "every:1", "every:3", "--out"]
    assert self_trigger.main([*argv, str(tmp_path)]) == 0
    data = json.loads((tmp_path / "self_trigger.json").read_text())
    assert [r["agent"] for r in data["rows"]] == ["every:1", "every:3"]
    assert (tmp_path / "self_trigger.md").exists()
