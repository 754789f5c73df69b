"""Triggering policies for the recompute-or-hold environments of etmpc_gym.

Every agent is built from the trigger environment it runs on and has stable-baselines3's
`predict(observation, state=None, episode_start=None, deterministic=True)` (the `Policy` protocol, which
`etmpc_gym.mpc.controller.NMPCController` follows too) and a `reset()`. `agents.evaluation.run_episode`
runs any `Policy` for one episode and `summarize` scores it; `agents.specs` names agents by a string.

- `PeriodicMPC(env, period=1)`: standard NMPC; `period=k` recomputes every k steps.
- `EventTriggeredMPC(env, rule="discrete" | "continuous", sigma=0.5)`: the paper's rules.
- `ThresholdTrigger(env, epsilon)`: recompute when `||x - xhat|| > epsilon`.
- `RandomTrigger(env, p)`: a sanity baseline.
- `LearnedTrigger(env, path)`: a policy trained by `agents.learned.train` (needs the `rl` extra; loaded
  on first access, so that `import agents` does not import torch; the package `agents.learned` trains it).
"""

from __future__ import annotations

from typing import Any

from agents.base import Policy, TriggerAgent
from agents.event_triggered import EventTriggeredMPC
from agents.periodic import PeriodicMPC
from agents.self_triggered import FixedHoldMPC, SelfTriggeredMPC
from agents.threshold import RandomTrigger, ThresholdTrigger

#: Marks the package as etmpc_gym's (`etmpc_gym.installation.require`).
__etmpc_gym__ = True

__all__ = [
    "EventTriggeredMPC",
    "FixedHoldMPC",
    "LearnedTrigger",
    "PeriodicMPC",
    "Policy",
    "RandomTrigger",
    "SelfTriggeredMPC",
    "ThresholdTrigger",
    "TriggerAgent",
]


def __getattr__(name: str) -> Any:
    """Import `LearnedTrigger` (stable-baselines3, torch) only when it is asked for."""
    if name == "LearnedTrigger":
        from agents.learned import LearnedTrigger

        return LearnedTrigger
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
