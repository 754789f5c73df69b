"""Run a policy on a trigger environment for one episode, log every step, and summarise the episode.

The counterpart of stable-baselines3's `evaluate_policy` for the trigger environments: `run_episode`
takes any `Policy` (a trigger agent, a trained SB3 model, an object with `predict`) and records what the
comparison and the benchmark measure; `summarize` turns that record into one row of metrics, against a
periodic NMPC run of the same seed when given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from agents.base import Policy

__all__ = ["EpisodeLog", "run_episode", "summarize"]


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

    def record(self, info: dict, observation: np.ndarray, slices: dict) -> None:
        """Append one step: its `info` and the rules' ratios of the observation after it."""
        self.distance.append(float(info["distance"]))
        self.solved.append(bool(info["solved"]))
        self.forced.append(bool(info["forced"]))
        self.failed.append(bool(info["solve_failed"]))
        self.stage_cost.append(-float(info["reward_cost"]))
        self.constraint_violation.append(float(info["constraint_violation"]))
        self.solve_time.append(float(info["solve_time"]))
        self.check_time.append(float(info["check_time"]))
        self.prediction_error.append(float(info["prediction_error"]))
        self.lhs_24a.append(float(info["L_Zj_e_j"]))
        self.sum_24a.append(float(info["S_j_over_sigma"]))
        self.ratio_24a.append(float(observation[slices["ratio_24a"]]))
        self.ratio_24b.append(float(observation[slices["ratio_24b"]]))
        self.ratio_19.append(float(observation[slices["ratio_19"]]))


def run_episode(env: gym.Env, policy: Policy, seed: int, steps: int | None = None) -> EpisodeLog:
    """Run `policy` on the trigger environment `env` for one episode (or `steps` steps).

    Args:
        env: A trigger environment (or a wrapper of one), reset here with `seed`.
        policy: Any object with `predict(observation) -> (action, state)`; its `reset()`, if it has one,
            is called before the first step.
        seed: The episode's seed.
        steps: Stop after this many steps even if the episode goes on (`None`: until it ends).

    Returns:
        The per-step records.

    Raises:
        TypeError: `policy` has no callable `predict`.
    """
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(
            f"the policy must have predict(observation) -> (action, state), got a {type(policy).__name__}"
        )
    slices = env.unwrapped.obs_slices
    obs, info = env.reset(seed=seed)
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    log = EpisodeLog(initial_distance=float(info["distance"]))
    limit = steps if steps is not None else 10**9
    for _ in range(limit):
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        log.record(info, obs, slices)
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
    out = {"steps": n, "solves": solves, "cost": cost, **_tracking(a, n), **_solving(a, n)}
    if periodic is not None:
        out.update(_against(summarize(periodic), n, solves, cost))
    return out


def _tracking(a: dict[str, np.ndarray], n: int) -> dict[str, float]:
    """How close to the goal the episode stayed, and its state-constraint violations."""
    tail = a["distance"][int(0.8 * n) :]  # empty for an empty episode
    violations = a["constraint_violation"]
    return {
        "rmse": float(np.sqrt(np.mean(a["distance"] ** 2))) if n else math.nan,
        "final_distance": float(a["distance"][-1]) if n else math.nan,
        "ultimate_bound": float(tail.max()) if len(tail) else math.nan,
        "violations": int((violations > 1e-9).sum()),
        "max_violation": float(violations.max()) if n else 0.0,
    }


def _solving(a: dict[str, np.ndarray], n: int) -> dict[str, float]:
    """What the solves cost and how they are spread over the episode."""
    solved = a["solved"].astype(bool)  # an empty list becomes a float array, no valid mask
    solve_times = a["solve_time"][solved]
    instants = np.flatnonzero(solved)
    gaps = np.diff(instants) if len(instants) > 1 else np.array([n])
    return {
        "solve_time_mean": float(solve_times.mean()) if len(solve_times) else 0.0,
        "solve_time_p95": float(np.percentile(solve_times, 95)) if len(solve_times) else 0.0,
        "check_time_mean": float(a["check_time"].mean()) if a["check_time"].size else 0.0,
        "holds_first_20": int(min(n, 20) - solved[:20].sum()),
        "solve_failures": int(a["failed"].sum()),
        "mean_steps_between_solves": float(gaps.mean()),
        "min_steps_between_solves": int(gaps.min()),
    }


def _against(p: dict[str, float], n: int, solves: int, cost: float) -> dict[str, float]:
    """Solves saved and cost ratio against the periodic NMPC summary `p` (per step if lengths differ)."""
    unequal = n != p["steps"]
    # Per step when the lengths differ (the factors cancel when they are equal).
    scale = p["steps"] / n if unequal and n else 1.0
    return {
        "unequal_length": unequal,
        "solves_saved_pct": 100.0 * (1 - scale * solves / p["solves"]) if p["solves"] else math.nan,
        "cost_ratio": scale * cost / p["cost"] if p["cost"] > 0 and n else math.nan,
    }
