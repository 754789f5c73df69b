"""The versioned benchmark: task set and hash, user agents, refusals (exit 2), score, schema, comparison."""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import bench
from benchmarks.cli import main as cli

README = Path(__file__).resolve().parents[2] / "README.md"
#: A tiny task set for the tests: the 2-link arm's fixed and reach tasks, 2 seeds, 12 steps.
MINI = dataclasses.replace(
    bench.BENCH_QUICK,
    name="test-mini",
    tasks=bench.BENCH_QUICK.tasks[:2],
    steps=12,
)

AGENT_MODULE = '''
class EveryThird:
    """Recompute every third step (a user trigger with a reset and SB3's predict)."""

    def __init__(self, env):
        self.k = 0

    def reset(self):
        self.k = 0

    def predict(self, obs, deterministic=True):
        self.k += 1
        return int(self.k % 3 == 1), None


def make(env):
    return EveryThird(env)


def no_predict(env):
    return object()


def refuses(env):
    if "goal" in env.unwrapped.obs_slices:
        raise ValueError("fixed tasks only")
    return EveryThird(env)


NOT_CALLABLE = 3
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch) -> str:
    """A module of user agents importable by name (also in the spawned workers)."""
    folder = tmp_path / "user"
    folder.mkdir()
    name = f"user_triggers_{abs(hash(str(tmp_path))) % 10**8}"
    (folder / f"{name}.py").write_text(AGENT_MODULE)
    monkeypatch.syspath_prepend(str(folder))
    yield name
    sys.modules.pop(name, None)


def test_v0_is_pinned_and_complete() -> None:
    v0 = bench.BENCH_V0
    # Changing any parameter (a task, a seed, the length, an NMPC setting or default, the tolerances,
    # the score) changes the hash: make a new version then, and pin its hash here.
    assert v0.name == "etmpc-bench-v0"
    assert v0.content_hash() == "46a7296cac572174"
    kinds = {t.name.split("/")[1] for t in v0.tasks}
    assert kinds == {"fixed", "reach", "track"}
    assert {t.disturbance for t in v0.tasks} == {"uniform", "impulse"}
    assert any(dict(t.options).get("goal_period") for t in v0.tasks)
    assert len({t.name for t in v0.tasks}) == len(v0.tasks)
    changed = dataclasses.replace(v0, steps=151)
    assert changed.content_hash() != v0.content_hash()
    changed = dataclasses.replace(v0, mpc=bench._mpc_fields(horizon=20, tol=1e-7))
    assert changed.content_hash() != v0.content_hash()
    text = v0.describe()
    assert v0.content_hash() in text and "horizon=20" in text and "rate=0.03" in text


def test_a_task_set_fixes_every_nmpc_setting_but_the_solver_implementation_choices() -> None:
    from benchmarks.bench.tasks import HOW_NOT_WHAT, TUBE_ONLY, TUBE_PINNED_AS
    from etmpc_gym.mpc.settings import MPCSettings

    fields = {f.name for f in dataclasses.fields(MPCSettings) if f.init}
    # a new MPCSettings field changes every hash unless it is listed as changing how, not what, is solved,
    # or as a knob of the feedback tube, which acts only with that tightening (v1 runs the Lipschitz one)
    assert bench.BENCH_V1.settings().tightening != "feedback"
    assert {name for name, _ in bench.BENCH_V1.mpc} == fields - set(HOW_NOT_WHAT) - set(TUBE_ONLY)
    assert set(TUBE_ONLY) <= fields and set(TUBE_PINNED_AS) <= fields
    assert set(HOW_NOT_WHAT) <= fields
    assert bench.BENCH_V1.settings().linearisation == MPCSettings().linearisation  # run at the default


def test_v1_is_pinned_and_differs_from_v0_only_in_the_impulses_assumed_bound(capsys) -> None:
    v0, v1 = bench.BENCH_V0, bench.BENCH_V1
    assert v1.name == "etmpc-bench-v1" and v1.name == bench.DEFAULT_TASK_SET
    assert v1.content_hash() == "abd16d9212121bf5"
    assert v1.content_hash() != v0.content_hash()
    uniform = {t.name: t for t in v1.tasks if t.disturbance == "uniform"}
    impulses = [t for t in v1.tasks if t.disturbance == "impulse"]
    assert len(impulses) == len(uniform) == 6
    small = {t.disturbance_bound for t in uniform.values()}
    assert small == {0.01}
    for task in impulses:
        # the kick stays large, the bound the NMPC is designed for is the suite's continuous one
        assert task.disturbance_bound == 2.0 and task.assumed_bound == task.controller_bound == 0.01
        assert v0.task(task.name).controller_bound == 2.0
    for name, task in uniform.items():
        assert task == v0.task(name)  # the uniform tasks are v0's (and share its cells)
    assert "NMPC assumes 0.01" in v1.describe()
    assert cli(["bench", "--task-set", "etmpc-bench-v0", "--list"]) == 0
    assert v0.content_hash() in capsys.readouterr().out


def _largest_kick_needed(env) -> float:
    """The smallest kick that leaves Phi = {V <= alpha} from the goal in the least sensitive direction."""
    terminal = env.unwrapped.mpc.terminal
    nv = env.unwrapped.torque_env.robot.nv
    p_vv = np.asarray(terminal.P)[nv:, nv:]
    return float(np.sqrt(terminal.alpha / np.linalg.eigvalsh(p_vv)[0]))


def test_impulses_push_the_two_link_arm_out_of_the_terminal_set() -> None:
    task = bench.BENCH_V0.task("two_link/fixed/impulse")
    env = bench.make_env(task, bench.BENCH_V0)
    assert task.disturbance_bound > _largest_kick_needed(env)
    env.close()


def test_v1_kicks_leave_phi_and_periodic_nmpc_recovers() -> None:
    task = bench.BENCH_V1.task("two_link/fixed/impulse")
    env = bench.make_env(task, bench.BENCH_V1)
    inner = env.unwrapped
    assert inner.mpc.settings.disturbance_bound == 0.01  # the design bound
    assert inner.torque_env.disturbance.bound == 2.0 > _largest_kick_needed(env)  # the plant's kicks
    env.reset(seed=0)
    in_phi, kicks = [], []
    for k in range(bench.BENCH_V1.steps):
        obs, _, terminated, truncated, info = env.step(1)
        in_phi.append(bool(obs[inner.obs_slices["in_terminal_set"]]))
        if np.linalg.norm(info["disturbance"]) > 1.0:
            kicks.append(k)
        assert not terminated and not info["solve_failed"]
    env.close()
    from_inside = [k for k in kicks if k > 0 and in_phi[k - 1]]
    assert from_inside, "no kick hit the arm at rest in Phi"
    for k in from_inside:
        assert not in_phi[k]  # the kick leaves Phi ...
        back = next((j for j in range(k + 1, len(in_phi)) if in_phi[j]), None)
        assert back is not None and back - k <= 5  # ... and periodic NMPC brings it back (1-2 steps)
    assert in_phi[-1] or kicks[-1] > len(in_phi) - 5


def test_a_user_agent_from_a_module_path_runs(user_module, tmp_path) -> None:
    agents = [f"{user_module}:make", f"{user_module}:refuses", "cost:2,0.1@feedback+dual"]
    doc = bench.bench(agents, MINI, tmp_path / "out", workers=2)
    bench.validate_results(doc)
    card = doc["agents"][f"{user_module}:make"]
    fixed, reach = (card["tasks"][t.name] for t in MINI.tasks)
    assert fixed["status"] == reach["status"] == "ok"
    # every third step from the first: 4 of 12 solves (forced solves aside), a third of periodic's
    assert [e["solves"] for e in fixed["episodes"]] == [4, 4]
    assert fixed["solves_saved_pct"]["mean"] == pytest.approx(100 * 8 / 12)
    assert doc["agents"]["periodic:1"]["overall"]["score"]["mean"] == 0.0
    # n/a: a factory that refuses a task counts 0 there
    refuses = doc["agents"][f"{user_module}:refuses"]
    assert refuses["tasks"][MINI.tasks[1].name] == {"status": "n/a", "reason": "fixed tasks only"}
    assert refuses["overall"]["applicable"] == 1
    fixed_score = refuses["tasks"][MINI.tasks[0].name]["score"]["mean"]
    assert refuses["overall"]["score"]["mean"] == pytest.approx(fixed_score / 2)
    # the cost check runs on the goal-conditioned task too (its candidate on the task's reference)
    cost = doc["agents"]["cost:2,0.1@feedback+dual"]
    assert cost["tasks"][MINI.tasks[1].name]["status"] == "ok" and cost["overall"]["applicable"] == 2
    # resumable: a rerun reuses every cell (the files are not rewritten)
    cells = sorted((tmp_path / "out" / "cells").glob("*.json"))
    stamps = [p.stat().st_mtime_ns for p in cells]
    bench.bench(agents, MINI, tmp_path / "out", workers=2)
    assert [p.stat().st_mtime_ns for p in cells] == stamps


@pytest.mark.parametrize(
    ("suffix", "message"),
    [
        ("no_such_module_xyz:make", "cannot import module 'no_such_module_xyz'"),
        ("{m}:missing", "has no attribute 'missing'"),
        ("{m}:NOT_CALLABLE", "'NOT_CALLABLE' is a int, not a callable"),
        ("{m}:no_predict", "the factory returned a object without a predict(obs) method"),
        ("not a path!", "neither a built-in spec"),
        ("et:1.5", "sigma must be in (0, 1)"),
    ],
)
def test_bad_agents_are_refused_before_any_work(user_module, tmp_path, capsys, suffix, message) -> None:
    out = tmp_path / "out"
    code = cli(["bench", "--quick", "--agent", suffix.format(m=user_module), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert not (out / "cells").exists()  # no cell ran


def _fake_doc(scores: dict[str, list[list[float]]], taskset: bench.TaskSet = MINI) -> dict:
    """A results document whose agents have the given per-task, per-seed episode rows."""
    baseline = {
        t.name: [
            {
                "seed": s,
                "steps": 12,
                "solves": 12,
                "cost": 1.0,
                "ultimate_bound": 0.01,
                "violations": 0,
                "solve_failures": 0,
                "solve_time_mean": 1e-3,
                "check_time_mean": 1e-4,
            }
            for s in taskset.seeds
        ]
        for t in taskset.tasks
    }
    cards = {}
    for agent, per_task in scores.items():
        cells = {}
        for task, solves in zip(taskset.tasks, per_task, strict=True):
            rows = [dict(b, solves=n) for b, n in zip(baseline[task.name], solves, strict=True)]
            cells[task.name] = {"status": "ok", "episodes": rows}
        cards[agent] = bench.scorecard(taskset, baseline, cells)
    return bench.results_document(taskset, cards)


def test_the_schema_round_trips(tmp_path) -> None:
    doc = _fake_doc({"a": [[6, 3], [12, 9]]})
    path = tmp_path / "bench.json"
    path.write_text(json.dumps(doc))
    assert bench.load_results(path) == doc
    assert doc["schema"] == bench.RESULTS_SCHEMA and doc["benchmark"]["hash"] == MINI.content_hash()
    broken = copy.deepcopy(doc)
    broken["schema"] = "etmpc-bench-results/0"
    with pytest.raises(ValueError, match="not an etmpc-bench-results/1 document"):
        bench.validate_results(broken)
    broken = copy.deepcopy(doc)
    del broken["agents"]["a"]["tasks"][MINI.tasks[1].name]
    with pytest.raises(ValueError, match=re.escape(f"missing field agents.a.tasks.{MINI.tasks[1].name}")):
        bench.validate_results(broken)
    broken = copy.deepcopy(doc)
    broken["agents"]["a"]["tasks"][MINI.tasks[0].name]["episodes"].pop()
    with pytest.raises(ValueError, match="do not cover the seeds"):
        bench.validate_results(broken)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="is not JSON"):
        bench.load_results(path)


def test_the_score_rewards_saving_only_at_equal_quality() -> None:
    tol = bench.QualityTolerance(1.01, 1.2)
    base = {
        "seed": 0,
        "steps": 100,
        "solves": 100,
        "cost": 2.0,
        "ultimate_bound": 0.01,
        "violations": 0,
        "solve_failures": 0,
        "solve_time_mean": 0.0,
        "check_time_mean": 0.0,
    }
    same = bench.score_episode(dict(base, solves=20, cost=2.01), base, tol)
    assert same["quality_ok"] and same["score"] == pytest.approx(80.0)
    dearer = bench.score_episode(dict(base, solves=20, cost=2.03), base, tol)
    assert not dearer["quality_ok"] and dearer["score"] == pytest.approx(-20.0)
    looser = bench.score_episode(dict(base, solves=20, ultimate_bound=0.013), base, tol)
    assert looser["score"] == pytest.approx(-20.0)
    violating = bench.score_episode(dict(base, solves=20, violations=1), base, tol)
    assert violating["score"] == pytest.approx(-20.0) and violating["extra_violations"] == 1
    short = bench.score_episode(dict(base, steps=50, solves=10, cost=1.0), base, tol)
    assert short["solves_saved_pct"] == pytest.approx(80.0) and not short["quality_ok"]
    assert short["failures"] == 1
    # every episode at periodic quality outranks every other one
    assert bench.score_episode(dict(base, solves=99), base, tol)["score"] > dearer["score"]


def test_sign_flip_test_and_bootstrap() -> None:
    assert bench.sign_flip_p(np.ones(5)) == pytest.approx(2 / 32)
    assert bench.sign_flip_p(np.zeros(5)) == 1.0
    assert bench.sign_flip_p(np.array([1.0, -1.0, 2.0, -2.0])) == 1.0
    assert bench.sign_flip_p(np.full(40, 0.5) + np.linspace(-0.1, 0.1, 40)) < 1e-3
    low, high = bench.bootstrap_ci(np.array([1.0, 2.0, 3.0, 4.0]))
    assert 1.0 <= low < 2.5 < high <= 4.0


def test_compare_two_results_files(tmp_path, capsys) -> None:
    a = _fake_doc({"mine": [[6, 6], [6, 6]]})
    b = _fake_doc({"mine": [[3, 3], [3, 3]]})
    rows = bench.compare_results(a, b)
    overall = rows[-1]
    assert overall["task"] == "overall" and overall["pairs"] == 4
    assert overall["difference"] == pytest.approx(25.0) and overall["p_value"] == pytest.approx(2 / 16)
    assert not overall["significant"]  # 4 pairs cannot reach p < 0.05
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert cli(["bench", "--compare", str(pa), str(pb)]) == 0
    assert "+25.0" in capsys.readouterr().out
    other = _fake_doc({"mine": [[6, 6]]}, dataclasses.replace(MINI, tasks=MINI.tasks[:1]))
    pb.write_text(json.dumps(other))
    assert cli(["bench", "--compare", str(pa), str(pb)]) == 2
    assert "different benchmarks" in capsys.readouterr().err


def test_the_readme_plugging_example_runs(tmp_path, monkeypatch) -> None:
    text = README.read_text()
    section = text[text.index("## Benchmark") :]
    module = re.search(r"```python\n# (\w+)\.py.*?\n(.*?)```", section, flags=re.DOTALL)
    assert module is not None, "the Benchmark section has no '# NAME.py' Python block"
    name, code = module.group(1), module.group(0).split("\n", 1)[1].rsplit("```", 1)[0]
    assert len(code.strip().splitlines()) <= 12
    monkeypatch.chdir(tmp_path)
    (tmp_path / f"{name}.py").write_text(code)
    monkeypatch.syspath_prepend(str(tmp_path))
    command = re.search(rf"etmpc bench --agent ({name}:\w+)", section)
    assert command is not None
    doc = bench.bench([command.group(1)], MINI, tmp_path / "out", backend="serial")
    assert doc["agents"][command.group(1)]["overall"]["applicable"] == len(MINI.tasks)
    sys.modules.pop(name, None)


def test_a_partial_run_is_a_set_of_its_own(tmp_path, capsys) -> None:
    part = bench.subset(bench.BENCH_V0, ["two_link/fixed"])
    assert [t.name for t in part.tasks] == ["two_link/fixed/uniform", "two_link/fixed/impulse"]
    assert part.name == "etmpc-bench-v0[two_link/fixed]"
    assert part.content_hash() != bench.BENCH_V0.content_hash()
    # sets that share a task share its cells: the cell does not carry the set's name
    assert (
        bench._cells(part, [bench.BenchAgent("et:0.5", False)])[0]
        == bench._cells(bench.BENCH_V0, [bench.BenchAgent("et:0.5", False)])[0]
    )
    code = cli(["bench", "--only", "panda", "--out", str(tmp_path / "out")])
    assert code == 2 and "--only panda matches no task of etmpc-bench-v1" in capsys.readouterr().err


def test_the_docs_list_every_task_set_with_its_hash() -> None:
    text = (README.parent / "docs" / "benchmark.md").read_text()
    for name, taskset in bench.TASK_SETS.items():
        assert f"| `{name}`" in text and f"`{taskset.content_hash()}`" in text, name


def test_v2_is_pinned_and_runs_the_self_designing_tube_on_three_arms() -> None:
    v2 = bench.BENCH_V2
    assert v2.name == "etmpc-bench-v2" and v2.content_hash() == "ea2ce3a3bf4e57bb"
    settings = v2.settings()
    assert (
        settings.tightening == "feedback" and settings.feedback_input_fraction is None
    )  # nothing hand-tuned
    assert {t.robot for t in v2.tasks} == {"two_link", "ur5", "panda"}
    assert {t.name.split("/")[1] for t in v2.tasks} == {"fixed", "reach", "track"}
    # Panda at its own bound (0.003, also the bound its impulses' NMPC assumes), from halfway to the goal
    panda = [t for t in v2.tasks if t.robot == "panda"]
    assert {t.controller_bound for t in panda} == {0.003} and len(panda) == 9
    assert all(dict(t.options).get("start_fraction") == 0.5 for t in panda if "/fixed/" in t.name)
    assert {t.controller_bound for t in v2.tasks if t.robot != "panda"} == {0.01}
    assert {t.disturbance for t in v2.tasks} == {"uniform", "impulse", "adversarial"}
    assert len(v2.tasks) == 27 and len(v2.seeds) == 20 and v2.steps == 200
    assert v2.tube_fallback == "lipschitz" and v2.parameters()["statistics"] == bench.tasks.STATISTICS_DOC
    for old in (bench.BENCH_V0, bench.BENCH_V1, bench.BENCH_QUICK):  # the older sets carry none of it
        assert not {"tube_fallback", "time_models", "statistics"} & set(old.parameters())
    assert (
        bench.QUICK_OF[v2.name] == bench.BENCH_V2_QUICK
        and bench.BENCH_V2_QUICK.content_hash() != v2.content_hash()
    )
    assert "labelled uncertified" in v2.describe()
    assert bench.self_trigger_id("etmpc_gym/UR5ReachTrigger-v0") == "etmpc_gym/UR5ReachSelfTrigger-v0"
    with pytest.raises(ValueError, match="no self-triggered twin"):
        bench.self_trigger_id("etmpc_gym/UR5-v0")


#: One v2 task, one seed, 8 steps: the design probe and the cells on it.
V2_MINI = dataclasses.replace(
    bench.BENCH_V2_QUICK, name="test-v2-mini", tasks=bench.BENCH_V2_QUICK.tasks[:1], seeds=(0,), steps=8
)


def test_a_v2_task_records_its_design_and_falls_back_where_the_tube_raises(tmp_path, monkeypatch) -> None:
    doc = bench.bench(["every:2"], V2_MINI, tmp_path / "tube", backend="serial")
    (name,) = [t.name for t in V2_MINI.tasks]
    design = doc["agents"]["periodic:1"]["tasks"][name]["design"]
    assert design["tightening"] == "feedback" and design["certificate"] in ("falsified", "certified")
    assert design["covers"] and design["robust_bound"] > 0.01 and "fallback" not in design
    every = doc["agents"]["every:2"]["tasks"][name]
    assert every["measurements_saved_pct"]["mean"] == 50.0 and every["design"] == design  # on the twin
    assert "| feedback |" in bench.markdown(doc)
    # a tube that does not design (as on Panda): the task says why and runs the Lipschitz tightening
    import benchmarks.bench.cells as cells

    real = cells.make_env

    def no_tube(task, taskset, settings=None, **options):
        if (taskset.settings() if settings is None else settings).tightening == "feedback":
            raise ValueError("no ancillary feedback contracts: the search screened 3 points")
        return real(task, taskset, settings, **options)

    monkeypatch.setattr(cells, "make_env", no_tube)
    doc = bench.bench(["every:2"], V2_MINI, tmp_path / "fallback", backend="serial")
    for agent in ("periodic:1", "every:2"):
        design = doc["agents"][agent]["tasks"][name]["design"]
        assert design["tightening"] == "lipschitz" and design["certificate"] == "uncertified"
        assert not design["covers"] and "no ancillary feedback contracts" in design["fallback"]
    assert "uncertified" in bench.markdown(doc) and "the feedback tube's design raised" in bench.markdown(doc)
