"""The checks of `etmpc train`'s options: what the environment id is, and what it and the counts allow.

`is_self_triggered` tells a self-triggered id (one step is one hold of `k` plant steps, `Discrete(K)`)
from a recompute-or-hold one; `training_robot` reconciles `--robot` with the robot registered with the
id. `check_self_options` refuses the options that only the other kind of id takes and fills in the
self-triggered defaults, `check_baselines` refuses a bad baseline spec (a self-trigger's on a
self-triggered id, the comparison's on the others) and `check_counts` the counts and seeds that a run
cannot use. Every check raises before any model trains: `ValueError` (exit code 2 through `etmpc`), or
the parser's error for the options whose bound is another option.
"""

from __future__ import annotations

import argparse
import math

import gymnasium as gym

from benchmarks.checks import agent_spec
from etmpc_gym.robots import load_robot

__all__ = [
    "check_baselines",
    "check_counts",
    "check_self_options",
    "is_self_triggered",
    "robot_of",
    "training_robot",
]


def is_self_triggered(env_id: str) -> bool:
    """Whether `env_id` is a self-triggered environment (one step is one hold of `k` plant steps)."""
    entry = gym.spec(env_id).entry_point
    name = entry if isinstance(entry, str) else f"{entry.__module__}:{entry.__qualname__}"
    return name.rpartition(":")[2] in ("SelfTriggerEnv", "ReachSelfTriggerEnv")


def robot_of(env_id: str) -> str:
    """The robot name of a registered trigger environment id (from its registered arguments)."""
    robot = gym.spec(env_id).kwargs.get("robot")
    if robot is None:
        raise ValueError(f"{env_id} has no registered robot: pass --robot")
    return robot


def training_robot(env_id: str, robot: str | None) -> tuple[str, str | None]:
    """The robot trained (and evaluated) on, and the `robot=` to pass to the environment (if any).

    Raises:
        ValueError: `robot` contradicts the robot registered with `env_id`, or neither names one.
    """
    registered = gym.spec(env_id).kwargs.get("robot")
    if robot is None:
        if registered is None:
            raise ValueError(f"{env_id} has no registered robot: pass --robot (e.g. --robot ur5)")
        return registered, None
    load_robot(robot)  # an unknown robot fails here, with the known names
    if registered is not None and registered != robot:
        raise ValueError(
            f"--robot {robot} contradicts --env {env_id} (robot {registered}): use "
            f"--env etmpc_gym/ManipulatorTrigger-v0 --robot {robot}"
        )
    return robot, (robot if registered is None else None)


def check_self_options(args: argparse.Namespace, self_triggered: bool) -> None:
    """The options that only one kind of id takes, and the self-triggered defaults.

    Raises:
        ValueError: `--hold feedback` or `--dual-mode` on a self-triggered id (its holds see no
            measurement), `--measurement-penalty` on a trigger id or negative.
    """
    if self_triggered:
        if args.hold != "open_loop" or args.dual_mode:
            raise ValueError(
                f"{args.env} holds the plan open loop, without measuring: --hold feedback and --dual-mode "
                "need the measured state"
            )
        if args.measurement_penalty is None:
            from etmpc_gym.trigger.self_env import DEFAULT_MEASUREMENT_PENALTY

            args.measurement_penalty = DEFAULT_MEASUREMENT_PENALTY
        if not (math.isfinite(args.measurement_penalty) and args.measurement_penalty >= 0):
            raise ValueError(f"--measurement-penalty must be finite and >= 0, got {args.measurement_penalty}")
        if args.tightening is None:
            args.tightening = "feedback"
    elif args.measurement_penalty is not None:
        raise ValueError(
            f"--measurement-penalty prices the measurements of a self-triggered id, not {args.env}"
        )
    elif args.tightening is None:  # the trigger environment's own default, which the evaluation runs too
        args.tightening = "auto"
    if args.tightening is not None:
        from etmpc_gym.mpc.settings import TIGHTENINGS

        if args.tightening not in TIGHTENINGS:
            raise ValueError(f"--tightening must be one of {', '.join(TIGHTENINGS)}, got {args.tightening!r}")


def check_baselines(specs: list[str], self_triggered: bool, horizon: int) -> None:
    """Check each baseline spec: a self-trigger benchmark's spec on a self-triggered id, else an agent spec.

    Raises:
        ValueError: A spec that the evaluation of the id's kind cannot build.
    """
    for spec in specs:
        if self_triggered:
            from benchmarks.self_trigger_scenario import check_agent

            check_agent(spec)
        else:
            agent_spec(spec, horizon)


def check_counts(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check the counts and seeds of a run (after `--quick` and the `--n-envs` default are applied).

    Raises:
        ValueError: A count below 1 (`--timesteps`, `--n-envs`, `--steps`, `--horizon`, `--eval-freq`,
            `--eval-episodes`), a negative `--checkpoint-freq` or a negative seed.
        SystemExit: Through `parser.error`: `--eval-envs` outside `[1, --eval-episodes]` or `--n-workers`
            outside `[1, --n-envs]`.
    """
    for flag, value in (
        ("--timesteps", args.timesteps),
        ("--n-envs", args.n_envs),
        ("--steps", args.steps),
        ("--horizon", args.horizon),
        ("--eval-freq", args.eval_freq),
        ("--eval-episodes", args.eval_episodes),
    ):
        if value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")
    if args.checkpoint_freq < 0:
        raise ValueError(f"--checkpoint-freq must be >= 0 (0: none), got {args.checkpoint_freq}")
    seeds = (("--seed", [args.seed]), ("--eval-seed", [args.eval_seed]), ("--test-seeds", args.test_seeds))
    for flag, values in seeds:
        if min(values) < 0:
            raise ValueError(f"{flag} must be >= 0, got {min(values)}")
    if args.eval_envs is not None and not 1 <= args.eval_envs <= args.eval_episodes:
        parser.error(
            f"--eval-envs must be in [1, --eval-episodes = {args.eval_episodes}], got {args.eval_envs}"
        )
    if args.n_workers is not None and not 1 <= args.n_workers <= args.n_envs:
        parser.error(f"--n-workers must be in [1, --n-envs = {args.n_envs}], got {args.n_workers}")
