"""The score of `etmpc bench` (`SCORE_DOC`): per episode against periodic NMPC, bootstrap intervals.

Beside the score, each episode gets the measurements saved (self-triggered agents measure once per hold)
and the trigger's own compute time as a fraction of the solve time it saves (`trigger_fraction`); each
agent the interquartile mean of its episode scores with a stratified bootstrap interval
(`benchmarks.bench.statistics`), and each task the NMPC's design the cells ran.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.bench.statistics import iqm, stratified_bootstrap_ci
from benchmarks.bench.tasks import TaskSet

__all__ = ["QualityTolerance", "bootstrap_ci", "score_episode", "scorecard"]

_BOOTSTRAP = 2000  # resamples, as SCORE_DOC says


@dataclass(frozen=True)
class QualityTolerance:
    """What counts as the control quality of periodic NMPC (from the task set)."""

    cost: float
    bound: float


def score_episode(row: dict[str, Any], base: dict[str, Any], tol: QualityTolerance) -> dict[str, Any]:
    """The per-episode metrics against periodic NMPC on the same seed, and the score (`SCORE_DOC`)."""
    n, nb = row["steps"], base["steps"]
    scale = nb / n if n and n != nb else 1.0  # per step when the lengths differ
    saved = 100.0 * (1 - scale * row["solves"] / base["solves"]) if base["solves"] else math.nan
    cost_ratio = scale * row["cost"] / base["cost"] if base["cost"] > 0 and n else math.inf
    bound_ratio = row["ultimate_bound"] / base["ultimate_bound"] if base["ultimate_bound"] > 0 else math.inf
    extra_violations = max(0, row["violations"] - base["violations"])
    measured, measured_base = row.get("measurements", n), base.get("measurements", nb)
    measurements_saved = 100.0 * (1 - scale * measured / measured_base) if measured_base else None
    saved_seconds = base.get("solve_seconds", math.nan) - row.get("solve_seconds", math.nan)
    trigger = row.get("trigger_seconds", math.nan)
    # the trigger's compute per solve-second it saves (None when it saves no solve time, or is not timed)
    trigger_fraction = trigger / saved_seconds if saved_seconds > 0 and math.isfinite(trigger) else None
    quality_ok = bool(
        n == nb and cost_ratio <= tol.cost and bound_ratio <= tol.bound and extra_violations == 0
    )
    return {
        "seed": row["seed"],
        "solves": row["solves"],
        "solves_saved_pct": saved,
        "measurements_saved_pct": measurements_saved,
        "trigger_fraction": trigger_fraction,
        "cost_ratio": cost_ratio,
        "bound_ratio": bound_ratio,
        "violations": row["violations"],
        "extra_violations": extra_violations,
        "failures": row["solve_failures"] + int(n != nb),
        "solve_ms": 1e3 * row["solve_time_mean"],
        "check_ms": 1e3 * row["check_time_mean"],
        "quality_ok": quality_ok,
        "score": saved if quality_ok else saved - 100.0,
    }


def bootstrap_ci(values: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean of `values` (`_BOOTSTRAP` resamples)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        mean = float(np.mean(values)) if len(values) else math.nan
        return mean, mean
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(values), (_BOOTSTRAP, len(values)))
    means = values[picks].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


_METRICS = ("score", "solves_saved_pct", "cost_ratio", "bound_ratio", "solve_ms", "check_ms")
#: Metrics averaged over the episodes where they are defined (NaN elsewhere), without an interval.
_NAN_METRICS = ("measurements_saved_pct", "trigger_fraction")


def _nanmean(values: list[float | None]) -> float | None:
    """The mean of the finite values, `None` (JSON's null, which round-trips) when there is none."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def scorecard(
    taskset: TaskSet, baseline: dict[str, list[dict]], cells: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """The scorecard of one agent: per task and overall (`SCORE_DOC`).

    A set that carries `STATISTICS_DOC` gets its overall interval stratified by task.

    Args:
        taskset: The task set.
        baseline: Periodic NMPC's episode rows per task name.
        cells: The agent's cell result per task name (`run_cell`'s return).
    """
    tol = QualityTolerance(taskset.cost_tolerance, taskset.bound_tolerance)
    tasks: dict[str, Any] = {}
    per_seed = np.zeros((len(taskset.seeds), len(taskset.tasks)))  # n/a tasks count 0
    for j, task in enumerate(taskset.tasks):
        result = cells[task.name]
        if result["status"] != "ok":
            tasks[task.name] = {"status": "n/a", "reason": result["reason"]}
            continue
        by_seed = {row["seed"]: row for row in baseline[task.name]}
        episodes = [score_episode(row, by_seed[row["seed"]], tol) for row in result["episodes"]]
        summary: dict[str, Any] = {"status": "ok", "episodes": episodes}
        for name in _METRICS:
            values = np.array([e[name] for e in episodes], dtype=float)
            summary[name] = {"mean": float(values.mean()), "ci95": list(bootstrap_ci(values))}
        for name in _NAN_METRICS:
            summary[name] = {"mean": _nanmean([e[name] for e in episodes])}
        if "design" in result:
            summary["design"] = result["design"]
        summary["quality_ok"] = sum(e["quality_ok"] for e in episodes)
        summary["violations"] = sum(e["violations"] for e in episodes)
        summary["failures"] = sum(e["failures"] for e in episodes)
        tasks[task.name] = summary
        per_seed[:, j] = [e["score"] for e in episodes]
    ok = [t for t in tasks.values() if t["status"] == "ok"]
    if taskset.statistics is not None and per_seed.size:
        interval = stratified_bootstrap_ci(per_seed, lambda m: float(m.mean()), _BOOTSTRAP)
    else:  # v0/v1: seeds resampled jointly across tasks
        interval = bootstrap_ci(per_seed.mean(axis=1) if per_seed.size else per_seed)
    overall: dict[str, Any] = {
        "score": {"mean": float(per_seed.mean()), "ci95": list(interval)},
        "iqm": (
            {"value": iqm(per_seed), "ci95": list(stratified_bootstrap_ci(per_seed, iqm, _BOOTSTRAP))}
            if per_seed.size
            else {"value": math.nan, "ci95": [math.nan, math.nan]}
        ),
        "applicable": len(ok),
        "tasks": len(taskset.tasks),
        "violations": sum(t["violations"] for t in ok),
        "failures": sum(t["failures"] for t in ok),
        "quality_ok": sum(t["quality_ok"] for t in ok),
        "episodes": len(ok) * len(taskset.seeds),
    }
    for name in _METRICS[1:]:
        overall[name] = float(np.mean([t[name]["mean"] for t in ok])) if ok else math.nan
    for name in _NAN_METRICS:
        overall[name] = _nanmean([t[name]["mean"] for t in ok])
    return {"overall": overall, "tasks": tasks}
