"""`WorkerVecEnv`: a vectorised environment whose worker processes each step several environments.

SB3's `SubprocVecEnv` runs one environment per process, so a policy's forward pass serves only as many
environments as there are processes. Here `n_envs` environments are split over `n_workers` processes
(contiguous ranks per worker): one forward pass serves all of them while every core steps its share,
and one message per worker carries its whole share. The results are those of `SubprocVecEnv` with the same
environments, for any number of workers: each environment keeps its rank (its seed is `seed + rank`), is
reset the same way, and the rewards are stacked the same way.

Two options send less through the pipes. With `in_process=True` this process steps the first share itself
while the workers step theirs (on two cores: one worker process instead of two, one message per step
instead of two, and one wake-up of a sleeping process instead of two). With `info_keys` only the named keys
of the step infos are pickled: a trigger environment's info has some thirty keys, numpy arrays among them,
which cost more to pickle and unpickle than a hold step costs to compute.

The workers run `agents.learned.worker`, which imports neither torch nor stable-baselines3: give them
factories that do not either (`agents.learned.make_env_factory`), and preload that module, to spare every
worker (and the forkserver) those imports.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections.abc import Callable, Collection, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from agents.learned.worker import Cloudpickled, as_gymnasium, serve, worker_loop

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


class _LocalShare:
    """A share of environments stepped by the process that owns the `WorkerVecEnv`, behind a worker's pipe.

    `send` only notes the command; `recv` runs it. `WorkerVecEnv` sends every share its command before it
    receives the first answer, so this share runs while the worker processes run theirs.
    """

    def __init__(self, factories: Sequence[Callable[[], gym.Env]], info_keys: frozenset[str] | None) -> None:
        self.envs = [as_gymnasium(factory()) for factory in factories]
        self.info_keys = info_keys
        self._pending: tuple[str, Any] | None = None

    def send(self, message: tuple[str, Any]) -> None:
        cmd, _ = message
        if cmd == "close":
            for env in self.envs:
                env.close()
            return
        self._pending = message

    @property
    def idle(self) -> bool:
        """Whether no command waits for `recv`."""
        return self._pending is None

    def recv(self) -> list[Any]:
        if self._pending is None:
            raise RuntimeError("the local share of a WorkerVecEnv was asked for an answer before a command")
        (cmd, data), self._pending = self._pending, None
        return serve(self.envs, cmd, data, self.info_keys)

    def close(self) -> None:
        """Nothing to release: the environments close with the `close` command."""


class WorkerVecEnv(VecEnv):
    """`len(env_fns)` environments stepped by `n_workers` processes (contiguous ranks per worker).

    Args:
        env_fns: Picklable factories of the environments (one per rank).
        n_workers: Shares of the environments stepped side by side (`None`: `default_workers(len(env_fns))`),
            each by a worker process, except the first with `in_process`.
        start_method: The `multiprocessing` start method (`None`: `"forkserver"` where available, else
            `"spawn"`, as `SubprocVecEnv`: never `fork` a process that holds torch's threads).
        preload: Modules that the forkserver imports once, before it forks the workers, so that every
            worker inherits them instead of importing them itself (`multiprocessing.set_forkserver_preload`;
            it applies only if this process's forkserver is not running yet, and then to every later
            forkserver child of this process too).
        in_process: This process steps the first share itself, after it has sent the other shares their
            actions and before it gathers their results: one process fewer, and that share's results
            never cross a pipe. The results are the same as without (same environments, ranks, seeds).
        info_keys: Keep only these keys of the environments' step infos (`None`: all), so that fewer bytes
            are pickled per step; the VecEnv's own `TimeLimit.truncated` and `terminal_observation` are
            always there. Whoever reads the infos must need no other key.

    Raises:
        ValueError: No factories, or `n_workers` not in `[1, len(env_fns)]`.
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        n_workers: int | None = None,
        start_method: str | None = None,
        preload: Sequence[str] = (),
        *,
        in_process: bool = False,
        info_keys: Collection[str] | None = None,
    ) -> None:
        n_envs = len(env_fns)
        if n_envs < 1:
            raise ValueError("WorkerVecEnv needs at least one environment factory")
        n_workers = default_workers(n_envs) if n_workers is None else n_workers
        self.shares = split_ranks(n_envs, n_workers)
        self.info_keys = None if info_keys is None else frozenset(info_keys)
        self.waiting = False
        self.closed = False
        remote_shares = self.shares[1:] if in_process else self.shares
        self.remotes: list[Any] = []
        self.processes = []
        if remote_shares:
            self._start_workers(env_fns, remote_shares, start_method, preload)
        if in_process:  # built while the workers build theirs
            self.remotes.insert(0, _LocalShare([env_fns[i] for i in self.shares[0]], self.info_keys))
        observation_space, action_space = self._probe_spaces()
        super().__init__(n_envs, observation_space, action_space)

    def _start_workers(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        shares: list[range],
        start_method: str | None,
        preload: Sequence[str],
    ) -> None:
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        if start_method == "forkserver" and preload:
            # `__main__` first, as the default preload (no effect once this process's server runs)
            mp.set_forkserver_preload(list(dict.fromkeys(["__main__", *preload])))
        for share in shares:
            remote, work_remote = ctx.Pipe()
            wrapped = Cloudpickled([env_fns[i] for i in share])
            # daemon: a crashed training process does not leave its workers behind
            process = ctx.Process(
                target=worker_loop, args=(work_remote, remote, wrapped, self.info_keys), daemon=True
            )
            process.start()
            self.remotes.append(remote)
            self.processes.append(process)
            work_remote.close()

    @property
    def n_workers(self) -> int:
        """The number of shares stepped side by side (by the workers, and this process with `in_process`)."""
        return len(self.shares)

    @property
    def in_process(self) -> bool:
        """Whether this process steps the first share."""
        return bool(self.remotes) and isinstance(self.remotes[0], _LocalShare)

    def _probe_spaces(self) -> tuple[gym.Space, gym.Space]:
        self.remotes[0].send(("get_attr", ([0], "observation_space")))
        (observation_space,) = self.remotes[0].recv()
        self.remotes[0].send(("get_attr", ([0], "action_space")))
        (action_space,) = self.remotes[0].recv()
        return observation_space, action_space

    def step_async(self, actions: np.ndarray) -> None:
        """Send each share its actions (a local share steps in `step_wait`)."""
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
        if self.waiting:  # collect the answers still due (a local share that failed owes none)
            for remote in self.remotes:
                if not (isinstance(remote, _LocalShare) and remote.idle):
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
