"""Shared pieces of the benchmarks: run an agent on a trigger environment, log and summarise it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

LOGGED = ("distance", "constraint_violation", "solve_time", "ratio_24a", "ratio_24b", "ratio_19")


@dataclass
class EpisodeLog:
    """Per-step records of one episode on a trigger environment."""

    distance: list[float] = field(default_factory=list)
    solved: list[bool] = field(default_factory=list)
    forced: list[bool] = field(default_factory=list)
    failed: list[bool] = field(default_factory=list)
    stage_cost: list[float] = field(default_factory=list)
    constraint_violation: list[float] = field(default_factory=list)
    solve_time: list[float] = field(default_factory=list)
    check_time: list[float] = field(default_factory=list)
    prediction_error: list[float] = field(default_factory=list)
    lhs_24a: list[float] = field(default_factory=list)
    sum_24a: list[float] = field(default_factory=list)
    ratio_24a: list[float] = field(default_factory=list)
    ratio_24b: list[float] = field(default_factory=list)
    ratio_19: list[float] = field(default_factory=list)
    initial_distance: float = math.nan

    def as_arrays(self) -> dict[str, np.ndarray]:
        """Every per-step list as a numpy array."""
        return {k: np.asarray(v) for k, v in self.__dict__.items() if isinstance(v, list)}


def run_episode(env: Any, agent: Any, seed: int, steps: int | None = None) -> EpisodeLog:
    """Run `agent` on the trigger environment `env` for one episode (or `steps` steps)."""
    base = env.unwrapped
    slices = base.obs_slices
    obs, info = env.reset(seed=seed)
    agent.reset()
    log = EpisodeLog(initial_distance=float(info["distance"]))
    limit = steps if steps is not None else 10**9
    for _ in range(limit):
        action, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        log.distance.append(float(info["distance"]))
        log.solved.append(bool(info["solved"]))
        log.forced.append(bool(info["forced"]))
        log.failed.append(bool(info["solve_failed"]))
        log.stage_cost.append(-float(info["reward_cost"]))
        log.constraint_violation.append(float(info["constraint_violation"]))
        log.solve_time.append(float(info["solve_time"]))
        log.check_time.append(float(info["check_time"]))
        log.prediction_error.append(float(info["prediction_error"]))
        log.lhs_24a.append(float(info["L_Zj_e_j"]))
        log.sum_24a.append(float(info["S_j_over_sigma"]))
        log.ratio_24a.append(float(obs[slices["ratio_24a"]]))
        log.ratio_24b.append(float(obs[slices["ratio_24b"]]))
        log.ratio_19.append(float(obs[slices["ratio_19"]]))
        if terminated or truncated:
            break
    return log


def summarize(log: EpisodeLog, periodic: EpisodeLog | None = None) -> dict[str, float]:
    """The comparison metrics of one episode (against the periodic NMPC run when given).

    Against periodic NMPC, `solves_saved_pct` and `cost_ratio` compare totals when both episodes have
    the same length, and per step (solves per step, cost per step) when they do not (an episode that
    ended early, e.g. diverged, must not look cheap); `unequal_length` flags those rows.
    """
    a = log.as_arrays()
    n = len(a["distance"])
    solves = int(a["solved"].sum())
    cost = float(a["stage_cost"].sum())
    tail = a["distance"][int(0.8 * n) :]  # empty for an empty episode
    solve_times = a["solve_time"][a["solved"]]
    instants = np.flatnonzero(a["solved"])
    gaps = np.diff(instants) if len(instants) > 1 else np.array([n])
    violations = a["constraint_violation"]
    out = {
        "steps": n,
        "solves": solves,
        "cost": cost,
        "rmse": float(np.sqrt(np.mean(a["distance"] ** 2))) if n else math.nan,
        "final_distance": float(a["distance"][-1]) if n else math.nan,
        "ultimate_bound": float(tail.max()) if len(tail) else math.nan,
        "violations": int((violations > 1e-9).sum()),
        "max_violation": float(violations.max()) if n else 0.0,
        "solve_time_mean": float(solve_times.mean()) if len(solve_times) else 0.0,
        "solve_time_p95": float(np.percentile(solve_times, 95)) if len(solve_times) else 0.0,
        "check_time_mean": float(a["check_time"].mean()) if n else 0.0,
        "holds_first_20": int(min(n, 20) - a["solved"][:20].sum()),
        "solve_failures": int(a["failed"].sum()),
        "mean_steps_between_solves": float(gaps.mean()),
        "min_steps_between_solves": int(gaps.min()),
    }
    if periodic is not None:
        p = summarize(periodic)
        unequal = n != p["steps"]
        # Per step when the lengths differ (the factors cancel when they are equal).
        scale = p["steps"] / n if unequal and n else 1.0
        out["unequal_length"] = unequal
        out["solves_saved_pct"] = 100.0 * (1 - scale * solves / p["solves"]) if p["solves"] else math.nan
        out["cost_ratio"] = scale * cost / p["cost"] if p["cost"] > 0 and n else math.nan
    return out
