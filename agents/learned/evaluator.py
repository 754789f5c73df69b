"""The process that plays `BackgroundEval`'s held-out evaluations, while the training lets it.

It imports torch and stable-baselines3 only once it may run (the module itself imports neither, as the
workers' `agents.learned.worker`), and it plays only while the training's gate is open: between two
rollouts, while the training process learns and its environment workers wait, and after the training.
It takes the cores that the training leaves idle, never the rollouts' own, and at the end it runs at the
training's priority, so that the last results come as fast as the machine allows.
"""

from __future__ import annotations

from typing import Any

from agents.learned.worker import Cloudpickled, serve_commands

__all__ = ["evaluator_loop"]


def evaluator_loop(
    remote: Any, parent_remote: Any, factories: Cloudpickled, settings: dict[str, Any], gate: Any
) -> None:
    """Play the held-out episodes of every request until `close`, whenever `gate` is set.

    Args:
        remote: This process's end of the pipe: requests `("evaluate", (weights, obs_rms, constructor))`
            in, `(rewards, lengths, successes)` out.
        parent_remote: The training's end (closed here).
        factories: The evaluation environments' factories.
        settings: `eval_seed`, `n_eval_episodes`, `normalize`, `torch_threads`.
        gate: A `multiprocessing.Event`, set while the evaluator may run.
    """
    parent_remote.close()
    gate.wait()
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if settings["torch_threads"] is not None:
        torch.set_num_threads(settings["torch_threads"])
    envs = DummyVecEnv(list(factories.value))
    venv = (
        VecNormalize(envs, training=False, norm_obs=True, norm_reward=False)
        if settings["normalize"]
        else envs
    )
    policy = None

    def evaluate(cmd: str, data: Any) -> tuple[list, list, list]:  # every request is an evaluation
        nonlocal policy
        weights, obs_rms, constructor = data
        if policy is None:
            policy_class, parameters = constructor
            policy = policy_class(**parameters)
        policy.load_state_dict({key: torch.from_numpy(value) for key, value in weights.items()})
        if obs_rms is not None:
            venv.obs_rms = obs_rms
        return _play(policy, venv, settings["eval_seed"], settings["n_eval_episodes"], gate)

    serve_commands(remote, evaluate, venv.close)


def _play(policy: Any, venv: Any, eval_seed: int, n_eval_episodes: int, gate: Any) -> tuple[list, list, list]:
    """The held-out episodes' rewards, lengths and successes (if reported), as `EvalCallback` plays them.

    Before every environment's step it waits for `gate` (a closed gate pauses the episodes in between).
    """
    from stable_baselines3.common.evaluation import evaluate_policy

    successes: list[Any] = []

    def between_steps(locals_: dict[str, Any], _: dict[str, Any]) -> None:
        if locals_["done"] and locals_["info"].get("is_success") is not None:
            successes.append(locals_["info"]["is_success"])
        gate.wait()

    gate.wait()
    venv.seed(eval_seed)
    rewards, lengths = evaluate_policy(
        policy,
        venv,
        n_eval_episodes=n_eval_episodes,
        deterministic=True,
        return_episode_rewards=True,
        callback=between_steps,
    )
    return rewards, lengths, successes
