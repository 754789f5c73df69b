"""Learned triggers on the benchmark: several training seeds of one model per robot, folded into one row."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from benchmarks import bench
from benchmarks.bench.learned import (
    TRAINING_RECORD,
    bench_models,
    model_fingerprint,
    train_config,
    training_cells,
    training_key,
    training_seed,
)
from benchmarks.bench.learned_scores import best_builtin, fold_learned, learned_name
from benchmarks.bench.results import compare_results, learned_markdown, markdown, validate_results
from benchmarks.bench.statistics import iqm, probability_of_improvement, stratified_bootstrap_ci
from benchmarks.cli import main as cli

#: The 2-link arm's fixed and reaching tasks, 2 seeds, 12 steps.
MINI = dataclasses.replace(bench.BENCH_QUICK, name="test-mini", tasks=bench.BENCH_QUICK.tasks[:2], steps=12)


def _by_hand(card: dict, tasks: list[str], seeds: list[int]) -> np.ndarray:
    """`M` from the folded card's stored episodes: per training seed and task, the mean over env seeds."""
    trained = card["learned"]["training_seeds"]
    matrix = np.zeros((len(trained), len(tasks)))
    for j, task in enumerate(tasks):
        for episode in card["tasks"][task]["episodes"]:
            matrix[trained.index(episode["training_seed"]), j] += episode["score"] / len(seeds)
    return matrix


def test_training_seeds_are_cells_a_rerun_trains_nothing_and_the_row_is_their_aggregate(tmp_path, capsys):
    out = tmp_path / "out"
    groups = bench_models(MINI, out, ["ppo"], timesteps=128, training_seeds=2, workers=2)
    assert groups == {"ppo": [f"learned:{out / 'models' / 'ppo' / f'seed{i}'}@feedback+dual" for i in (0, 1)]}
    for index in (0, 1):
        run = out / "models" / "ppo" / f"seed{index}" / "two_link"
        meta = json.loads((run / "final" / "metadata.json").read_text())
        assert (
            meta["seed"] == training_seed(index) and meta["env_id"] == "etmpc_gym/TwoLinkArmReachTrigger-v0"
        )
        assert meta["env_kwargs"]["hold"] == "feedback" and meta["env_kwargs"]["dual_mode"] is True
        key = training_key(
            MINI, "two_link", train_config(MINI, "two_link", "ppo", 128, 1e-3, seed=meta["seed"])
        )
        assert json.loads((run / TRAINING_RECORD).read_text()) == key
    assert training_seed(0) != training_seed(1)
    assert "2 trained in this run" in capsys.readouterr().out

    # a rerun trains nothing: the sweep reuses both cells and the models are untouched
    models = [out / "models" / "ppo" / f"seed{i}" / "two_link" / "final" / "model.zip" for i in (0, 1)]
    stamps = [m.stat().st_mtime_ns for m in models]
    fingerprints = [model_fingerprint(out / "models" / "ppo" / f"seed{i}") for i in (0, 1)]
    assert bench_models(MINI, out, ["ppo"], timesteps=128, training_seeds=2) == groups
    printed = capsys.readouterr().out
    assert "reusing 2 of 2 cells" in printed and "0 trained in this run" in printed
    assert [m.stat().st_mtime_ns for m in models] == stamps

    # a model that is gone is trained again, and only that one
    import shutil

    shutil.rmtree(out / "models" / "ppo" / "seed1")
    bench_models(MINI, out, ["ppo"], timesteps=128, training_seeds=2)
    assert "1 trained in this run" in capsys.readouterr().out
    assert models[0].stat().st_mtime_ns == stamps[0] and models[1].exists()
    fingerprints[1] = model_fingerprint(out / "models" / "ppo" / "seed1")

    # every model is scored on every task of its robot, then folded into one row
    specs = groups["ppo"]
    doc = bench.bench(["periodic:2", *specs], MINI, out, workers=2)
    cells = [json.loads(p.read_text())["cell"] for p in (out / "cells").glob("*.json")]
    assert {c["model"] for c in cells if c["agent"] in specs} == set(fingerprints)
    folded = fold_learned(doc, groups, {"ppo": [training_seed(0), training_seed(1)]})
    name = learned_name("ppo", 2)
    assert name == "learned:ppo (2 training seeds)"
    assert not set(specs) & set(folded["agents"]) and name in folded["agents"]
    validate_results(folded)
    card = folded["agents"][name]
    tasks, seeds = [t.name for t in MINI.tasks], list(MINI.seeds)
    matrix = _by_hand(card, tasks, seeds)
    np.testing.assert_allclose(card["learned"]["matrix"], matrix, atol=1e-12)
    for i, spec in enumerate(specs):  # the per-seed rows are each model's own scorecard
        assert card["learned"]["runs"][i]["agent"] == spec
        assert card["learned"]["runs"][i]["overall"] == doc["agents"][spec]["overall"]
        assert matrix[i].mean() == pytest.approx(doc["agents"][spec]["overall"]["score"]["mean"])
    overall = card["overall"]
    assert overall["score"]["mean"] == pytest.approx(matrix.mean())
    assert overall["iqm"]["value"] == pytest.approx(iqm(matrix))
    assert overall["iqm"]["ci95"] == pytest.approx(list(stratified_bootstrap_ci(matrix, iqm, 2000)))
    best = best_builtin(folded)
    assert best == max(
        ["periodic:1", "periodic:2"], key=lambda n: doc["agents"][n]["overall"]["score"]["mean"]
    )
    assert card["learned"]["best_builtin"] == best
    base = np.array(
        [[np.mean([e["score"] for e in doc["agents"][best]["tasks"][t]["episodes"]]) for t in tasks]]
    )
    improvement = card["learned"]["probability_of_improvement"]["value"]
    assert improvement == pytest.approx(probability_of_improvement(matrix, base))
    metrics = pytest.importorskip("rliable.metrics")
    assert improvement == pytest.approx(metrics.probability_of_improvement(matrix, base))
    assert overall["iqm"]["value"] == pytest.approx(metrics.aggregate_iqm(matrix))
    text = markdown(folded)
    assert f"`{name}`" in text and all(f"`{spec}`" in text for spec in specs)
    assert "Probability of improvement over the best built-in agent" in learned_markdown(folded)
    rows = compare_results(folded, folded)  # the folded row pairs over env seeds like any other
    assert all(r["difference"] == 0 for r in rows if r["agent_a"] == name)


