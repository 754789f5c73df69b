"""The training's own SB3 callbacks: the best model, the held-out evaluations, the episode statistics."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from agents.learned.storage import save_model

__all__ = ["EpisodeStats", "HeldOutEval", "SaveBest"]


class SaveBest(BaseCallback):
    """Called by `EvalCallback` on a new best: save model, normalisation statistics and metadata."""

    def __init__(self, directory: Path, metadata: dict[str, Any]) -> None:
        super().__init__()
        self.directory = directory
        self.metadata = metadata

    def _on_step(self) -> bool:
        best = float(self.parent.best_mean_reward) if self.parent is not None else math.nan
        save_model(self.model, self.directory, {**self.metadata, "best_mean_reward": best})
        return True


class HeldOutEval(EvalCallback):
    """`EvalCallback` that reseeds the evaluation environment before every evaluation.

    Every evaluation then plays the same held-out episodes, so "best" compares models, not luck.
    """

    def __init__(self, *args: Any, eval_seed: int, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.eval_seed = eval_seed
        #: Wall seconds spent in the evaluations (all of them during the rollouts).
        self.seconds = 0.0

    @property
    def seconds_in_rollouts(self) -> float:
        """The evaluations' seconds during the rollouts: all of them."""
        return self.seconds

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return super()._on_step()
        start = time.perf_counter()
        self.eval_env.seed(self.eval_seed)
        result = super()._on_step()
        self.seconds += time.perf_counter() - start
        return result


class EpisodeStats(BaseCallback):
    """Log solves and closed-loop cost per finished training episode (`rollout/ep_solves`, `ep_cost`)."""

    def _on_training_start(self) -> None:
        self._cost = np.zeros(self.training_env.num_envs)

    def _on_step(self) -> bool:
        for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"], strict=True)):
            self._cost[i] -= float(info.get("reward_cost", 0.0))
            if done:
                self.logger.record_mean("rollout/ep_solves", float(info.get("n_solves", math.nan)))
                self.logger.record_mean("rollout/ep_cost", float(self._cost[i]))
                self._cost[i] = 0.0
        return True
