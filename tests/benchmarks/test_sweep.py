from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.sweep import RAY_RETRIES, cell_key, load_results, run_sweep
from tests.benchmarks.faulty_cells import dying_cell

CALLS: list[dict] = []


def rollout_cell(cell: dict) -> dict:
    """A real, deterministic cell: a short PD rollout of the 2-link arm under a seeded disturbance."""
    import gymnasium as gym

    import etmpc_gym  # noqa: F401

    if cell.get("fail"):
        raise RuntimeError("this cell fails on purpose")
    if cell.get("kill"):
        import os
        import signal

        os.kill(os.getpid(), signal.SIGKILL)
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
    cells = [{"seed": 0, "bound": 0.02}, {"seed": 3, "bound": 0.02}, {"kill": True}]
    on_ray = run_sweep(cells, rollout_cell, tmp_path / "ray", backend="ray", workers=2)
    on_pool = run_sweep(cells, rollout_cell, tmp_path / "pool", backend="process", workers=2)
    assert [r["status"] for r in on_ray] == ["ok", "ok", "error"]
    assert [r["result"] for r in on_ray[:2]] == [r["result"] for r in on_pool[:2]]
    # a worker killed on every try is reported after Ray's last retry; the other cells finish
    assert f"after {RAY_RETRIES} retries" in on_ray[2]["error"]
    assert "killed by SIGKILL" in on_pool[2]["error"]


def test_bad_backend(tmp_path) -> None:
    with pytest.raises(ValueError, match="backend must be one of"):
        run_sweep([{"x": 1}], counting_cell, tmp_path, backend="dask")


FAULTS = ("sigkill", "sigsegv", "exit", "systemexit", "not_json")
EXPECTED = {
    "sigkill": "killed by SIGKILL",
    "sigsegv": "killed by SIGSEGV",
    "exit": "exited with code 3",
    "systemexit": "SystemExit: 4",
    "not_json": "must be JSON-like, got object",
}


def test_dying_workers_cost_only_their_own_cells(tmp_path) -> None:
    cells = []
    for i, how in enumerate(FAULTS):  # each fault between two normal cells that are running beside it
        cells += [{"how": "ok", "x": 2 * i, "sleep": 0.3}, {"how": how}, {"how": "ok", "x": 2 * i + 1}]
    cells.append({"how": "numpy", "x": 10})
    records = run_sweep(cells, dying_cell, tmp_path, backend="process", workers=2)
    normal = [r for r in records if r["cell"]["how"] in ("ok", "numpy")]
    assert [r["status"] for r in normal] == ["ok"] * len(normal)
    assert sorted(r["result"]["x"] for r in normal) == list(range(2 * len(FAULTS) + 1))
    assert normal[-1]["result"]["numpy"] == [10.0, 10.0]
    for record in records:
        how = record["cell"]["how"]
        if how in EXPECTED:
            assert record["status"] == "error", how
            assert EXPECTED[how] in record["error"], (how, record["error"])
    # every record is on disk, and a rerun runs only the failed cells again
    assert len(load_results(tmp_path)) == len(cells)
    again = run_sweep(cells, dying_cell, tmp_path, backend="process", workers=2)
    assert [r["seconds"] for r in again if r["status"] == "ok"] == [r["seconds"] for r in normal]


def test_serial_backend_records_systemexit_and_non_json(tmp_path) -> None:
    cells = [{"how": "systemexit"}, {"how": "not_json"}, {"how": "ok", "x": 1}]
    records = run_sweep(cells, dying_cell, tmp_path, backend="serial")
    assert [r["status"] for r in records] == ["error", "error", "ok"]
    assert "SystemExit" in records[0]["error"] and "JSON-like" in records[1]["error"]


@pytest.mark.parametrize(
    "record",
    [
        '{"status": "ok"}',  # no result
        '{"status": "ok", "result": {"square": 99}',  # truncated
        "",  # a 0-byte file
        '{"status": "ok", "result": {"square": 99}, "cell": {"x": 5}}',  # another cell's record
        "[1, 2]",
    ],
)
def test_corrupt_or_partial_records_are_recomputed(tmp_path, record) -> None:
    CALLS.clear()
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / f"{cell_key({'x': 2})}.json").write_text(record)
    [again] = run_sweep([{"x": 2}], counting_cell, tmp_path, backend="serial")
    assert CALLS == [{"x": 2}] and again["status"] == "ok" and again["result"] == {"square": 4}


def test_a_failed_write_leaves_no_partial_file(tmp_path, monkeypatch) -> None:
    from pathlib import Path

    from benchmarks.sweep import write_atomic

    target = tmp_path / "out.json"
    target.write_text("old")

    def full_disk(self, data, *args, **kwargs):
        with open(self, "w") as handle:
            handle.write(data[:3])
        raise OSError(28, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_atomic(target, "new contents")
    monkeypatch.undo()
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_a_figure_that_fails_half_way_leaves_the_old_file(tmp_path) -> None:
    from benchmarks.sweep import atomic_output

    target = tmp_path / "pareto.png"
    target.write_bytes(b"old figure")
    with pytest.raises(OSError, match="No space left"), atomic_output(target) as partial:
        partial.write_bytes(b"half a fig")
        raise OSError(28, "No space left on device")
    assert target.read_bytes() == b"old figure"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pareto.png"]
    with atomic_output(target) as partial:
        partial.write_bytes(b"new figure")
    assert target.read_bytes() == b"new figure"