def _card(scores: np.ndarray, tasks: list[str], seeds: list[int]) -> dict:
    """A scorecard of `(seeds, tasks)` episode scores, with what `fold_learned` reads."""
    task_cards = {}
    for j, task in enumerate(tasks):
        values = scores[:, j]
        summary = {"mean": float(values.mean()), "ci95": [float(values.min()), float(values.max())]}
        task_cards[task] = {
            "status": "ok",
            "episodes": [{"seed": s, "score": float(v)} for s, v in zip(seeds, values, strict=True)],
            **{m: summary for m in ("score", "solves_saved_pct", "cost_ratio", "bound_ratio")},
            **{m: summary for m in ("solve_ms", "check_ms")},
            "measurements_saved_pct": {"mean": None},
            "trigger_fraction": {"mean": None},
            "quality_ok": len(seeds),
            "violations": 0,
            "failures": 0,
        }
    overall = {
        "score": {"mean": float(scores.mean()), "ci95": [0.0, 0.0]},
        "iqm": {"value": iqm(scores), "ci95": [0.0, 0.0]},
        "applicable": len(tasks),
        "tasks": len(tasks),
        "violations": 0,
        "failures": 0,
        "quality_ok": scores.size,
        "episodes": scores.size,
        **{m: 1.0 for m in ("solves_saved_pct", "cost_ratio", "bound_ratio", "solve_ms", "check_ms")},
    }
    return {"overall": overall, "tasks": task_cards}


def _doc(rng: np.random.Generator, trained: int = 6) -> tuple[dict, dict, list[str], list[int]]:
    tasks, seeds = [f"t{j}" for j in range(4)], list(range(5))
    agents = {"periodic:1": _card(np.zeros((5, 4)), tasks, seeds)}
    agents["cost:2,0.1@feedback+dual"] = _card(rng.normal(40, 5, (5, 4)), tasks, seeds)
    agents["mytrigger:make_agent"] = _card(np.full((5, 4), 99.0), tasks, seeds)  # a factory: not built-in
    specs = [f"learned:m/ppo/seed{i}@feedback+dual" for i in range(trained)]
    for i, spec in enumerate(specs):  # seeds of one model alike, models apart (training variance)
        agents[spec] = _card(rng.normal(30 + 8 * i, 2, (5, 4)), tasks, seeds)
    parameters = {"tasks": [{"name": t} for t in tasks], "seeds": seeds}
    doc = {"schema": bench.RESULTS_SCHEMA, "benchmark": {"name": "t", "hash": "h", "parameters": parameters}}
    return {**doc, "agents": agents}, {"ppo": specs}, tasks, seeds


