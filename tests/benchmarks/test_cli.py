"""Each `etmpc` subcommand's `--quick` path, through a subprocess as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def etmpc(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "benchmarks.cli", *args], capture_output=True, text=True, timeout=600, cwd=cwd
    )


@pytest.mark.parametrize(
    ("command", "outputs"),
    [
        ("paper", ["fig1_distance.png", "fig2_triggers.png", "paper_example.csv", "paper_example.json"]),
        ("compare", ["compare.csv", "compare.md", "compare.json", "pareto.png"]),
        (
            "throughput",
            ["env_throughput.json", "env_throughput.csv", "env_throughput.md", "env_throughput.png"],
        ),
        ("speed", ["solver_speed.json", "solver_speed.md", "solver_speed.csv", "solver_speed.png"]),
    ],
)
def test_quick_subcommands(tmp_path, command: str, outputs: list[str]) -> None:
    out = tmp_path / command
    result = etmpc(command, "--quick", "--seed", "1", "--out", str(out))
    assert result.returncode == 0, result.stderr[-2000:]
    for name in outputs:
        assert (out / name).stat().st_size > 0, name
    assert str(out) in result.stdout  # every run says where it wrote


def test_quick_train(tmp_path) -> None:
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "train"
    result = etmpc("train", "--quick", "--seed", "1", "--hold", "feedback", "--dual-mode", "--out", str(out))
    assert result.returncode == 0, result.stderr[-2000:]
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["models"] and (out / "pareto.png").is_file()
    # Trained and evaluated with the same hold law.
    assert "@feedback+dual" in (out / "compare.md").read_text()
    assert sweep["models"][0]["solves"] >= 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["compare", "--quick", "--robots", "nope"], "unknown robot 'nope'.*two_link"),
        (["compare", "--quick", "--agents", "magic:1"], "unknown agent 'magic:1'.*periodic"),
        (["compare", "--quick", "--disturbances", "storm:0.1"], "unknown disturbance 'storm'.*uniform"),
        (["compare", "--quick", "--disturbances", "uniform:-1"], "must be finite and >= 0"),
        (["paper", "--sigma", "1.5"], "sigma must be in \\(0, 1\\)"),
        (["speed", "--robots", "r2d2"], "invalid choice: 'r2d2'"),
        (["train", "--env", "etmpc_gym/Nope-v0", "--quick"], "Nope"),
        (["fly"], "invalid choice: 'fly'"),
    ],
)
def test_bad_input_exits_with_code_2(tmp_path, args: list[str], message: str) -> None:
    import re

    result = etmpc(*args, "--out", str(tmp_path / "x")) if args[0] != "fly" else etmpc(*args)
    assert result.returncode == 2, (result.returncode, result.stderr[-1000:])
    assert re.search(message, result.stderr), result.stderr[-1000:]


def test_help(tmp_path) -> None:
    result = etmpc("--help")
    assert result.returncode == 0 and "paper" in result.stdout and "train" in result.stdout
    sub = etmpc("compare", "--help")
    assert sub.returncode == 0 and "--backend" in sub.stdout and "etmpc compare" in sub.stdout
