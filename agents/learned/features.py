"""The observation transform of the learned triggers: `TriggerFeatures` and its wrapper.

The same transform runs at training (`TriggerFeaturesWrapper` over the training environments) and in
`LearnedTrigger` (on the raw observation), with the settings saved in the model's metadata.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from etmpc_gym.trigger.env import TriggerEnv

__all__ = ["TriggerFeatures", "TriggerFeaturesWrapper"]


@dataclass(frozen=True)
class TriggerFeatures:
    """The observation transform for learning, used identically at training and by `LearnedTrigger`.

    The raw observation of a `TriggerEnv` mixes scales: states of order 1, prediction errors of 1e-4 to
    1e-2, and the rules' ratios up to 1e30 or `inf`. The features (`2 nx + 7`, float32), in order:

    - `x - x_goal` (nx), with `x_goal` the current goal: the observation's own `obs_slices["goal"]` in a
      goal-conditioned environment (reaching, tracking), else the environment's fixed goal, so that one
      model acts on every task of its robot;
    - `xhat - x` (nx), the prediction error vector;
    - `log10(e + floor)`, the log-scaled prediction error `e = ||x - xhat||`;
    - `plan_age` (`m / N`, in [0, 1]);
    - `distance` `||x - x_goal||` and `log10(distance + floor)`;
    - `slog(ratio_24a)`, `slog(ratio_24b)`, `slog(ratio_19)` with `slog(r) = sign(r) log10(1 + |r|)`
      clipped to `[-ratio_clip, ratio_clip]` (`inf` becomes `+-ratio_clip`, NaN becomes 0), or zeros when
      `ratios=False` (the features keep their size).

    Non-finite entries elsewhere become 0 (a diverged state ends the episode anyway).

    Attributes:
        floor: Added to `e` and the distance before the logarithm (> 0).
        ratio_clip: Clip of the log-scaled ratios (> 0; `log10(1e30) = 30`).
        ratios: Include the rules' ratios.
    """

    floor: float = 1e-6
    ratio_clip: float = 40.0
    ratios: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.floor, int | float) and math.isfinite(self.floor) and self.floor > 0):
            raise ValueError(f"floor must be finite and > 0, got {self.floor!r}")
        if not (
            isinstance(self.ratio_clip, int | float)
            and math.isfinite(self.ratio_clip)
            and self.ratio_clip > 0
        ):
            raise ValueError(f"ratio_clip must be finite and > 0, got {self.ratio_clip!r}")

    @staticmethod
    def size(nx: int) -> int:
        """Number of features for a state of dimension `nx`."""
        return 2 * nx + 7

    @staticmethod
    def names(nx: int) -> list[str]:
        """The features' names, in order."""
        return [
            *(f"x{i}-goal" for i in range(nx)),
            *(f"xhat{i}-x{i}" for i in range(nx)),
            "log10_e",
            "plan_age",
            "distance",
            "log10_distance",
            "slog_ratio_24a",
            "slog_ratio_24b",
            "slog_ratio_19",
        ]

    def transform(self, observation: np.ndarray, slices: Mapping[str, Any], x_goal: np.ndarray) -> np.ndarray:
        """Features of one raw observation `(obs_dim,)` or a batch `(n, obs_dim)`.

        Args:
            observation: Raw `TriggerEnv` observation(s).
            slices: The environment's `obs_slices`; with a `"goal"` entry the goal is read from there.
            x_goal: The goal state of an environment whose observation does not carry one.

        Returns:
            The features, float32, `(..., 2 nx + 7)`.
        """
        obs = np.asarray(observation, dtype=np.float64)
        x = obs[..., slices["x"]]
        goal = obs[..., slices["goal"]] if "goal" in slices else np.asarray(x_goal, dtype=np.float64)
        # One gather of the scalars (e, distance, plan age, the three ratios): this runs at every step of
        # every training environment, where the number of numpy calls, not their size, is the cost.
        scalars = obs[..., [slices[key] for key in _SCALARS]]
        with np.errstate(invalid="ignore", over="ignore"):
            magnitudes = np.abs(scalars[..., :2])  # e, distance
            logs = np.log10(magnitudes + self.floor)
            ratios = scalars[..., 3:]
            if self.ratios:
                # NaN stays NaN through the clip and becomes 0 below; +-inf clips to +-ratio_clip
                scaled = np.clip(
                    np.sign(ratios) * np.log10(1.0 + np.abs(ratios)), -self.ratio_clip, self.ratio_clip
                )
            else:
                scaled = np.zeros_like(ratios)
            features = np.concatenate(
                [
                    x - goal,
                    obs[..., slices["xhat"]] - x,
                    logs[..., :1],
                    scalars[..., 2:3],
                    magnitudes[..., 1:],
                    logs[..., 1:],
                    scaled,
                ],
                axis=-1,
            )
        features[~np.isfinite(features)] = 0.0
        return features.astype(np.float32)

    def single(self, slices: Mapping[str, Any], x_goal: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """`transform` of one raw observation `(obs_dim,)` for fixed `slices` and `x_goal`, faster.

        A training environment transforms one observation per step; `transform`'s dozen array operations on
        a few numbers cost about as much as a hold step of the NMPC. This one reads the observation once as
        Python floats and does the scalar arithmetic in Python, with the same double-precision operations in
        the same order (the logarithms stay numpy's, whose last bit can differ from `math.log10`'s), so its
        features equal `transform`'s bit for bit.

        Args:
            slices: The environment's `obs_slices`; with a `"goal"` entry the goal is read from there.
            x_goal: The goal state of an environment whose observation does not carry one.

        Returns:
            A function of one raw observation that returns its features (float32, `(2 nx + 7,)`).
        """
        x_at, xhat_at = slices["x"], slices["xhat"]
        goal_at = slices.get("goal")
        fixed_goal = np.asarray(x_goal, dtype=np.float64).ravel().tolist()
        e_at, distance_at, age_at, *ratios_at = (int(slices[key]) for key in _SCALARS)
        floor, bound, with_ratios = float(self.floor), float(self.ratio_clip), self.ratios
        log10, isfinite, as_array, float32 = np.log10, math.isfinite, np.array, np.float32

        def features(observation: np.ndarray) -> np.ndarray:
            obs = np.asarray(observation, dtype=np.float64).tolist()
            x, xhat = obs[x_at], obs[xhat_at]
            goal = fixed_goal if goal_at is None else obs[goal_at]
            distance = abs(obs[distance_at])
            ratios = [obs[i] for i in ratios_at]
            # one call for the five logarithms: e and distance (+ floor), then 1 + |ratio|
            logs = log10([abs(obs[e_at]) + floor, distance + floor, *[1.0 + abs(r) for r in ratios]]).tolist()
            values = [a - b for a, b in zip(x, goal, strict=True)]
            values += [a - b for a, b in zip(xhat, x, strict=True)]
            values += [logs[0], obs[age_at], distance, logs[1]]
            for ratio, log in zip(ratios, logs[2:], strict=True):
                if not with_ratios:
                    values.append(0.0)
                    continue
                # np.sign (0.0 for either zero, NaN for NaN), then np.clip (NaN stays, zeros keep their sign)
                scaled = log if ratio > 0.0 else -log if ratio < 0.0 else 0.0 if ratio == 0.0 else ratio
                values.append(bound if scaled > bound else -bound if scaled < -bound else scaled)
            return as_array([v if isfinite(v) else 0.0 for v in values], dtype=float32)

        return features


#: The scalars of the raw observation that the features read, in the order `transform` gathers them.
_SCALARS = ("e", "distance", "plan_age", "ratio_24a", "ratio_24b", "ratio_19")


class TriggerFeaturesWrapper(gym.ObservationWrapper):
    """Replace a trigger environment's raw observation by its `TriggerFeatures`.

    Args:
        env: A `TriggerEnv` or a wrapper of one.
        features: The transform.
    """

    def __init__(self, env: gym.Env, features: TriggerFeatures | None = None) -> None:
        super().__init__(env)
        base = env.unwrapped
        base = getattr(base, "trigger", base)  # a self-triggered twin observes its trigger environment's
        if not isinstance(base, TriggerEnv):
            raise TypeError(f"TriggerFeatures needs a trigger environment, got {type(base).__name__}")
        self.features = features or TriggerFeatures()
        self.slices = base.obs_slices
        self.x_goal = np.array(base.torque_env.cost.x_goal, dtype=float)
        n = TriggerFeatures.size(base.nx)
        self.observation_space = spaces.Box(-np.inf, np.inf, (n,), np.float32)
        self._single = self.features.single(self.slices, self.x_goal)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """The features of `observation` (`TriggerFeatures.single`: those of `transform`)."""
        return self._single(observation)