def test_the_folded_statistics_agree_with_rliable():
    rng = np.random.default_rng(7)
    library = pytest.importorskip("rliable.library")
    metrics = pytest.importorskip("rliable.metrics")
    doc, groups, tasks, seeds = _doc(rng)
    folded = fold_learned(doc, groups, {"ppo": [training_seed(i) for i in range(6)]})
    card = folded["agents"][learned_name("ppo", 6)]
    validate_results(folded)
    matrix = _by_hand(card, tasks, seeds)
    learned = card["learned"]
    assert learned["best_builtin"] == "cost:2,0.1@feedback+dual"  # the factory's 99 is not a built-in
    base = np.array(
        [[np.mean(doc["agents"][learned["best_builtin"]]["tasks"][t]["score"]["mean"]) for t in tasks]]
    )
    assert learned["probability_of_improvement"]["value"] == pytest.approx(
        metrics.probability_of_improvement(matrix, base)
    )
    assert card["overall"]["iqm"]["value"] == pytest.approx(metrics.aggregate_iqm(matrix))
    _, intervals = library.get_interval_estimates(
        {"ppo": matrix}, lambda scores: np.array([metrics.aggregate_iqm(scores)]), reps=2000
    )
    theirs = intervals["ppo"][:, 0]
    width = theirs[1] - theirs[0]
    ours = card["overall"]["iqm"]["ci95"]
    # two independent resamplings of the same distribution: the ends agree to a fraction of the width
    assert ours[0] == pytest.approx(theirs[0], abs=0.15 * width)
    assert ours[1] == pytest.approx(theirs[1], abs=0.15 * width)
    # over training seeds the interval is wider than over episodes pooled (models differ by 8 points)
    pooled = learned["episode_iqm"]["ci95"]
    assert ours[1] - ours[0] > pooled[1] - pooled[0]
    assert len(learned["runs"]) == 6 and all(
        "episodes" not in t for r in learned["runs"] for t in r["tasks"].values()
    )


def test_a_model_na_on_a_task_counts_zero_and_a_missing_episode_is_refused():
    rng = np.random.default_rng(8)
    doc, groups, tasks, seeds = _doc(rng, trained=3)
    doc["agents"][groups["ppo"][1]]["tasks"]["t0"] = {"status": "n/a", "reason": "refused"}
    folded = fold_learned(doc, groups, {"ppo": [1000, 1100, 1200]})
    card = folded["agents"][learned_name("ppo", 3)]
    assert card["tasks"]["t0"]["not_applicable_for"] == [1100]
    assert card["learned"]["matrix"][1][0] == 0.0
    validate_results(folded)
    broken = copy.deepcopy(folded)
    broken["agents"][learned_name("ppo", 3)]["tasks"]["t1"]["episodes"].pop()
    with pytest.raises(ValueError, match="of every training seed"):
        validate_results(broken)
    with pytest.raises(ValueError, match="no row of"):
        fold_learned(doc, {"ppo": ["learned:elsewhere"]}, {"ppo": [1000]})
    with pytest.raises(ValueError, match="3 models but 2 training seeds"):
        fold_learned(doc, groups, {"ppo": [1000, 1100]})


def test_bad_training_options_are_refused_before_training(tmp_path, capsys):
    fixed_only = dataclasses.replace(MINI, tasks=MINI.tasks[:1])
    with pytest.raises(ValueError, match="no task 'two_link/reach/uniform'"):
        bench_models(fixed_only, tmp_path, ["ppo"], timesteps=128)
    with pytest.raises(ValueError, match="the algorithms are ppo, a2c, dqn"):
        bench_models(MINI, tmp_path, ["sac"], timesteps=128)
    with pytest.raises(ValueError, match="training_seeds must be an integer >= 1"):
        training_cells(MINI, tmp_path, ["ppo"], training_seeds=0)
    assert not (tmp_path / "models").exists()
    assert cli(["bench", "--quick", "--learned", "sac", "--out", str(tmp_path)]) == 2
    assert "invalid choice: 'sac'" in capsys.readouterr().err
    assert cli(["bench", "--quick", "--learned", "ppo", "--learned-steps", "0", "--out", str(tmp_path)]) == 2
    assert "--learned-steps must be >= 1" in capsys.readouterr().err
    assert cli(["bench", "--quick", "--learned", "ppo", "--training-seeds", "0", "--out", str(tmp_path)]) == 2
    assert "--training-seeds must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "models").exists()


def test_the_training_key_is_the_training_task_not_the_set():
    """A partial run and the full set share their robots' models: the key names the task, not the set."""
    full = dataclasses.replace(bench.BENCH_QUICK, name="test-full", steps=MINI.steps)  # three tasks
    config = train_config(MINI, "two_link", "ppo", 128, 1e-3)
    key = training_key(MINI, "two_link", config)
    assert key == training_key(full, "two_link", train_config(full, "two_link", "ppo", 128, 1e-3))
    assert key["task"]["name"] == "two_link/reach/uniform" and "task_set" not in key
    assert key != training_key(MINI, "two_link", train_config(MINI, "two_link", "ppo", 128, 1e-2))
    longer = dataclasses.replace(MINI, steps=13)
    assert key != training_key(longer, "two_link", train_config(longer, "two_link", "ppo", 128, 1e-3))
    cells = training_cells(MINI, "out", ["ppo", "dqn"], 128, training_seeds=3)
    assert len(cells) == 6 and len({json.dumps(c, sort_keys=True) for c in cells}) == 6
    assert [c["training"]["seeds"][0] for c in cells[:3]] == [training_seed(i) for i in range(3)]
