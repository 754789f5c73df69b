"""Where a training run's wall time goes: environment steps, policy, updates, evaluation.

`StepTimer` wraps a vectorised environment (innermost, under `VecNormalize`, in the training and the
evaluation environments alike, so that SB3's normalisation sync walks both the same way) and adds up the
seconds spent waiting for its steps and resets; `PhaseTimer` is a callback that adds up the rollouts
(everything between `on_rollout_start` and `on_rollout_end`) and the evaluations. The rest of `learn` is
the gradient updates. A background evaluation adds what it costs the training process. The timers only
read `time.perf_counter`: they change no result.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

__all__ = ["PhaseTimer", "StepTimer", "TrainTiming"]


class StepTimer(VecEnvWrapper):
    """A pass-through wrapper that adds up the wall seconds of `step` (from `step_async` to `step_wait`).

    Resets are not counted: SB3 resets once before the rollouts (the environments reset themselves at the
    end of an episode, inside a step).

    Args:
        venv: The vectorised environment.
    """

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.seconds = 0.0
        self._started = 0.0

    def step_async(self, actions: np.ndarray) -> None:
        """Start the clock and the step."""
        self._started = time.perf_counter()
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Wait for the step; stop the clock."""
        result = self.venv.step_wait()
        self.seconds += time.perf_counter() - self._started
        return result

    def reset(self) -> VecEnvObs:
        """Reset (not timed)."""
        return self.venv.reset()


class PhaseTimer(BaseCallback):
    """Note when training starts (after SB3's first reset) and add up the wall seconds of the rollouts."""

    def __init__(self) -> None:
        super().__init__()
        self.training_start = 0.0
        self.rollouts = 0.0
        self._started = 0.0

    def _on_training_start(self) -> None:
        self.training_start = time.perf_counter()

    def _on_rollout_start(self) -> None:
        self._started = time.perf_counter()

    def _on_rollout_end(self) -> None:
        self.rollouts += time.perf_counter() - self._started

    def _on_step(self) -> bool:
        return True


@dataclass(frozen=True)
class TrainTiming:
    """The wall seconds of a training run, by phase.

    Attributes:
        setup: Before the first rollout: the probe environment, the worker processes (their imports and
            NMPCs), the evaluation environment, the model and the first reset.
        env_steps: Waiting for the training environments' steps and resets (the workers' time that the
            training process does not overlap with its own work).
        policy: The rest of the rollouts: the policy's forward passes, the rollout buffer, the
            normalisation and the callbacks other than the evaluation.
        updates: The gradient updates (and SB3's logging), `learn` minus the rollouts.
        evaluation: What the periodic evaluations cost the training process: with `background_eval`
            (the default) saving their candidates and waiting for the last results at the end, else
            their whole time (their environment steps and forward passes, the training waiting).
        learn: From the first rollout to the end of `learn`: `env_steps + policy + updates + evaluation`.
    """

    setup: float
    env_steps: float
    policy: float
    updates: float
    evaluation: float
    learn: float

    def as_dict(self) -> dict[str, float]:
        """The phases as a plain dictionary (for JSON)."""
        return {key: float(value) for key, value in asdict(self).items()}

    def summary(self) -> str:
        """One line: every phase in seconds and as a share of `learn`."""
        parts = [f"setup {self.setup:.1f} s", f"learn {self.learn:.1f} s:"]
        for name in ("env_steps", "policy", "updates", "evaluation"):
            value = getattr(self, name)
            share = 100.0 * value / self.learn if self.learn > 0 else 0.0
            parts.append(f"{name} {value:.1f} s ({share:.0f} %)")
        return " ".join(parts)
