"""`WorkerVecEnv`: a vectorised environment whose worker processes each step several environments.

SB3's `SubprocVecEnv` runs one environment per process, so a policy's forward pass serves only as many
environments as there are processes. Here `n_envs` environments are split over `n_workers` processes
(contiguous ranks per worker): one forward pass serves all of them while every core steps its share,
and one message per worker carries its whole share. The results are those of `SubprocVecEnv` with the same
environments, for any number of workers: each environment keeps its rank (its seed is `seed + rank`), is
reset the same way, and the rewards are stacked the same way.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import (
    CloudpickleWrapper,
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)
from stable_baselines3.common.vec_env.patch_gym import _patch_env

__all__ = ["WorkerVecEnv", "default_workers", "split_ranks"]


def default_workers(n_envs: int) -> int:
    """Worker processes for `n_envs` environments: one per usable CPU, at most one per environment."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(n_envs, cpus))


def split_ranks(n_envs: int, n_workers: int) -> list[range]:
    """The environment ranks of each worker: contiguous shares whose sizes differ by at most one."""
    if not (isinstance(n_envs, int) and n_envs >= 1):
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    if not (isinstance(n_workers, int) and 1 <= n_workers <= n_envs):
        raise ValueError(f"n_workers must be an integer in [1, n_envs = {n_envs}], got {n_workers!r}")
    base, extra = divmod(n_envs, n_workers)
    bounds = np.cumsum([0] + [base + (w < extra) for w in range(n_workers)])
    return [range(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def _step(env: gym.Env, action: Any) -> tuple[Any, Any, bool, dict[str, Any], dict[str, Any]]:
    """One step of one environment, in SB3's VecEnv convention (as `SubprocVecEnv`'s worker does it)."""
    observation, reward, terminated, truncated, info = env.step(action)
    done = terminated or truncated
    info["TimeLimit.truncated"] = truncated and not terminated
    reset_info: dict[str, Any] = {}
    if done:  # keep the final observation, then reset
        info["terminal_observation"] = observation
        observation, reset_info = env.reset()
    return observation, reward, done, info, reset_info


def _worker(remote: Any, parent_remote: Any, factories: CloudpickleWrapper) -> None:
    """Serve the commands of `WorkerVecEnv` for this worker's environments until `close`."""
    from stable_baselines3.common.env_util import is_wrapped

    parent_remote.close()
    envs = [_patch_env(factory()) for factory in factories.var]
    while True:
        try:
            cmd, data = remote.recv()
        except (EOFError, KeyboardInterrupt):
            break
        if cmd == "step":
            remote.send([_step(env, action) for env, action in zip(envs, data, strict=True)])
        elif cmd == "reset":
            remote.send(
                [
                    env.reset(seed=seed, **({"options": options} if options else {}))
                    for env, (seed, options) in zip(envs, data, strict=True)
                ]
            )
        elif cmd == "get_attr":
            locals_, name = data
            remote.send([envs[i].get_wrapper_attr(name) for i in locals_])
        elif cmd == "has_attr":
            locals_, name = data
            remote.send([_has_attr(envs[i], name) for i in locals_])
        elif cmd == "set_attr":
            locals_, (name, value) = data
            remote.send([setattr(envs[i], name, value) for i in locals_])
        elif cmd == "env_method":
            locals_, (name, args, kwargs) = data
            remote.send([envs[i].get_wrapper_attr(name)(*args, **kwargs) for i in locals_])
        elif cmd == "is_wrapped":
            locals_, wrapper = data
            remote.send([is_wrapped(envs[i], wrapper) for i in locals_])
        elif cmd == "render":
            remote.send([env.render() for env in envs])
        elif cmd == "close":
            for env in envs:
                env.close()
            remote.close()
            break
        else:
            raise NotImplementedError(f"{cmd!r} is not a command of the WorkerVecEnv worker")


def _has_attr(env: gym.Env, name: str) -> bool:
    try:
        env.get_wrapper_attr(name)
    except AttributeError:
        return False
    return True


class WorkerVecEnv(VecEnv):
    """`len(env_fns)` environments stepped by `n_workers` processes (contiguous ranks per worker).

    Args:
        env_fns: Picklable factories of the environments (one per rank).
        n_workers: Worker processes (`None`: `default_workers(len(env_fns))`).
        start_method: The `multiprocessing` start method (`None`: `"forkserver"` where available, else
            `"spawn"`, as `SubprocVecEnv`: never `fork` a process that holds torch's threads).
        preload: Modules that the forkserver imports once, before it forks the workers, so that every
            worker inherits them instead of importing them itself (`multiprocessing.set_forkserver_preload`;
            it applies only if this process's forkserver is not running yet, and then to every later
            forkserver child of this process too).

    Raises:
        ValueError: No factories, or `n_workers` not in `[1, len(env_fns)]`.
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        n_workers: int | None = None,
        start_method: str | None = None,
        preload: Sequence[str] = (),
    ) -> None:
        n_envs = len(env_fns)
        if n_envs < 1:
            raise ValueError("WorkerVecEnv needs at least one environment factory")
        n_workers = default_workers(n_envs) if n_workers is None else n_workers
        self.shares = split_ranks(n_envs, n_workers)
        self.waiting = False
        self.closed = False
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        if start_method == "forkserver" and preload:
            # `__main__` first, as the default preload (no effect once this process's server runs)
            mp.set_forkserver_preload(list(dict.fromkeys(["__main__", *preload])))
        self.remotes, work_remotes = zip(*[ctx.Pipe() for _ in self.shares], strict=True)
        self.processes = []
        for work_remote, remote, share in zip(work_remotes, self.remotes, self.shares, strict=True):
            wrapped = CloudpickleWrapper([env_fns[i] for i in share])
            # daemon: a crashed training process does not leave its workers behind
            process = ctx.Process(target=_worker, args=(work_remote, remote, wrapped), daemon=True)
            process.start()
            self.processes.append(process)
            work_remote.close()
        observation_space, action_space = self._probe_spaces()
        super().__init__(n_envs, observation_space, action_space)

    @property
    def n_workers(self) -> int:
        """The number of worker processes."""
        return len(self.shares)

    def _probe_spaces(self) -> tuple[gym.Space, gym.Space]:
        self.remotes[0].send(("get_attr", ([0], "observation_space")))
        (observation_space,) = self.remotes[0].recv()
        self.remotes[0].send(("get_attr", ([0], "action_space")))
        (action_space,) = self.remotes[0].recv()
        return observation_space, action_space

    def step_async(self, actions: np.ndarray) -> None:
        """Send each worker the actions of its share."""
        for remote, share in zip(self.remotes, self.shares, strict=True):
            remote.send(("step", actions[share.start : share.stop]))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        """Gather the shares' results, in rank order (as `SubprocVecEnv` stacks them)."""
        results = [result for remote in self.remotes for result in remote.recv()]
        self.waiting = False
        obs, rews, dones, infos, self.reset_infos = zip(*results, strict=True)  # type: ignore[assignment]
        return np.stack(obs), np.stack(rews), np.stack(dones), list(infos)

    def reset(self) -> VecEnvObs:
        """Reset every environment (with its pending seed and options), in rank order."""
        for remote, share in zip(self.remotes, self.shares, strict=True):
            remote.send(("reset", [(self._seeds[i], self._options[i]) for i in share]))
        results = [result for remote in self.remotes for result in remote.recv()]
        obs, self.reset_infos = zip(*results, strict=True)  # type: ignore[assignment]
        self._reset_seeds()  # seeds and options apply to one reset only
        self._reset_options()
        return np.stack(obs)

    def close(self) -> None:
        """Close the environments and join the workers."""
        if self.closed:
            return
        if self.waiting:
            for remote in self.remotes:
                remote.recv()
        for remote in self.remotes:
            remote.send(("close", None))
        for process in self.processes:
            process.join()
        for remote in self.remotes:  # else the sockets stay open until garbage collection
            remote.close()
        self.closed = True

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Every environment's `render()`, in rank order."""
        for remote in self.remotes:
            remote.send(("render", None))
        return [image for remote in self.remotes for image in remote.recv()]

    def _ask(self, cmd: str, payload: Any, indices: VecEnvIndices) -> list[Any]:
        """Send `cmd` to the workers of `indices` (with their local indices); the answers in that order."""
        wanted = list(self._get_indices(indices))
        per_worker: dict[int, list[int]] = {}
        for index in wanted:
            worker = next(w for w, share in enumerate(self.shares) if index in share)
            per_worker.setdefault(worker, []).append(index)
        for worker, members in per_worker.items():
            local = [i - self.shares[worker].start for i in members]
            self.remotes[worker].send((cmd, (local, payload)))
        answers: dict[int, Any] = {}
        for worker, members in per_worker.items():
            answers.update(zip(members, self.remotes[worker].recv(), strict=True))
        return [answers[i] for i in wanted]

    def has_attr(self, attr_name: str) -> bool:
        """Whether every environment has `attr_name`."""
        return all(self._ask("has_attr", attr_name, None))

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """`attr_name` of the environments of `indices`."""
        return self._ask("get_attr", attr_name, indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set `attr_name` of the environments of `indices`."""
        self._ask("set_attr", (attr_name, value), indices)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call `method_name` of the environments of `indices`."""
        return self._ask("env_method", (method_name, method_args, method_kwargs), indices)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """Whether the environments of `indices` are wrapped in `wrapper_class`."""
        return self._ask("is_wrapped", wrapper_class, indices)
