"""`BatchedVectorEnv`: Gymnasium's vector conventions (autoreset, seeding, `info`) for the native vector envs.

A subclass implements two methods on row indices of the batch: `_reset_rows(rows, states)` (start new
episodes; returns their observations and the reset info's arrays) and `_step_rows(actions, active)` (one
step of every row of `active`; returns observations, rewards, terminations and the step info's arrays).
This class does the rest as `gymnasium.vector.SyncVectorEnv` does for copies of the single environment:

- `autoreset_mode` (`metadata["autoreset_mode"]`): `NEXT_STEP` (the default) resets an environment at the
  step after its episode ended (that step returns its reset observation, reward 0, neither terminated nor
  truncated, and ignores its action); `SAME_STEP` resets it within the step that ended the episode
  (`info["final_obs"]`, `info["final_info"]`); `DISABLED` leaves it to `reset(options={"reset_mask": m})`.
- Truncation at `max_episode_steps` (the registration's time limit, 200 steps), as `TimeLimit`.
- One generator for the whole batch (`np_random`, seeded by `reset(seed=...)`), as Gymnasium's own vector
  environments do: with `num_envs = 1` it draws what the single environment draws, in the same order.
- `info` as a dict of arrays with a boolean mask `info["_key"]` of the environments that set `key`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

__all__ = ["BatchedVectorEnv", "autoreset_mode_of"]


def autoreset_mode_of(value: Any) -> AutoresetMode:
    """`value` as an `AutoresetMode` (the enum or its string value).

    Raises:
        ValueError: Any other value.
    """
    try:
        return AutoresetMode(value)
    except ValueError:
        allowed = ", ".join(repr(mode.value) for mode in AutoresetMode)
        raise ValueError(
            f"autoreset_mode must be an AutoresetMode or one of {allowed}, got {value!r}"
        ) from None


def check_num_envs(num_envs: Any) -> int:
    """`num_envs` as an int >= 1.

    Raises:
        ValueError: Anything else.
    """
    if isinstance(num_envs, bool) or not (isinstance(num_envs, int | np.integer) and num_envs >= 1):
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    return int(num_envs)


class BatchedVectorEnv(VectorEnv):
    """The autoreset, seeding and `info` of a native vector environment (see the module docstring).

    Subclasses set `num_envs`, the spaces, `metadata` and call `_init_episodes(max_episode_steps,
    autoreset_mode)` in their constructor.
    """

    _observations: np.ndarray

    def _init_episodes(self, max_episode_steps: int | None, autoreset_mode: Any) -> None:
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool)
            or not (isinstance(max_episode_steps, int | np.integer) and max_episode_steps >= 1)
        ):
            raise ValueError(f"max_episode_steps must be None or an integer >= 1, got {max_episode_steps!r}")
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.autoreset_mode = autoreset_mode_of(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        n = self.num_envs
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._autoreset = np.zeros(n, dtype=bool)
        self._all = np.arange(n)
        self._started = False

    # -- to implement ---------------------------------------------------------------------------------------
    def _reset_rows(self, rows: np.ndarray, states: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start new episodes in `rows`: their observations `(len(rows), ...)` and reset info arrays."""
        raise NotImplementedError

    def _step_rows(
        self, actions: Any, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Step every environment where `active`.

        Returns:
            Observations, rewards, terminations and the step info's arrays, all `(B, ...)` (meaningful
            where `active`).
        """
        raise NotImplementedError

    def _own_truncations(self) -> np.ndarray | None:
        """Truncations the environments decide themselves in the last `_step_rows` (`(B,)` bool), or `None`.

        For environments whose episode is not counted in steps of the batch (a self-triggered environment
        counts plant steps); `max_episode_steps` applies besides.
        """
        return None

    # -- gymnasium API ----------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment (or those of `options["reset_mask"]`).

        Args:
            seed: Seeds the batch's one generator (`None`: keep drawing from it).
            options: `"state"`: start states, `(nx,)` for all or `(num_envs, nx)`; `"reset_mask"`: a
                boolean `(num_envs,)` of the environments to reset (the others keep their episode).

        Raises:
            TypeError: A seed that is not an int or `None`.
            ValueError: A bad `"state"` or `"reset_mask"`.
        """
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
            raise TypeError(f"seed must be an int or None (one generator for the batch), got {seed!r}")
        super().reset(seed=None if seed is None else int(seed))
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            rows = self._all
        else:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(f"options['reset_mask'] must be a boolean array of shape ({self.num_envs},)")
            if not self._started and not mask.all():
                raise ValueError("the first reset must reset every environment (no reset_mask)")
            rows = np.flatnonzero(mask)
        states = None
        if "state" in options:
            states = self._start_states(options.pop("state"))[rows]
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; known: 'state', 'reset_mask'")
        obs, info = self._reset_rows(rows, states)
        self._observations[rows] = obs
        self._elapsed[rows] = 0
        self._autoreset[rows] = False
        self._started = True
        return self._observations.copy(), _masked(info, rows, self.num_envs)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every environment (see the module docstring for the autoreset)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        n = self.num_envs
        resetting = self._autoreset if self.autoreset_mode is AutoresetMode.NEXT_STEP else None
        if self.autoreset_mode is AutoresetMode.DISABLED and self._autoreset.any():
            raise RuntimeError(
                "autoreset_mode=DISABLED: reset the environments whose episode ended first "
                f"(reset(options={{'reset_mask': ...}})), rows {np.flatnonzero(self._autoreset).tolist()}"
            )
        any_reset = resetting is not None and resetting.any()
        reset_rows = np.flatnonzero(resetting) if any_reset else self._all[:0]
        reset_info: dict[str, Any] = {}
        if any_reset:
            obs, row_info = self._reset_rows(reset_rows, None)
            self._observations[reset_rows] = obs
            self._elapsed[reset_rows] = 0
            reset_info = _masked(row_info, reset_rows, n)
            active = ~resetting
        else:
            active = np.ones(n, dtype=bool)
        # One silenced floating-point state for the whole step (a diverged state overflows to inf, which the
        # measurements handle; the single environment never warns either).
        with np.errstate(all="ignore"):
            obs, rewards, terminated, step_info = self._step_rows(actions, active)
        if any_reset:
            rewards = np.where(active, rewards, 0.0)
            terminated = terminated & active
            self._elapsed[active] += 1
            self._observations[active] = obs[active]
        else:  # the usual step: every environment stepped
            self._elapsed += 1
            self._observations[:] = obs
        if self.max_episode_steps is None:
            truncated = np.zeros(n, dtype=bool)
        else:
            truncated = self._elapsed >= self.max_episode_steps
        own = self._own_truncations()
        if own is not None:
            truncated = truncated | own
        if any_reset:
            truncated &= active
        infos = _merge(step_info, active, reset_info)
        done = terminated | truncated
        if self.autoreset_mode is AutoresetMode.SAME_STEP and done.any():
            rows = np.flatnonzero(done)
            final_obs = np.empty(n, dtype=object)
            for i in rows:
                final_obs[i] = self._observations[i].copy()
            final_info = {
                key: (value & done if key.startswith("_") else value) for key, value in infos.items()
            }
            obs_reset, row_info = self._reset_rows(rows, None)
            self._observations[rows] = obs_reset
            self._elapsed[rows] = 0
            # As SyncVectorEnv: an environment reset within the step reports its reset info, and the
            # step's in `final_info`.
            infos = _merge(infos, ~done, _masked(row_info, rows, n), masks=True)
            infos.update(final_obs=final_obs, _final_obs=done.copy(), final_info=final_info)
            infos["_final_info"] = done.copy()
            self._autoreset[:] = False
        else:
            self._autoreset = done
        return self._observations.copy(), rewards, terminated, truncated, infos

    # -- helpers ----------------------------------------------------------------------------------------
    def _start_states(self, state: Any) -> np.ndarray:
        """`options["state"]` as `(num_envs, nx)` (one state for all, or one per environment)."""
        nx = self._nx
        x = np.array(state, dtype=float)
        if x.shape == (nx,):
            x = np.tile(x, (self.num_envs, 1))
        if x.shape != (self.num_envs, nx) or not np.all(np.isfinite(x)):
            raise ValueError(
                f"options['state'] must be a finite array of shape ({nx},) or ({self.num_envs}, {nx})"
            )
        return x


