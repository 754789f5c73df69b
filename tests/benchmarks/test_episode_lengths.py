"""Episodes of different lengths are compared per step, flagged, and the table shows their length."""

from __future__ import annotations

import pytest

from agents.evaluation import EpisodeLog, summarize
from benchmarks.compare import aggregate, markdown


def _log(steps: int, solves: int, cost_per_step: float) -> EpisodeLog:
    log = EpisodeLog(initial_distance=1.0)
    for k in range(steps):
        log.distance.append(0.1)
        log.solved.append(k < solves)
        log.forced.append(False)
        log.failed.append(False)
        log.stage_cost.append(cost_per_step)
        log.constraint_violation.append(0.0)
        log.solve_time.append(1e-3)
    return log


def test_a_shorter_episode_is_compared_per_step() -> None:
    periodic = _log(57, 57, 1.0)
    short = _log(43, 22, 0.9)  # ended at 43 steps: its totals would look 32 % cheaper
    row = summarize(short, periodic)
    assert row["unequal_length"] and row["steps"] == 43
    assert row["cost_ratio"] == pytest.approx(0.9)
    assert row["solves_saved_pct"] == pytest.approx(100 * (1 - 22 / 43))
    same = summarize(_log(57, 20, 0.9), periodic)
    assert not same["unequal_length"]
    assert same["cost_ratio"] == pytest.approx(0.9) and same["solves_saved_pct"] == pytest.approx(
        100 * (1 - 20 / 57)
    )


def test_the_table_shows_the_episode_length_and_marks_unequal_ones() -> None:
    periodic = _log(57, 57, 1.0)
    rows = []
    for agent, log in (("periodic:1", periodic), ("periodic:2", _log(43, 22, 0.9))):
        row = {"robot": "two_link", "disturbance": "uniform:10", "seed": 0, "agent": agent}
        row.update(summarize(log, periodic))
        rows.append(row)
    text = markdown(aggregate(rows))
    header = text.splitlines()[0]
    assert "| episode length |" in header
    line = next(x for x in text.splitlines() if "periodic:2" in x)
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[3] == "43" and cells[5].endswith("*") and cells[6] == "0.9000 *"
    assert "compared per step" in text
