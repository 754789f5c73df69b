"""The self-trigger benchmark on a tiny case: the counts against periodic NMPC."""

from __future__ import annotations

import json

import pytest

from benchmarks import self_trigger, self_trigger_scenario
from benchmarks.self_trigger_report import dominates, figures, learned_summary, short_name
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


def test_track_task_runs_every_agent_on_the_moving_terminal_set():
    scenario = Scenario("two_link", task="track", steps=12, horizon=5, tightening="lipschitz")
    assert scenario.env_id(True) == "etmpc_gym/ManipulatorReachSelfTrigger-v0"
    agents = ["every:2", "self:tube,0.5,0.3", "self:cost,0.9,0.12", "cost:1,0.01"]
    rows, holds = self_trigger.benchmark(scenario, agents, [4], tail=5)
    by = {r["agent"]: r for r in rows}
    assert {by[a]["task"] for a in agents} == {"track"}
    for agent in agents[:3]:
        assert sum(holds[agent]) == 12
    assert by["self:tube,0.5,0.3"]["measurements_saved_pct"] > 0  # it holds (was refused while tracking)
    assert by["self:tube,0.5,0.3"]["violations"] == by["self:cost,0.9,0.12"]["violations"] == 0
    env, _, self_triggered = self_trigger_scenario.build(scenario, "cost:1,0.01")
    assert not self_triggered and env.unwrapped.track_terminal == "moving"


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


def test_learned_self_triggers_train_as_sweep_cells_and_a_rerun_trains_nothing(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    scenario = Scenario("two_link", steps=10, horizon=5, tightening="lipschitz")
    [spec] = self_trigger.train_learned(scenario, 64, [3], tmp_path)
    run = tmp_path / "ppo_two_link_fixed_seed3"
    assert spec == f"learned:{(run / 'best').resolve()}" or spec == f"learned:{(run / 'final').resolve()}"
    meta = json.loads((run / "metadata.json").read_text())
    assert meta["seed"] == 3 and meta["env_id"] == scenario.env_id(True)
    assert "trained in" in capsys.readouterr().out
    model = run / "final" / "model.zip"
    stamp = model.stat().st_mtime_ns
    assert self_trigger.train_learned(scenario, 64, [3], tmp_path) == [spec]
    printed = capsys.readouterr().out
    assert "reusing 1 of 1 cells" in printed and "reused" in printed and model.stat().st_mtime_ns == stamp
    # the record names what was trained: other steps are another model, trained again
    record = json.loads((run / self_trigger.TRAINING_RECORD).read_text())
    assert record == self_trigger.learned_cells(scenario, 64, [3], tmp_path)[0]
    assert self_trigger.learned_cells(scenario, 65, [3], tmp_path)[0] != record
    rows, holds = self_trigger.benchmark(scenario, ["every:2", spec], [11], tail=5, out=tmp_path / "eval")
    assert {r["agent"]: r["family"] for r in rows}[spec] == "learned"
    [summary] = learned_summary(rows)
    assert summary["measurements_saved_pct_range"] == (rows[-1]["measurements_saved_pct"],) * 2
    figures([*rows, summary], holds, tmp_path)
    assert (tmp_path / "frontier.png").exists() and short_name(spec) == "ppo_two_link_fixed_seed3"
    # the episodes are cells too: a rerun with the same agents runs none
    capsys.readouterr()
    assert self_trigger.benchmark(scenario, ["every:2", spec], [11], tail=5, out=tmp_path / "eval")[0] == rows
    assert "reusing 3 of 3 cells" in capsys.readouterr().out


def test_learned_cells_refuse_bad_arguments(tmp_path):
    scenario = Scenario("two_link")
    with pytest.raises(ValueError, match="timesteps must be an integer >= 1"):
        self_trigger.learned_cells(scenario, 0, [0], tmp_path)
    with pytest.raises(ValueError, match="seeds must be one or more integers >= 0"):
        self_trigger.learned_cells(scenario, 64, [], tmp_path)
    with pytest.raises(ValueError, match="seeds must be one or more integers >= 0"):
        self_trigger.learned_cells(scenario, 64, [-1], tmp_path)
    with pytest.raises(ValueError, match="penalty must be finite"):
        self_trigger.learned_cells(scenario, 64, [0], tmp_path, penalty=float("nan"))
    assert [c["seed"] for c in self_trigger.learned_cells(scenario, 64, [0, 1, 0], tmp_path)] == [0, 1]
    with pytest.raises(SystemExit):
        self_trigger.main(["--workers", "0", "--out", str(tmp_path)])


def test_self_triggered_agents_run_on_the_v2_tracking_task(tmp_path):
    """The certified self-triggers were n/a on the bench's tracking tasks; they now run there."""
    import dataclasses

    from benchmarks import bench

    (track,) = [t for t in bench.BENCH_V2_QUICK.tasks if "/track/" in t.name]
    taskset = dataclasses.replace(
        bench.BENCH_V2_QUICK, name="test-v2-track", tasks=(track,), seeds=(0,), steps=8
    )
    agents = ["self:tube,0.5,0.3", "self:cost,0.9,0.12", "every:2"]
    doc = bench.bench(agents, taskset, tmp_path / "bench", backend="serial")
    for agent in agents:
        result = doc["agents"][agent]["tasks"][track.name]
        assert result["status"] == "ok", (agent, result.get("reason"))
        assert result["measurements_saved_pct"]["mean"] > 0
        assert result["violations"] == 0


def test_goal_box_reaches_within_a_smaller_box_and_keeps_earlier_cell_keys():
    import dataclasses

    plain = Scenario("ur5", task="reach")
    assert plain.key() == {k: v for k, v in dataclasses.asdict(plain).items() if k != "goal_box"}
    boxed = Scenario("ur5", task="reach", goal_box=0.25)
    assert boxed.key()["goal_box"] == 0.25 and Scenario(**boxed.key()) == boxed
    assert boxed.env_kwargs()["spread"] == boxed.env_kwargs()["reach"] == 0.25
    assert "spread" not in plain.env_kwargs()
    with pytest.raises(ValueError, match="goal_box applies to task='reach' only"):
        Scenario("ur5", task="fixed", goal_box=0.25)
    for bad in (0.0, -1.0, float("inf"), "0.25"):
        with pytest.raises(ValueError, match="goal_box must be None or a finite number > 0"):
            Scenario("ur5", task="reach", goal_box=bad)
