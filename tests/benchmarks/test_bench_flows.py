"""The documented flows of `etmpc bench`: comparing two triggers, one bench.json per folder, cells keyed by
what runs, and the names of trained models."""

from __future__ import annotations

import dataclasses
import json
import sys

import pytest

from benchmarks import bench
from benchmarks.bench import run as bench_run
from benchmarks.cli import main as cli
from tests.benchmarks.test_bench import MINI, _fake_doc

ONE_TASK = dataclasses.replace(MINI, name="test-one", tasks=MINI.tasks[:1], steps=6)

TRIGGER = """
class Every:
    def __init__(self, env, k):
        self.k, self.t = k, 0

    def reset(self):
        self.t = 0

    def predict(self, obs, deterministic=True):
        self.t += 1
        return int(self.t % self.k == 1 or self.k == 1), None


def make(env):
    return Every(env, K)
"""


@pytest.fixture
def trigger_module(tmp_path, monkeypatch):
    """A user trigger module (recompute every K-th step) and a function that rewrites its K."""
    folder = tmp_path / "user"
    folder.mkdir()
    name = f"flow_trigger_{abs(hash(str(tmp_path))) % 10**8}"
    path = folder / f"{name}.py"

    def write(k: int) -> None:
        path.write_text(f"K = {k}\n" + TRIGGER)
        sys.modules.pop(name, None)

    write(3)
    monkeypatch.syspath_prepend(str(folder))
    yield name, write
    sys.modules.pop(name, None)


# -- comparing two results files ---------------------------------------------------------------------------
def test_compare_pairs_the_agents_of_two_folders_whose_names_differ(tmp_path, capsys) -> None:
    a = _fake_doc({"periodic:1": [[12, 12], [12, 12]], "mine:make": [[6, 6], [6, 6]]})
    b = _fake_doc({"periodic:1": [[12, 12], [12, 12]], "yours:make": [[3, 3], [3, 3]]})
    pairs, only_a, only_b = bench.pair_agents(a, b)
    assert pairs == [("periodic:1", "periodic:1"), ("mine:make", "yours:make")]
    assert only_a == only_b == []
    rows = bench.compare_results(a, b)
    overall = [r for r in rows if r["task"] == "overall" and r["agent_b"] == "yours:make"]
    assert len(overall) == 1 and overall[0]["difference"] == pytest.approx(25.0)
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert cli(["bench", "--compare", str(pa), str(pb)]) == 0
    out = capsys.readouterr().out
    # both agents' own rows, each from its file
    assert "| A | `mine:make` |" in out and "| B | `yours:make` |" in out
    assert "`mine:make` | `yours:make` | overall" in out


def test_compare_says_which_agents_it_could_not_pair(tmp_path, capsys) -> None:
    a = _fake_doc({"periodic:1": [[12, 12], [12, 12]]})
    b = _fake_doc({"periodic:1": [[12, 12], [12, 12]], "yours:make": [[3, 3], [3, 3]]})
    pairs, only_a, only_b = bench.pair_agents(a, b)
    assert pairs == [("periodic:1", "periodic:1")] and only_b == ["yours:make"]
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert cli(["bench", "--compare", str(pa), str(pb)]) == 0
    assert "Not compared (only in B" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra",
    [["--agent", "et:0.5"], ["--quick"], ["--out", "x"], ["--task-set", bench.DEFAULT_TASK_SET]],
)
def test_run_options_beside_compare_are_an_error(tmp_path, capsys, extra) -> None:
    doc = _fake_doc({"periodic:1": [[12, 12], [12, 12]]})
    path = tmp_path / "a.json"
    path.write_text(json.dumps(doc))
    assert cli(["bench", "--compare", str(path), str(path), *extra]) == 2
    err = capsys.readouterr().err
    assert f"{extra[0]} cannot go with --compare" in err and len(err.strip().splitlines()) == 1, err


# -- one bench.json per folder -----------------------------------------------------------------------------
def test_merge_keeps_the_rows_of_earlier_agents_of_the_same_benchmark(tmp_path) -> None:
    first = _fake_doc({"periodic:1": [[12, 12], [12, 12]], "mine:make": [[6, 6], [6, 6]]})
    second = _fake_doc({"periodic:1": [[12, 12], [12, 12]], "yours:make": [[3, 3], [3, 3]]})
    path = tmp_path / "bench.json"
    assert bench.merge_results(path, second) == (second, [], None)  # nothing there yet
    path.write_text(json.dumps(first))
    merged, kept, note = bench.merge_results(path, second)
    assert kept == ["mine:make"] and note is None
    assert set(merged["agents"]) == {"periodic:1", "mine:make", "yours:make"}
    bench.validate_results(merged)
    other = _fake_doc({"x:y": [[6, 6]]}, dataclasses.replace(MINI, tasks=MINI.tasks[:1]))
    path.write_text(json.dumps(other))
    merged, kept, note = bench.merge_results(path, second)
    assert merged == second and kept == [] and "replaced" in note
    path.write_text('{"schema": ')
    merged, kept, note = bench.merge_results(path, second)
    assert merged == second and "replaced" in note


