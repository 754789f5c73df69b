"""`ShardedNativeVecEnv`: native vector environments on several cores, one batch per process.

A `NativeVecEnv` steps its whole batch as arrays in one process, so it uses one core. Here the `n_envs`
environments are split into `n_shards` contiguous shares (`agents.learned.vec_env.split_ranks`), each a
`NativeVecEnv` of its own: the first stepped by this process, the others by worker processes, all side by
side. One message per worker and step carries its share's actions; its answer carries the share's
features, rewards, dones and the infos' `info_keys`.

Seeding: `seed(s)` seeds share `k`'s batch with `s + start_k` (`start_k` its first rank), so the run is
the same for the same seed and number of shards, and a single share is exactly `NativeVecEnv` (seed `s`).
Another number of shards draws other episodes (the same in distribution).

The workers build their share from the environment id and its arguments (nothing is pickled but those),
and they import stable-baselines3 (`NativeVecEnv` is one of its `VecEnv`s): a second or two of start-up
per worker.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from collections.abc import Collection, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from agents.learned.features import TriggerFeatures
from agents.learned.native_vec import NativeVecEnv
from agents.learned.vec_env import split_ranks
from agents.learned.worker import serve_commands

__all__ = ["ShardedNativeVecEnv"]


def _shard_loop(remote: Any, parent_remote: Any, options: dict[str, Any]) -> None:
    """A worker: build its share's `NativeVecEnv` and answer `ShardedNativeVecEnv`'s commands."""
    parent_remote.close()
    venv = NativeVecEnv(**options)

    def answer(cmd: str, data: Any) -> Any:
        if cmd == "step":
            venv.step_async(data)
            return venv.step_wait()
        if cmd == "reset":
            if data is not None:
                venv.seed(data)
            return venv.reset(), venv.reset_infos
        if cmd == "get_attr":
            return venv.get_attr(data, [0])[0]
        if cmd == "set_attr":
            return venv.set_attr(*data)
        if cmd == "env_method":
            name, args, kwargs = data
            return venv.env_method(name, *args, indices=[0], **kwargs)[0]
        raise NotImplementedError(f"{cmd!r} is not a command of a ShardedNativeVecEnv worker")

    serve_commands(remote, answer, venv.close)


class ShardedNativeVecEnv(VecEnv):
    """`n_envs` environments of `env_id` as `n_shards` native batches stepped side by side.

    Args:
        env_id: A trigger environment id with a `vector_entry_point`.
        n_envs: The environments in all.
        n_shards: The batches (processes): this process steps the first, a worker process each other one.
        env_kwargs: Arguments of the environments (as `gym.make`'s).
        features: The observation transform (`None`: the default `TriggerFeatures`).
        max_episode_steps: Episode length (`None`: the registered 200 steps).
        info_keys: The step infos' keys copied into SB3's per-environment dicts (`None`: all; they are
            pickled from the workers at every step, so name the ones you read).
        start_method: The workers' `multiprocessing` start method (`None`: `"forkserver"` where available,
            else `"spawn"`; never `fork` a process that holds torch's threads).

    Raises:
        ValueError: `n_shards` not in `[1, n_envs]`, or what `NativeVecEnv` refuses.
    """

    def __init__(
        self,
        env_id: str,
        n_envs: int,
        n_shards: int,
        env_kwargs: Mapping[str, Any] | None = None,
        features: TriggerFeatures | None = None,
        max_episode_steps: int | None = None,
        info_keys: Collection[str] | None = None,
        start_method: str | None = None,
    ) -> None:
        self.shares = split_ranks(n_envs, n_shards)
        options = {
            "env_id": env_id,
            "env_kwargs": dict(env_kwargs or {}),
            "features": features,
            "max_episode_steps": max_episode_steps,
            "info_keys": None if info_keys is None else tuple(info_keys),
        }
        self.remotes: list[Any] = []
        self.processes: list[Any] = []
        self.closed = False
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        for share in self.shares[1:]:  # the workers build while this process builds its own share
            remote, work_remote = ctx.Pipe()
            process = ctx.Process(
                target=_shard_loop, args=(work_remote, remote, {**options, "n_envs": len(share)}), daemon=True
            )
            process.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(process)
        try:
            self.local = NativeVecEnv(**options, n_envs=len(self.shares[0]))
        except BaseException:
            self._stop_workers()
            raise
        super().__init__(n_envs, self.local.observation_space, self.local.action_space)

    @property
    def n_shards(self) -> int:
        """The batches stepped side by side."""
        return len(self.shares)

    def reset(self) -> VecEnvObs:
        """Reset every share; a pending `seed(s)` seeds share `k` with `s + start_k`."""
        seeds = [self._seeds[share.start] if self._seeds else None for share in self.shares]
        for k, seed in enumerate(seeds[1:]):
            self._send(k, ("reset", seed))
        if seeds[0] is not None:
            self.local.seed(seeds[0])
        parts = [(self.local.reset(), self.local.reset_infos)]
        parts += [self._recv(k) for k in range(len(self.remotes))]
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [info for _, infos in parts for info in infos]
        return np.concatenate([obs for obs, _ in parts])

    def step_async(self, actions: np.ndarray) -> None:
        """Send each worker its share's actions; this process's share steps in `step_wait`."""
        actions = np.asarray(actions).reshape(self.num_envs)
        for k, share in enumerate(self.shares[1:]):
            self._send(k, ("step", actions[share.start : share.stop]))
        self.local.step_async(actions[self.shares[0].start : self.shares[0].stop])

    def step_wait(self) -> VecEnvStepReturn:
        """Step this process's share while the workers step theirs; the results in rank order."""
        parts = [self.local.step_wait(), *(self._recv(k) for k in range(len(self.remotes)))]
        obs, rewards, dones, infos = zip(*parts, strict=True)
        return (
            np.concatenate(obs),
            np.concatenate(rewards),
            np.concatenate(dones),
            [info for share_infos in infos for info in share_infos],
        )

    def _send(self, k: int, message: tuple[str, Any]) -> None:
        try:
            self.remotes[k].send(message)
        except (BrokenPipeError, ConnectionResetError) as err:
            raise self._dead(k) from err

    def _recv(self, k: int) -> Any:
        try:
            return self.remotes[k].recv()
        except (EOFError, ConnectionResetError) as err:
            raise self._dead(k) from err

    def _dead(self, k: int) -> RuntimeError:
        """The error of worker `k`'s death, with its environments and exit code."""
        process = self.processes[k]
        process.join(timeout=5)
        share = self.shares[k + 1]
        return RuntimeError(
            f"the worker process of native batch {k + 2} (environments {share.start}..{share.stop - 1}) died "
            f"(exit code {process.exitcode}); its error, if any, is in this process's stderr above"
        )

    def _per_share(self, cmd: str, data: Any) -> list[Any]:
        for k in range(len(self.remotes)):
            self._send(k, (cmd, data))
        return [self._recv(k) for k in range(len(self.remotes))]

    def close(self) -> None:
        """Close every share and join the workers."""
        if self.closed:
            return
        self.local.close()
        self._stop_workers()
        self.closed = True

    def _stop_workers(self) -> None:
        for remote in self.remotes:
            with contextlib.suppress(BrokenPipeError, EOFError, OSError):  # a worker that died already
                remote.send(("close", None))
        for process in self.processes:
            process.join(timeout=30)
            if process.is_alive():
                process.terminate()
        for remote in self.remotes:
            remote.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """The native vector environments do not render."""
        return [None] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """`attr_name` of the batches: that of the share of each environment of `indices`."""
        values = [self.local.get_attr(attr_name, [0])[0], *self._per_share("get_attr", attr_name)]
        return [values[self._share_of(i)] for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set `attr_name` of every batch (it is each batch's: `indices` must be all environments)."""
        if len(list(self._get_indices(indices))) != self.num_envs:
            raise ValueError("a native vector environment's attributes are the batch's: set them for all")
        self.local.set_attr(attr_name, value)
        self._per_share("set_attr", (attr_name, value))

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call `method_name` of every batch once; each share's result for its environments of `indices`."""
        results = [
            self.local.env_method(method_name, *method_args, indices=[0], **method_kwargs)[0],
            *self._per_share("env_method", (method_name, method_args, method_kwargs)),
        ]
        return [results[self._share_of(i)] for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """No environment of a native batch is wrapped."""
        return [False for _ in self._get_indices(indices)]

    def _share_of(self, index: int) -> int:
        return next(k for k, share in enumerate(self.shares) if index in share)
