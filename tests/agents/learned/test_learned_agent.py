from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings

import gymnasium as gym
import pytest

pytest.importorskip("stable_baselines3")

from learned_cases import make_env

from agents.learned import LearnedTrigger
from etmpc_gym.errors import GuaranteeWarning, ModelMismatchWarning
from etmpc_gym.mpc.settings import MPCSettings


def test_refuses_another_robot(ppo_run) -> None:
    settings = MPCSettings(horizon=4, constants_samples=200, compile=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        z1 = gym.make("etmpc_gym/ManipulatorTrigger-v0", robot="z1", mpc_settings=settings)
    with pytest.raises(ValueError, match=r"state dimension 4\).*'z1'.*state dimension 12"):
        LearnedTrigger(z1, ppo_run.out)


def test_another_robot_of_the_same_shape_warns_at_the_caller(ppo_run, tmp_path) -> None:
    other = shutil.copytree(ppo_run.best, tmp_path / "other")
    meta = json.loads((other / "metadata.json").read_text())
    (other / "metadata.json").write_text(json.dumps({**meta, "robot": "another_two_link"}))
    env = make_env()
    with pytest.warns(ModelMismatchWarning, match="another_two_link") as record:
        LearnedTrigger(env, other)
    mismatches = [w for w in record if issubclass(w.category, ModelMismatchWarning)]
    assert len(mismatches) == 1 and mismatches[0].filename == __file__


def test_missing_files_are_clear(ppo_run, tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no model.zip"):
        LearnedTrigger(make_env(), tmp_path)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "model.zip").write_bytes((ppo_run.best / "model.zip").read_bytes())
    (broken / "metadata.json").write_text((ppo_run.best / "metadata.json").read_text())
    with pytest.raises(ValueError, match="statistics are missing"):
        LearnedTrigger(make_env(), broken)
    meta = json.loads((broken / "metadata.json").read_text())
    assert meta["normalize"] is True


def test_runs_inside_the_comparison(ppo_run, tmp_path) -> None:
    from benchmarks.compare import main

    spec = f"learned:{ppo_run.out}"
    out = main(["--agents", "periodic:1", spec, "--quick", "--horizon", "15", "--out", str(tmp_path)])
    learned = next(r for r in out["rows"] if r["agent"] == spec)
    assert learned["steps"] == 60 and 1 <= learned["solves"] <= 60
    assert (tmp_path / "pareto.png").stat().st_size > 0
    out = main(
        [
            "--agents",
            "periodic:1",
            "--learned",
            str(ppo_run.out),
            "--quick",
            "--horizon",
            "15",
            "--out",
            str(tmp_path),
        ]
    )
    assert {r["agent"] for r in out["rows"]} == {"periodic:1", spec}


def test_import_agents_does_not_import_torch() -> None:
    code = (
        "import sys, agents; assert 'torch' not in sys.modules; "
        "agents.LearnedTrigger; assert 'torch' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    # a worker process imports only agents.learned.worker; the package's names load torch when first used
    code = (
        "import sys, agents.learned.worker; assert 'torch' not in sys.modules, 'worker'; "
        "import agents.learned; assert 'stable_baselines3' not in sys.modules, 'package'; "
        "from agents.learned import train; assert 'torch' in sys.modules; "
        "assert 'train' in dir(agents.learned)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_refuses_an_environment_without_the_rules_ratios(ppo_run) -> None:
    # With observe_rules=False every ratio reads 0: a policy trained on them would decide on features it
    # never saw in training, without a word.
    with pytest.raises(ValueError, match="observe_rules=True"):
        LearnedTrigger(make_env(observe_rules=False), ppo_run.out)