def test_a_second_agent_benched_into_a_folder_keeps_the_first_ones_row(
    tmp_path, monkeypatch, capsys, trigger_module
) -> None:
    name, _ = trigger_module
    monkeypatch.setitem(bench_run.QUICK_OF, bench.DEFAULT_TASK_SET, ONE_TASK)
    out = tmp_path / "out"
    common = ["bench", "--quick", "--backend", "serial", "--out", str(out)]
    assert cli([*common, "--agent", f"{name}:make"]) == 0
    assert cli([*common, "--agent", "periodic:2"]) == 0
    assert "kept the rows of" in capsys.readouterr().out
    doc = bench.load_results(out / "bench.json")
    assert set(doc["agents"]) == {"periodic:1", f"{name}:make", "periodic:2"}
    assert f"`{name}:make`" in (out / "bench.md").read_text()


# -- cells keyed by what runs ------------------------------------------------------------------------------
def test_editing_a_factory_module_reruns_its_cells(tmp_path, capsys, trigger_module) -> None:
    name, write = trigger_module
    agent = f"{name}:make"
    out = tmp_path / "out"
    first = bench.bench([agent], ONE_TASK, out, backend="serial")
    solves = first["agents"][agent]["tasks"][ONE_TASK.tasks[0].name]["solves_saved_pct"]["mean"]
    capsys.readouterr()
    again = bench.bench([agent], ONE_TASK, out, backend="serial")
    assert "reusing 2 of 2 cells" in capsys.readouterr().out
    assert again["agents"][agent] == first["agents"][agent]
    write(1)  # every step now: the old cells no longer describe what runs
    edited = bench.bench([agent], ONE_TASK, out, backend="serial")
    assert "reusing 1 of 2 cells" in capsys.readouterr().out  # the baseline only
    card = edited["agents"][agent]["tasks"][ONE_TASK.tasks[0].name]
    assert card["solves_saved_pct"]["mean"] == pytest.approx(0.0) != pytest.approx(solves)


def test_module_fingerprint_follows_the_source_on_disk(tmp_path, trigger_module) -> None:
    name, write = trigger_module
    before = bench.BenchAgent(f"{name}:make", True).source_fingerprint()
    write(3)
    assert bench.BenchAgent(f"{name}:make", True).source_fingerprint() == before
    write(4)
    assert bench.BenchAgent(f"{name}:make", True).source_fingerprint() != before
    assert bench.BenchAgent("et:0.5", False).source_fingerprint() is None


