"""`etmpc curve`: the learning curve read back from a run folder's TensorBoard log and evaluations."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from benchmarks import cli
from benchmarks.learning_curve import COLUMNS, learning_curve, read_curve


def _run(tmp_path, with_eval: bool = True):
    from torch.utils.tensorboard import SummaryWriter

    run = tmp_path / "ppo_p0.001"
    writer = SummaryWriter(str(run / "tb" / "ppo_1"))
    for k, step in enumerate((1024, 2048, 3072, 4096)):
        writer.add_scalar("rollout/ep_rew_mean", -1.0 + 0.1 * k, step, walltime=1000.0 + 60.0 * k)
        if k % 2 == 0:  # solves and cost only at the rollouts that ended an episode
            writer.add_scalar("rollout/ep_solves", 50.0 - 10 * k, step, walltime=1000.0 + 60.0 * k)
            writer.add_scalar("rollout/ep_cost", 0.3, step, walltime=1000.0 + 60.0 * k)
    writer.close()
    if with_eval:
        (run / "eval").mkdir()
        np.savez(
            run / "eval" / "evaluations.npz", timesteps=[2000], results=[[-0.5, -0.7]], ep_lengths=[[9, 9]]
        )
    return run


def test_curve_rows_carry_the_latest_counts_and_the_evaluations(tmp_path):
    rows = read_curve(_run(tmp_path))
    assert [r["timesteps"] for r in rows] == [1024, 2048, 3072, 4096]
    assert [r["minutes"] for r in rows] == pytest.approx([0, 1, 2, 3])
    assert [r["episode_reward"] for r in rows] == pytest.approx([-1.0, -0.9, -0.8, -0.7])
    assert [r["episode_solves"] for r in rows] == [50.0, 50.0, 30.0, 30.0]  # the latest logged value
    # the evaluation at 2000 steps belongs to the first rollout logged at or after it
    evals = [r["eval_reward"] for r in rows]
    assert evals[1] == pytest.approx(-0.6) and all(math.isnan(e) for i, e in enumerate(evals) if i != 1)


def test_curve_files_and_command(tmp_path, capsys):
    run = _run(tmp_path, with_eval=False)
    result = learning_curve(run, tmp_path / "out")
    assert result["png"].stat().st_size > 0
    with open(result["csv"]) as handle:
        table = list(csv.DictReader(handle))
    assert tuple(table[0]) == COLUMNS and len(table) == 4 and all(r["eval_reward"] == "nan" for r in table)
    assert cli.main(["curve", str(run), "--no-figure"]) == 0
    assert "| 4096 | 3.0 | -0.7 |" in capsys.readouterr().out
    assert (run / "learning_curve.csv").exists() and not (run / "learning_curve.png").exists()


def test_curve_bad_input(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no TensorBoard log"):
        read_curve(tmp_path)
    assert cli.main(["curve", str(tmp_path / "missing")]) == 2
    assert "not a folder" in capsys.readouterr().err
