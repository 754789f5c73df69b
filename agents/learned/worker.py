"""What a `WorkerVecEnv` worker process runs: its environments' factory, their monitor and its command loop.

A worker only steps environments, so this module imports neither torch nor stable-baselines3 (whose
package imports torch): a worker started from it, and the forkserver that preloads it, skip those imports,
seconds of CPU per process on a machine whose cores the training shares. The training process uses the
same functions for the share that it steps itself (`WorkerVecEnv(in_process=True)`).

- `build_env`: one training environment (`gym.make`, `EpisodeMonitor`, `TriggerFeaturesWrapper`), the
  target of `agents.learned.make_env_factory`;
- `EpisodeMonitor`: the episode statistics of SB3's `Monitor` (the same `info["episode"]`) without SB3;
- `serve` / `worker_loop`: the answer to one command of `WorkerVecEnv`, and the loop of a worker process.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import cloudpickle
import gymnasium as gym

from agents.learned.features import TriggerFeatures, TriggerFeaturesWrapper
from etmpc_gym.errors import GuaranteeWarning

__all__ = [
    "Cloudpickled",
    "EpisodeMonitor",
    "build_env",
    "serve",
    "serve_commands",
    "step_env",
    "worker_loop",
]


class EpisodeMonitor(gym.Wrapper):
    """Adds SB3's episode statistics to the info of an episode's last step, as SB3's `Monitor` does.

    `info["episode"] = {"r": return (rounded to 6 digits), "l": length, "t": seconds since construction}`,
    computed as `stable_baselines3.common.monitor.Monitor` computes it (without its CSV log), which SB3's
    training reads (`ep_info_buffer`, `rollout/ep_rew_mean`). SB3's `evaluate_policy` looks for its own
    `Monitor` class, so evaluation environments keep that one (`build_env(monitor=...)`).
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.t_start = time.time()
        self.rewards: list[float] = []
        self.needs_reset = True

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the environment and the episode's rewards."""
        self.rewards = []
        self.needs_reset = False
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Step; at the end of an episode add its statistics to the info.

        Raises:
            RuntimeError: The episode ended and the environment was not reset since.
        """
        if self.needs_reset:
            raise RuntimeError("Tried to step environment that needs reset")
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.rewards.append(float(reward))
        if terminated or truncated:
            self.needs_reset = True
            ep_rew, ep_len = sum(self.rewards), len(self.rewards)
            info["episode"] = {"r": round(ep_rew, 6), "l": ep_len, "t": round(time.time() - self.t_start, 6)}
        return observation, reward, terminated, truncated, info


def build_env(
    env_id: str,
    env_kwargs: dict[str, Any],
    features: TriggerFeatures,
    max_episode_steps: int | None,
    monitor: Callable[[gym.Env], gym.Env] | None = None,
) -> gym.Env:
    """One training environment: `gym.make(env_id)` under a monitor, with the features as observation.

    Args:
        env_id: A registered trigger environment id.
        env_kwargs: Arguments of `gym.make`.
        features: The observation transform.
        max_episode_steps: Episode length (`None`: the registered one).
        monitor: The episode statistics' wrapper (`None`: `EpisodeMonitor`).
    """
    import etmpc_gym  # noqa: F401  (registers the ids in a fresh worker process)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # robust bound and tightening cap warnings
        env = gym.make(env_id, max_episode_steps=max_episode_steps, **env_kwargs)
    return TriggerFeaturesWrapper((monitor or EpisodeMonitor)(env), features)


class Cloudpickled:
    """A value pickled with cloudpickle (lambdas, closures), as SB3's `CloudpickleWrapper`, without SB3."""

    def __init__(self, value: Any) -> None:
        self.value = value

    def __getstate__(self) -> bytes:
        return cloudpickle.dumps(self.value)

    def __setstate__(self, state: bytes) -> None:
        self.value = cloudpickle.loads(state)


