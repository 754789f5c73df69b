"""The base of the triggering agents, and the `predict` protocol they share with the NMPC controller."""

from __future__ import annotations

import abc
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from etmpc_gym.trigger.env import RECOMPUTE, TriggerEnv

__all__ = ["Policy", "TriggerAgent"]


@runtime_checkable
class Policy(Protocol):
    """Anything that acts through stable-baselines3's `predict`.

    The trigger agents, `etmpc_gym.mpc.controller.NMPCController` and a trained SB3 model all have it:
    `predict(observation, state=None, episode_start=None, deterministic=True) -> (action, state)` for one
    observation (the trigger agents and SB3 models take a batch too); a recurrent policy carries `state`
    from call to call, the others return it unchanged. A policy may also have `reset()` (start an
    episode); the episode runner (`agents.evaluation.run_episode`) calls it when it exists.
    """

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]:
        """Return the action(s) for `observation` and the (recurrent) state."""
        ...


class TriggerAgent(abc.ABC):
    """A policy that answers "hold (0) or recompute (1)" from a `TriggerEnv` observation.

    Subclasses implement `decide(observation) -> bool` for one observation (a class without it cannot be
    instantiated). `predict` follows the `Policy` protocol, accepts one observation or a batch (vector
    environments), and calls `reset` where `episode_start` is set, so
    `stable_baselines3.common.evaluation.evaluate_policy` runs an agent like a trained model.

    Args:
        env: The trigger environment the agent runs on (or any wrapper of one): the agent reads the
            observation layout, the horizon and the time model from it.
    """

    def __init__(self, env: gym.Env) -> None:
        base = env.unwrapped
        if not isinstance(base, TriggerEnv):
            raise TypeError(f"agents run on trigger environments (TriggerEnv), got {type(base).__name__}")
        self.slices = base.obs_slices
        self.horizon = base.horizon
        self.continuous = base.continuous
        self._observes_rules = base.observe_rules

    def _require_rules(self, reader: str) -> None:
        """Refuse an environment made with `observe_rules=False`, whose rules' ratios all read 0.

        Args:
            reader: What reads the ratios, for the message (e.g. `"rule='24'"`).

        Raises:
            ValueError: The environment does not compute the ratios: the agent would decide on zeros.
        """
        if not self._observes_rules:
            raise ValueError(
                f"{reader} reads the rules' ratios: make the environment with observe_rules=True "
                "(the default)"
            )

    def reset(self) -> None:  # noqa: B027 (an optional hook: stateless agents keep the empty one)
        """Start an episode (stateless agents have nothing to forget)."""

    @abc.abstractmethod
    def decide(self, observation: np.ndarray) -> bool:
        """Return `True` to recompute at this observation."""

    def decide_batch(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions (0 or 1) for a batch `(n, obs_dim)`; by default `decide` row by row.

        Agents that evaluate a whole batch at once (a neural policy) override this instead of `predict`.
        """
        return np.array([RECOMPUTE if self.decide(row) else 0 for row in observations], dtype=np.int64)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Return the action(s) for one observation `(obs_dim,)` or a batch `(n, obs_dim)`."""
        obs = np.asarray(observation, dtype=float)
        if episode_start is not None and np.any(episode_start):
            self.reset()
        if obs.ndim == 1:
            return np.int64(self.decide_batch(obs[None], deterministic)[0]), state
        return self.decide_batch(obs, deterministic), state

    def plan_age_steps(self, observation: np.ndarray) -> int:
        """Steps since the last solve, `m`, from the observation."""
        return round(float(observation[self.slices["plan_age"]]) * self.horizon)
