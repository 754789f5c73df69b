"""The command line checks every argument before any work starts: exit 2 and one clear line."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from benchmarks.checks import agent_spec, output_dir
from benchmarks.cli import main


def _run(capsys, *args: str) -> tuple[int, str]:
    code = main(list(args))
    return code, capsys.readouterr().err


@pytest.mark.parametrize("command", ["paper", "compare", "speed", "throughput", "train"])
def test_out_that_is_a_file(tmp_path, capsys, command) -> None:
    if command == "train":
        pytest.importorskip("stable_baselines3")
    target = tmp_path / "results.txt"
    target.write_text("not a folder")
    code, err = _run(capsys, command, "--quick", "--out", str(target))
    assert code == 2
    assert (
        err.strip()
        == f"etmpc {command}: error: --out {target} is a file: pass a folder (it is created if missing)"
    )


def test_out_that_cannot_be_created(capsys) -> None:
    code, err = _run(capsys, "paper", "--quick", "--out", "/proc/etmpc-gym-test/x")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--out /proc/etmpc-gym-test/x cannot be used as the output folder" in err


@pytest.mark.parametrize(
    ("agent", "message"),
    [
        ("et:1.5", r"agent 'et:1.5': sigma must be in \(0, 1\)"),
        ("periodic:0", "period must be an integer >= 1"),
        ("periodic:21", r"period must be an integer in \[1, N=20\]"),
        ("periodic:2.5", "period must be an integer"),
        ("cost:2,0.1@sideways", "unknown option 'sideways'"),
        ("threshold:-1", "threshold must be >= 0"),
        ("random:2", r"probability must be in \[0, 1\]"),
        ("et:abc", "'abc' is not a number"),
        ("learned:/no/such/model", "no model at /no/such/model"),
    ],
)
def test_bad_agent_values_fail_before_any_cell(tmp_path, capsys, agent, message) -> None:
    import re

    out = tmp_path / "cmp"
    code, err = _run(capsys, "compare", "--quick", "--agents", agent, "--out", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert re.search(message, err), err
    assert not (out / "cells").exists() or not list((out / "cells").iterdir())


def test_good_agent_values_pass() -> None:
    for spec in ("periodic:1", "periodic:20", "periodic", "et:0.5", "et", "threshold:0", "random:1"):
        agent_spec(spec, 20)
    agent_spec("cost:2,0.1@feedback+dual", 20)
    with pytest.raises(ValueError, match="unknown agent"):
        agent_spec("newkind:whatever", 20)


def test_output_dir_creates_the_folder(tmp_path) -> None:
    assert output_dir(tmp_path / "a" / "b").is_dir()
    assert not list((tmp_path / "a" / "b").iterdir())  # the write test leaves nothing behind


def test_workers_and_bound_are_checked(tmp_path, capsys) -> None:
    code, _ = _run(capsys, "compare", "--quick", "--workers", "0", "--out", str(tmp_path / "w"))
    assert code == 2
    code, _ = _run(capsys, "paper", "--bound", "-1", "--out", str(tmp_path / "p"))
    assert code == 2


WITHOUT_RL = textwrap.dedent(
    """\
    import sys
    sys.modules["torch"] = None  # `import torch` raises ImportError, as without the 'rl' extra
    sys.modules["stable_baselines3"] = None
    from benchmarks.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)


def _without_rl(*args: str) -> subprocess.CompletedProcess:
    root = Path(__file__).resolve().parents[2]
    return subprocess.run(
        [sys.executable, "-c", WITHOUT_RL, *args], capture_output=True, text=True, timeout=300, cwd=root
    )


def test_without_the_rl_extra_help_works_and_errors_name_the_extra(tmp_path) -> None:
    helped = _without_rl("train", "--help")
    assert helped.returncode == 0 and "--algo" in helped.stdout, helped.stderr[-1500:]
    trained = _without_rl("train", "--quick", "--out", str(tmp_path / "t"))
    assert trained.returncode == 2, trained.stderr[-1500:]
    assert "needs the 'rl' extra" in trained.stderr and "pip install -e '.[rl]'" in trained.stderr
    assert len(trained.stderr.strip().splitlines()) == 1
    model = tmp_path / "model"
    model.mkdir()
    compared = _without_rl("compare", "--quick", "--agents", f"learned:{model}", "--out", str(tmp_path / "c"))
    assert compared.returncode == 2 and "needs the 'rl' extra" in compared.stderr, compared.stderr[-1500:]
    assert not (tmp_path / "c" / "cells").exists() or not list((tmp_path / "c" / "cells").iterdir())


def test_train_robot_is_checked_against_the_environment(tmp_path, capsys) -> None:
    pytest.importorskip("stable_baselines3")
    code, err = _run(capsys, "train", "--quick", "--robot", "ur5", "--out", str(tmp_path / "a"))
    assert code == 2 and "--env etmpc_gym/ManipulatorTrigger-v0 --robot ur5" in err
    code, err = _run(
        capsys, "train", "--quick", "--env", "etmpc_gym/ManipulatorTrigger-v0", "--out", str(tmp_path / "b")
    )
    assert code == 2 and "pass --robot" in err
    code, err = _run(
        capsys,
        "train",
        "--quick",
        "--env",
        "etmpc_gym/ManipulatorTrigger-v0",
        "--robot",
        "r2d2",
        "--out",
        str(tmp_path / "c"),
    )
    assert code == 2 and "r2d2" in err