# -- a factory that crashes, a model set without the robot -------------------------------------------------
def test_a_factory_that_raises_exits_2_with_one_line(tmp_path, monkeypatch, capsys) -> None:
    folder = tmp_path / "user"
    folder.mkdir()
    (folder / "crashing_factory_mod.py").write_text("def make(env):\n    return {}['missing']\n")
    (folder / "crashing_import_mod.py").write_text("1 / 0\ndef make(env):\n    pass\n")
    monkeypatch.syspath_prepend(str(folder))
    for agent, message in (
        ("crashing_factory_mod:make", "the factory raised KeyError"),
        ("crashing_import_mod:make", "raised ZeroDivisionError"),
    ):
        out = tmp_path / agent.partition(":")[0]
        assert cli(["bench", "--quick", "--agent", agent, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and message in err, err
        assert not (out / "cells").exists()
    for module in ("crashing_factory_mod", "crashing_import_mod"):
        sys.modules.pop(module, None)


def _fake_run(folder, robot: str) -> None:
    """A model folder as `agents.learned.train` leaves it, enough for the checks that read metadata."""
    final = folder / "final"
    final.mkdir(parents=True)
    (final / "model.zip").write_bytes(b"not read by the check")
    (final / "metadata.json").write_text(json.dumps({"robot": robot}))


def test_a_model_set_without_the_robots_model_exits_2_before_any_cell(tmp_path, capsys) -> None:
    pytest.importorskip("stable_baselines3")
    models = tmp_path / "models"
    _fake_run(models / "ur5", "ur5")
    out = tmp_path / "out"
    code = cli(["bench", "--quick", "--only", "two_link", "--agent", f"learned:{models}", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "no model for robot 'two_link'" in err and len(err.strip().splitlines()) == 1
    assert not (out / "cells").exists()
    # a folder of runs named by `etmpc train` (not by robot): the message names the run to give
    runs = tmp_path / "runs"
    _fake_run(runs / "ppo_p0.001", "two_link")
    only = ["bench", "--quick", "--only", "two_link", "--out", str(out)]
    assert cli([*only, "--agent", f"learned:{runs}"]) == 2
    assert str(runs / "ppo_p0.001") in capsys.readouterr().err
    # a single model of a robot the run does not have
    assert cli([*only, "--agent", f"learned:{models / 'ur5'}"]) == 2
    assert "trained on robot ur5" in capsys.readouterr().err


def test_compare_refuses_negative_seeds_and_a_model_set_without_the_robot(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert cli(["compare", "--quick", "--seeds", "-1", "--out", str(out)]) == 2
    assert "--seeds must be integers >= 0" in capsys.readouterr().err
    pytest.importorskip("stable_baselines3")
    models = tmp_path / "models"
    _fake_run(models / "ur5", "ur5")
    assert cli(["compare", "--quick", "--agents", f"learned:{models}", "--out", str(out)]) == 2
    assert "no model for robot 'two_link'" in capsys.readouterr().err
    assert not (out / "cells").exists()


# -- outputs that cannot be written ------------------------------------------------------------------------
def test_a_full_disk_exits_2_with_one_line_and_no_partial_results(tmp_path, monkeypatch, capsys) -> None:
    import benchmarks.sweep as sweep

    monkeypatch.setitem(bench_run.QUICK_OF, bench.DEFAULT_TASK_SET, ONE_TASK)
    real = sweep.write_atomic

    def full_disk(path, data):
        if str(path).endswith("bench.json"):
            raise OSError(28, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(bench_run, "write_atomic", full_disk)
    out = tmp_path / "out"
    assert cli(["bench", "--quick", "--backend", "serial", "--agent", "periodic:2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.replace("\r", "\n")
    errors = [line for line in err.splitlines() if line.startswith("etmpc")]
    assert "Traceback" not in err and len(errors) == 1 and "No space left on device" in errors[0], err
    assert not (out / "bench.json").exists() and not list(out.glob(".*.tmp"))


def test_rules_into_a_file_exits_2(tmp_path, capsys) -> None:
    target = tmp_path / "a_file"
    target.write_text("")
    assert cli(["rules", "--quick", "--no-study", "--out", str(target)]) == 2
    assert "is a file" in capsys.readouterr().err


# -- train, then bench what it printed ---------------------------------------------------------------------
def test_the_agent_etmpc_train_prints_is_what_bench_accepts(tmp_path, capsys) -> None:
    pytest.importorskip("stable_baselines3")
    import re

    out = tmp_path / "runs" / "X"
    args = ["train", "--quick", "--no-eval", "--no-progress-bar", "--timesteps", "64", "--out", str(out)]
    assert cli(args) == 0
    printed = re.findall(r"the agent: (\S+)", capsys.readouterr().out)
    assert printed == [f"learned:{(out / 'ppo_p0.001').resolve()}@open_loop"]
    doc = bench.bench(printed, ONE_TASK, tmp_path / "bench", backend="serial")
    card = doc["agents"][printed[0]]
    assert card["overall"]["applicable"] == 1, card
    # the folder given to --out is not a model: an error before any cell, naming the run to give
    assert cli(["bench", "--quick", "--agent", f"learned:{out}", "--out", str(tmp_path / "b2")]) == 2
    assert "ppo_p0.001" in capsys.readouterr().err
    assert not (tmp_path / "b2" / "cells").exists()


def test_the_readme_compare_flow_runs_end_to_end(tmp_path, monkeypatch, capsys, trigger_module) -> None:
    """Bench the built-ins into one folder, a user trigger into another, compare: both agents' rows."""
    name, _ = trigger_module
    monkeypatch.setitem(bench_run.QUICK_OF, bench.DEFAULT_TASK_SET, ONE_TASK)
    a, b = tmp_path / "bench", tmp_path / "mine"
    common = ["bench", "--quick", "--backend", "serial"]
    assert cli([*common, "--agent", "periodic:2", "et:0.5", "--out", str(a)]) == 0
    assert cli([*common, "--agent", f"{name}:make", "--out", str(b)]) == 0
    capsys.readouterr()
    assert cli(["bench", "--compare", str(a / "bench.json"), str(b / "bench.json")]) == 0
    out = capsys.readouterr().out
    assert f"| B | `{name}:make` |" in out and "| A | `periodic:2` |" in out and "| A | `et:0.5` |" in out
    for agent in ("periodic:2", "et:0.5"):
        assert f"`{agent}` | `{name}:make` | overall" in out
    assert "Not compared" not in out


def test_a_run_writes_its_leaderboard_page_and_videos(tmp_path) -> None:
    pytest.importorskip("imageio", reason="the viewer extra writes the videos")
    argv = ["bench", "--quick", "--agent", "periodic:2", "--only", "two_link/fixed/uniform", "--video"]
    assert cli([*argv, "--out", str(tmp_path)]) in (0, None)
    page = (tmp_path / "index.html").read_text()
    assert "periodic:2" in page and "<script" in page
    assert sorted(p.name for p in (tmp_path / "video").iterdir()) == [
        "comparison.gif", "periodic_1.gif", "periodic_2.gif",
    ]  # fmt: skip