def _masked(info: dict[str, np.ndarray], rows: np.ndarray, n: int) -> dict[str, Any]:
    """A reset info of `rows` (arrays over those rows) as a vector info over all `n` environments."""
    out: dict[str, Any] = {}
    mask = np.zeros(n, dtype=bool)
    mask[rows] = True
    for key, value in info.items():
        value = np.asarray(value)
        full = np.zeros((n, *value.shape[1:]), dtype=value.dtype)
        full[rows] = value
        out[key], out["_" + key] = full, mask.copy()
    return out


def _merge(
    step_info: dict[str, Any], active: np.ndarray, reset_info: dict[str, Any], masks: bool = False
) -> dict[str, Any]:
    """The step's info arrays where `active`, the reset info (already masked) elsewhere.

    `masks`: `step_info` is a vector info already (its `_key` masks are and-ed with `active`).
    """
    out: dict[str, Any] = {}
    for key, value in step_info.items():
        if key.startswith("_"):
            continue
        out[key], out["_" + key] = value, step_info["_" + key] & active if masks else active.copy()
    for key, value in reset_info.items():
        if key.startswith("_"):
            continue
        reset_mask = reset_info["_" + key]
        if key in out:
            merged = np.array(out[key], copy=True)
            merged[reset_mask] = value[reset_mask]
            out[key], out["_" + key] = merged, out["_" + key] | reset_mask
        else:
            out[key], out["_" + key] = value, reset_mask.copy()
    return out
