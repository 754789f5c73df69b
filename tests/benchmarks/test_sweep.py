from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.sweep import cell_key, load_results, run_sweep

CALLS: list[dict] = []


def rollout_cell(cell: dict) -> dict:
    """A real, deterministic cell: a short PD rollout of the 2-link arm under a seeded disturbance."""
    import gymnasium as gym

    import etmpc_gym  # noqa: F401

    if cell.get("fail"):
        raise RuntimeError("this cell fails on purpose")
    env = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance="uniform", disturbance_bound=cell["bound"])
    obs, _ = env.reset(seed=cell["seed"])
    base = env.unwrapped
    total = 0.0
    for _ in range(20):
        torque = base.cost.u_goal - 60.0 * (obs[:2] - base.cost.x_goal[:2]) - 20.0 * obs[2:]
        obs, reward, *_ = env.step(np.clip(torque, -150, 150))
        total += reward
    return {"return": total, "final": obs.tolist()}


def counting_cell(cell: dict) -> dict:
    CALLS.append(cell)
    if cell.get("fail"):
        raise ValueError("boom")
    return {"square": cell["x"] ** 2}


def test_failures_are_recorded_and_resume_skips_finished_cells(tmp_path) -> None:
    CALLS.clear()
    cells = [{"x": 1}, {"x": 2}, {"x": 3, "fail": True}, {"x": 1}]
    records = run_sweep(cells, counting_cell, tmp_path, backend="serial")
    assert [r["status"] for r in records] == ["ok", "ok", "error"]  # the duplicate runs once
    assert records[1]["result"] == {"square": 4}
    assert "ValueError: boom" in records[2]["error"]
    assert len(CALLS) == 3
    CALLS.clear()
    again = run_sweep(cells, counting_cell, tmp_path, backend="serial")
    assert CALLS == [{"x": 3, "fail": True}]  # only the unfinished cell runs again
    assert [r["status"] for r in again] == ["ok", "ok", "error"]
    assert not list((tmp_path / "cells").glob("*.tmp"))
    assert len(load_results(tmp_path)) == 3


def test_process_pool_runs_cells_in_workers(tmp_path) -> None:
    cells = [{"seed": 0, "bound": 0.01}, {"seed": 1, "bound": 0.01}, {"seed": 0, "bound": 0.0, "fail": True}]
    records = run_sweep(cells, rollout_cell, tmp_path, backend="process", workers=2)
    assert [r["status"] for r in records] == ["ok", "ok", "error"]
    assert records[0]["result"] == rollout_cell(cells[0])  # same seed, same numbers, in any process
    stored = json.loads((tmp_path / "cells" / f"{cell_key(cells[1])}.json").read_text())
    assert stored["result"] == records[1]["result"]


def test_ray_backend_matches_the_process_pool(tmp_path) -> None:
    pytest.importorskip("ray")
    cells = [{"seed": 0, "bound": 0.02}, {"seed": 3, "bound": 0.02}]
    on_ray = run_sweep(cells, rollout_cell, tmp_path / "ray", backend="ray", workers=2)
    on_pool = run_sweep(cells, rollout_cell, tmp_path / "pool", backend="process", workers=2)
    assert [r["status"] for r in on_ray] == ["ok", "ok"]
    assert [r["result"] for r in on_ray] == [r["result"] for r in on_pool]


def test_bad_backend(tmp_path) -> None:
    with pytest.raises(ValueError, match="backend must be one of"):
        run_sweep([{"x": 1}], counting_cell, tmp_path, backend="dask")