def test_algorithm_names_match_the_learned_module() -> None:
    pytest.importorskip("stable_baselines3")
    from agents.learned import ALGORITHMS
    from benchmarks.train_trigger import ALGORITHM_NAMES

    assert tuple(sorted(ALGORITHMS)) == ALGORITHM_NAMES


def test_train_worker_and_evaluation_counts_are_checked(tmp_path, capsys) -> None:
    pytest.importorskip("stable_baselines3")
    code, err = _run(capsys, "train", "--n-envs", "2", "--n-workers", "3", "--out", str(tmp_path / "a"))
    assert code == 2 and "--n-workers must be in [1, --n-envs = 2], got 3" in err
    code, err = _run(capsys, "train", "--eval-envs", "5", "--out", str(tmp_path / "b"))
    assert code == 2 and "--eval-envs must be in [1, --eval-episodes = 4], got 5" in err
    assert not (tmp_path / "a" / "training").exists() and not (tmp_path / "b" / "training").exists()


@pytest.mark.parametrize(
    ("disturbance", "message"),
    [
        ("uniform", r"disturbance 'uniform' needs a bound, e\.g\. uniform:0\.01"),
        ("impulse:", r"disturbance 'impulse' needs a bound"),
        ("none:0.01", r"disturbance 'none' takes no bound: write none"),
    ],
)
def test_a_disturbance_bound_is_checked_before_any_cell(tmp_path, capsys, disturbance, message) -> None:
    import re

    out = tmp_path / "cmp"
    code, err = _run(capsys, "compare", "--quick", "--disturbances", disturbance, "--out", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert re.search(message, err), err
    assert not (out / "cells").exists() or not list((out / "cells").iterdir())


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--quick", "--timesteps", "-1"], "--timesteps must be >= 1, got -1"),
        (["--quick", "--n-envs", "0"], "--n-envs must be >= 1, got 0"),
        (["--quick", "--steps", "0"], "--steps must be >= 1, got 0"),
        (["--solve-penalty", "nan"], "--solve-penalty and --sweep must be finite and >= 0, got nan"),
        (["--sweep", "1e-3", "-1"], "--solve-penalty and --sweep must be finite and >= 0, got -1"),
        (["--quick", "--seed", "-1"], "--seed must be >= 0, got -1"),
        (["--quick", "--test-seeds", "3", "-2"], "--test-seeds must be >= 0, got -2"),
    ],
)
def test_train_refuses_bad_counts_even_with_quick(tmp_path, capsys, args, message) -> None:
    pytest.importorskip("stable_baselines3")
    code, err = _run(capsys, "train", *args, "--out", str(tmp_path / "t"))
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "t" / "training").exists()


def test_train_quick_sets_only_what_was_not_given(tmp_path, monkeypatch) -> None:
    pytest.importorskip("stable_baselines3")
    from benchmarks import train_trigger

    seen = []

    def stop(cells, *args, **kwargs):
        seen.extend(cells)
        raise RuntimeError("stopped before training")

    monkeypatch.setattr(train_trigger, "run_sweep", stop)
    with pytest.raises(RuntimeError, match="stopped"):
        train_trigger.main(["--quick", "--timesteps", "300", "--steps", "7", "--out", str(tmp_path)])
    [cell] = seen
    assert (cell["timesteps"], cell["steps"]) == (300, 7)  # given
    assert (cell["n_envs"], cell["eval_freq"]) == (2, 128)  # --quick's


def test_train_vec_env_reaches_the_training_config(tmp_path, monkeypatch) -> None:
    pytest.importorskip("stable_baselines3")
    from benchmarks import train_cells, train_trigger

    seen = []

    def stop(cells, *args, **kwargs):
        seen.extend(cells)
        raise RuntimeError("stopped before training")

    monkeypatch.setattr(train_trigger, "run_sweep", stop)
    base = ["--quick", "--timesteps", "300", "--steps", "7"]
    with pytest.raises(RuntimeError, match="stopped"):
        train_trigger.main([*base, "--out", str(tmp_path / "a")])
    with pytest.raises(RuntimeError, match="stopped"):
        train_trigger.main([*base, "--vec-env", "native", "--out", str(tmp_path / "b")])
    default, native = seen
    assert "vec_env" not in default  # earlier sweeps' cells keep their keys
    assert native["vec_env"] == "native"
    configs = []
    monkeypatch.setattr("agents.learned.train", lambda config, run: configs.append(config) or 1 / 0)
    for cell in (default, native):
        with pytest.raises(ZeroDivisionError):
            train_cells.train_cell(cell)
    assert [c.vec_env for c in configs] == ["auto", "native"]
    with pytest.raises(SystemExit):
        train_trigger.main([*base, "--vec-env", "threads", "--out", str(tmp_path / "c")])