def as_gymnasium(env: Any) -> gym.Env:
    """`env` itself if it is a Gymnasium environment, else SB3's conversion of a gym one (`_patch_env`)."""
    if isinstance(env, gym.Env):
        return env
    from stable_baselines3.common.vec_env.patch_gym import _patch_env  # only for a gym (not gymnasium) env

    return _patch_env(env)


def step_env(
    env: gym.Env, action: Any, info_keys: frozenset[str] | None = None
) -> tuple[Any, Any, bool, dict[str, Any], dict[str, Any]]:
    """One step of one environment, in SB3's VecEnv convention (as `SubprocVecEnv`'s worker does it).

    With `info_keys`, the step's info keeps only those of its keys (and the two that the VecEnv adds).
    """
    observation, reward, terminated, truncated, info = env.step(action)
    if info_keys is not None:
        info = {key: value for key, value in info.items() if key in info_keys}
    done = terminated or truncated
    info["TimeLimit.truncated"] = truncated and not terminated
    reset_info: dict[str, Any] = {}
    if done:  # keep the final observation, then reset
        info["terminal_observation"] = observation
        observation, reset_info = env.reset()
    return observation, reward, done, info, reset_info


def serve(envs: list[gym.Env], cmd: str, data: Any, info_keys: frozenset[str] | None) -> list[Any]:
    """The answer of a share of environments to one command of `WorkerVecEnv` (all but `close`)."""
    if cmd == "step":
        return [step_env(env, action, info_keys) for env, action in zip(envs, data, strict=True)]
    if cmd == "reset":
        return [
            env.reset(seed=seed, **({"options": options} if options else {}))
            for env, (seed, options) in zip(envs, data, strict=True)
        ]
    if cmd == "render":
        return [env.render() for env in envs]
    if cmd not in _QUERIES:
        raise NotImplementedError(f"{cmd!r} is not a command of the WorkerVecEnv worker")
    locals_, payload = data
    return [_QUERIES[cmd](envs[i], payload) for i in locals_]


def _env_method(env: gym.Env, call: tuple[str, tuple[Any, ...], dict[str, Any]]) -> Any:
    name, args, kwargs = call
    return env.get_wrapper_attr(name)(*args, **kwargs)


def _is_wrapped(env: gym.Env, wrapper: type[gym.Wrapper]) -> bool:
    """Whether a wrapper of `env`'s chain is a `wrapper` (SB3's `is_wrapped`, without importing SB3)."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper):
            return True
        env = env.env
    return False


def _has_attr(env: gym.Env, name: str) -> bool:
    try:
        env.get_wrapper_attr(name)
    except AttributeError:
        return False
    return True


#: The commands that ask some environments of a share (by local index) one thing each.
_QUERIES: dict[str, Callable[[gym.Env, Any], Any]] = {
    "get_attr": lambda env, name: env.get_wrapper_attr(name),
    "has_attr": _has_attr,
    "set_attr": lambda env, item: setattr(env, *item),
    "env_method": _env_method,
    "is_wrapped": _is_wrapped,
}


def worker_loop(
    remote: Any, parent_remote: Any, factories: Cloudpickled, info_keys: frozenset[str] | None
) -> None:
    """Serve the commands of `WorkerVecEnv` for this worker's environments until `close`."""
    parent_remote.close()
    envs = [as_gymnasium(factory()) for factory in factories.value]

    def close() -> None:
        for env in envs:
            env.close()

    serve_commands(remote, lambda cmd, data: serve(envs, cmd, data, info_keys), close)


def serve_commands(remote: Any, answer: Callable[[str, Any], Any], close: Callable[[], None]) -> None:
    """A process's command loop: send `answer(cmd, data)` for every command until `close` or the pipe ends.

    On `close` it calls `close()` and closes its end of the pipe; a pipe closed by the other side (or an
    interrupt) ends the loop without an answer. The environment workers and the evaluator both run it.
    """
    while True:
        try:
            cmd, data = remote.recv()
        except (EOFError, KeyboardInterrupt):
            break
        if cmd == "close":
            close()
            remote.close()
            break
        remote.send(answer(cmd, data))
