"""Stepping one environment on the clock, the reference id (Reacher-v5) and a fresh-interpreter JSON probe."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

__all__ = ["REFERENCE", "Runner", "subprocess_json"]

REFERENCE = "Reacher-v5"


class Runner:
    """One environment and its actions, stepped for a fixed number of steps per call."""

    def __init__(self, env_id: str, kwargs: dict, dtype: str, seed: int) -> None:
        import gymnasium as gym

        self.env = gym.make(env_id, **kwargs)
        space = self.env.action_space
        # 1000 torques drawn before the clock starts, then cycled: every environment (Reacher-v5
        # included) gets the same treatment, and the cost of sampling stays out of the measurement.
        rng = np.random.default_rng(seed)
        self.actions = rng.uniform(space.low, space.high, size=(1000, *space.shape)).astype(dtype)
        self.seed = seed

    def rate(self, steps: int) -> float:
        """Steps per second over `steps` steps from a reset (resetting at the end of an episode)."""
        env, actions = self.env, self.actions
        env.reset(seed=self.seed)
        start = time.perf_counter()
        for i in range(steps):
            _, _, terminated, truncated, _ = env.step(actions[i % 1000])
            if terminated or truncated:
                env.reset()
        return steps / (time.perf_counter() - start)


def subprocess_json(code: str) -> dict:
    """Run `code` in a fresh interpreter and parse the JSON of its last printed line."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])
