"""Learned triggers on the benchmark: one model per robot, trained on its reaching task, scored on all."""

from __future__ import annotations

import dataclasses
import json

import pytest

pytest.importorskip("stable_baselines3")

from benchmarks import bench
from benchmarks.bench.learned import (
    TRAIN_SEED,
    TRAINING_RECORD,
    bench_models,
    model_fingerprint,
    train_config,
    training_key,
)
from benchmarks.cli import main as cli

#: The 2-link arm's fixed and reaching tasks, 2 seeds, 12 steps.
MINI = dataclasses.replace(bench.BENCH_QUICK, name="test-mini", tasks=bench.BENCH_QUICK.tasks[:2], steps=12)


def test_one_model_per_robot_runs_on_every_task_and_a_rerun_reuses_it(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    [spec] = bench_models(MINI, out, ["ppo"], timesteps=128)
    assert spec == f"learned:{out / 'models' / 'ppo'}@feedback+dual"
    run = out / "models" / "ppo" / "two_link"
    meta = json.loads((run / "final" / "metadata.json").read_text())
    assert meta["robot"] == "two_link" and meta["env_id"] == "etmpc_gym/TwoLinkArmReachTrigger-v0"
    assert meta["seed"] == TRAIN_SEED and meta["env_kwargs"]["hold"] == "feedback"
    assert meta["env_kwargs"]["dual_mode"] is True and meta["env_kwargs"]["goal_period"] == 2.0
    doc = bench.bench([spec], MINI, out, workers=2)
    card = doc["agents"][spec]
    assert [card["tasks"][t.name]["status"] for t in MINI.tasks] == ["ok", "ok"]  # the fixed task too
    assert card["overall"]["applicable"] == 2
    # the same settings reuse the model; the cells name the model's content
    model = run / "final" / "model.zip"
    stamp = model.stat().st_mtime_ns
    fingerprint = model_fingerprint(out / "models" / "ppo")
    capsys.readouterr()
    bench_models(MINI, out, ["ppo"], timesteps=128)
    assert "reusing" in capsys.readouterr().out and model.stat().st_mtime_ns == stamp
    assert model_fingerprint(out / "models" / "ppo") == fingerprint
    record = json.loads((run / TRAINING_RECORD).read_text())
    assert record == training_key(MINI, "two_link", train_config(MINI, "two_link", "ppo", 128, 1e-3))
    assert record["task_set"] == MINI.content_hash()
    other = training_key(MINI, "two_link", train_config(MINI, "two_link", "ppo", 128, 1e-2))
    assert other != record  # another solve penalty is another model
    cells = [json.loads(p.read_text())["cell"] for p in (out / "cells").glob("*.json")]
    assert {c.get("model") for c in cells if c["agent"] == spec} == {fingerprint}


def test_a_task_set_without_a_reaching_task_is_refused_before_training(tmp_path) -> None:
    fixed_only = dataclasses.replace(MINI, tasks=MINI.tasks[:1])
    with pytest.raises(ValueError, match="no task 'two_link/reach/uniform'"):
        bench_models(fixed_only, tmp_path, ["ppo"], timesteps=128)
    assert not (tmp_path / "models").exists()
    with pytest.raises(ValueError, match="the algorithms are ppo, a2c, dqn"):
        bench_models(MINI, tmp_path, ["sac"], timesteps=128)


def test_bad_learned_options_exit_2(tmp_path, capsys) -> None:
    assert cli(["bench", "--quick", "--learned", "sac", "--out", str(tmp_path)]) == 2
    assert "invalid choice: 'sac'" in capsys.readouterr().err
    assert cli(["bench", "--quick", "--learned", "ppo", "--learned-steps", "0", "--out", str(tmp_path)]) == 2
    assert "--learned-steps must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "models").exists()
