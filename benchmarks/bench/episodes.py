"""One scored episode of an agent, on a trigger environment or on its self-triggered twin.

Both give the same row: `agents.evaluation.summarize`'s metrics (per plant step), plus what the
measurement and compute columns need:

- `measurements`: how often the controller measured the state (every step on a trigger environment; once
  per decision on the self-triggered twin);
- `solve_seconds`: the wall time of the episode's solves (`info["solve_time"]`);
- `trigger_seconds`: the trigger's own compute: the environment's check time (plan analysis, candidate
  check) plus the agent's `predict` time on a trigger environment; on the twin the agent's `predict` time
  (the hold certificate), the solves excluded.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from agents.evaluation import EpisodeLog, run_episode, summarize

__all__ = ["TimedAgent", "is_self_triggered", "run_scored_episode"]


class TimedAgent:
    """An agent whose `predict` calls are timed (`seconds`); `reset` passes through and clears the clock."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.seconds = 0.0

    def reset(self) -> None:
        """Clear the clock and reset the agent (if it has a `reset`)."""
        self.seconds = 0.0
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()

    def predict(self, obs: Any, *args: Any, **kwargs: Any) -> tuple[Any, Any]:
        """The agent's `predict`, timed."""
        start = time.perf_counter()
        try:
            return self.inner.predict(obs, *args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start


def is_self_triggered(env: Any) -> bool:
    """Whether `env` is a self-triggered environment (one step is one hold of `k` plant steps)."""
    from etmpc_gym.trigger.self_env import SelfTriggerEnv

    return isinstance(env.unwrapped, SelfTriggerEnv)


def run_scored_episode(env: Any, agent: Any, seed: int, steps: int) -> dict[str, Any]:
    """One episode of `agent` from `seed` (at most `steps` plant steps): its row (module docstring)."""
    timed = TimedAgent(agent)
    if is_self_triggered(env):
        return _self_triggered(env, timed, seed)
    log = run_episode(env, timed, seed, steps)
    row = summarize(log)
    row["measurements"] = row["steps"]
    row["solve_seconds"] = float(np.sum(log.solve_time))
    row["trigger_seconds"] = float(np.sum(log.check_time)) + timed.seconds
    return row


def _self_triggered(env: Any, agent: TimedAgent, seed: int) -> dict[str, Any]:
    """An episode of the self-triggered twin, recorded per plant step like a trigger environment's."""
    obs, _ = env.reset(seed=seed)
    agent.reset()
    dt = env.unwrapped.torque_env.dt
    log = EpisodeLog()
    solves, measurements, input_violations, solve_seconds = 0, 1, 0, 0.0
    while True:
        action, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        n = int(info["steps"])
        solves += int(info["solves"])
        measurements = int(info["measurements"])
        solve_seconds += float(info["solve_time"])
        log.distance += info["distances"].tolist()
        log.solved += [i == 0 for i in range(n)]  # the decision's solve, before its hold
        log.failed += [bool(info["solve_failed"]) and i == 0 for i in range(n)]
        log.forced += [False] * n
        log.stage_cost += (info["stage_costs"] * dt).tolist()  # the trigger environments record L dt
        log.constraint_violation += info["violation_X"].tolist()
        log.solve_time += [float(info["solve_time"]) if i == 0 else 0.0 for i in range(n)]
        log.check_time += [0.0] * n
        input_violations += int(np.sum(info["violation_U"] > 1e-9))
        if terminated or truncated:
            break
    row = summarize(log)
    row["solves"] = solves  # a failed solve may force more than one solve in a decision
    row["measurements"] = measurements
    row["input_violations"] = input_violations
    row["solve_seconds"] = solve_seconds
    row["trigger_seconds"] = agent.seconds
    return row
