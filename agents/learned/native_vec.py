"""`NativeVecEnv`: a native vector environment of etmpc_gym behind stable-baselines3's `VecEnv` interface.

`gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")` steps the whole batch in this
process as arrays (`etmpc_gym.vector`): one compiled plant call per step, the hold steps as array
operations, the solves one after another through one shared NMPC. This adapter gives SB3 what it expects
of a `VecEnv`, as the usual training environments do (`agents.learned.training.build_env`):

- the observations are the `TriggerFeatures` of the raw ones (`TriggerFeatures.transform` on the batch);
- an episode's end resets the environment within the step (Gymnasium's `SAME_STEP` autoreset, which is
  SB3's convention), with `info["terminal_observation"]` (its features) and `info["TimeLimit.truncated"]`;
- `info["episode"]` at an episode's end holds SB3's statistics (`r` rounded to 6 digits, `l`, `t`), as
  `EpisodeMonitor` (SB3's `Monitor`) adds them;
- of the step infos only `info_keys` are copied into the per-environment dicts SB3 reads.

The batch has one random generator (Gymnasium's convention for native vector environments): `seed(s)`
seeds it with `s`, not every environment with `s + rank` as SB3's other vector environments do, so the
trajectories are not those of `DummyVecEnv` with the same seed (the same in distribution).
"""

from __future__ import annotations

import time
from collections.abc import Collection, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from agents.learned.features import TriggerFeatures

__all__ = ["NativeVecEnv"]


class NativeVecEnv(VecEnv):
    """`n_envs` environments of `env_id` as one native vector environment, for stable-baselines3.

    Args:
        env_id: A trigger environment id with a `vector_entry_point` (the registered trigger ids).
        n_envs: The batch size.
        env_kwargs: Arguments of the environments (as `gym.make`'s).
        features: The observation transform (`None`: the default `TriggerFeatures`).
        max_episode_steps: Episode length (`None`: the registered 200 steps).
        info_keys: The step infos' keys copied into SB3's per-environment dicts (`None`: all).

    Raises:
        ValueError: `env_id` has no native vector environment, or a bad argument of the environments.
    """

    def __init__(
        self,
        env_id: str,
        n_envs: int,
        env_kwargs: Mapping[str, Any] | None = None,
        features: TriggerFeatures | None = None,
        max_episode_steps: int | None = None,
        info_keys: Collection[str] | None = None,
    ) -> None:
        spec = gym.spec(env_id)
        if spec.vector_entry_point is None:
            raise ValueError(f"{env_id} has no native vector environment (vector_entry_point)")
        kwargs = dict(env_kwargs or {})
        if max_episode_steps is not None:
            kwargs["max_episode_steps"] = max_episode_steps
        self.venv = gym.make_vec(
            env_id,
            num_envs=n_envs,
            vectorization_mode="vector_entry_point",
            autoreset_mode=AutoresetMode.SAME_STEP,
            **kwargs,
        )
        base = self.venv.unwrapped
        self.features = features or TriggerFeatures()
        self.slices = base.obs_slices
        self.x_goal = np.array(base.batch.x_goal, dtype=float)
        self.info_keys = None if info_keys is None else tuple(info_keys)
        size = TriggerFeatures.size(base.robot.nx)
        observation_space = spaces.Box(-np.inf, np.inf, (size,), np.float32)
        super().__init__(n_envs, observation_space, base.single_action_space)
        self._actions: np.ndarray | None = None
        self._returns = np.zeros(n_envs)
        self._lengths = np.zeros(n_envs, dtype=np.int64)
        self._t_start = time.time()

    def _features(self, observations: np.ndarray) -> np.ndarray:
        return self.features.transform(observations, self.slices, self.x_goal)

    def reset(self) -> VecEnvObs:
        """Reset every environment; a pending `seed(s)` seeds the batch's generator with `s`."""
        seed = self._seeds[0] if self._seeds else None
        obs, info = self.venv.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self.reset_infos = [self._row_info(info, i) for i in range(self.num_envs)]
        return self._features(obs)

    def step_async(self, actions: np.ndarray) -> None:
        """Keep the actions for `step_wait`."""
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        """Step the batch; ended episodes are reset within the step (SB3's convention)."""
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        self._returns += rewards
        self._lengths += 1
        infos = [self._row_info(info, i) for i in range(self.num_envs)]
        if dones.any():
            final = info["final_obs"]
            final_info = info["final_info"]
            now = round(time.time() - self._t_start, 6)
            for i in np.flatnonzero(dones).tolist():
                row = self._row_info(final_info, i)
                row["terminal_observation"] = self._features(final[i])
                row["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                row["episode"] = {
                    "r": round(float(self._returns[i]), 6),
                    "l": int(self._lengths[i]),
                    "t": now,
                }
                infos[i] = row
            self._returns[dones] = 0.0
            self._lengths[dones] = 0
        return self._features(obs), rewards.astype(np.float32), dones, infos

    def _row_info(self, info: dict[str, Any], i: int) -> dict[str, Any]:
        """Environment `i`'s entries of a vector info (the keys it set, among `info_keys`)."""
        keys = self.info_keys
        if keys is None:
            keys = [k for k in info if not k.startswith("_") and k not in ("final_obs", "final_info")]
        row: dict[str, Any] = {}
        for key in keys:
            mask = info.get("_" + key)
            if key in info and mask is not None and mask[i]:
                value = info[key][i]
                row[key] = value.item() if isinstance(value, np.generic) else value
        return row

    def close(self) -> None:
        """Close the vector environment."""
        self.venv.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """The native vector environments do not render."""
        return [None] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """`attr_name` of the batch (the same for every environment of `indices`)."""
        value = getattr(self.venv.unwrapped, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set `attr_name` of the batch (it is shared: `indices` must be all of them)."""
        if len(list(self._get_indices(indices))) != self.num_envs:
            raise ValueError("a native vector environment's attributes are the batch's: set them for all")
        setattr(self.venv.unwrapped, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call `method_name` of the batch once; its result for every environment of `indices`."""
        result = getattr(self.venv.unwrapped, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """No environment of a native batch is wrapped."""
        return [False for _ in self._get_indices(indices)]
