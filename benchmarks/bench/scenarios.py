"""The unversioned scenario set `compare`: robots x disturbances x seeds, run by the benchmark's runner.

`etmpc compare` is the benchmark's runner (`benchmarks.bench.run.run_agents`) on a task set built from its
command line instead of a published one: a task per (robot, disturbance), the fixed task of the generic
trigger environment (`etmpc_gym/ManipulatorTrigger-v0`, any built-in robot or URDF path), with the seeds,
the length and the NMPC settings given. It is named `compare` and carries no version: its hash still says
which protocol a folder's results were measured under, but no test pins it.

`run_specs` runs agent specs one after the other in this process on a scenario's environment (the rule
study's loop), with the same `make_env`.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from typing import Any

from benchmarks.bench.tasks import BenchTask, TaskSet, make_env
from benchmarks.checks import parse_disturbance

__all__ = [
    "GENERIC_TRIGGER",
    "SCENARIO_SET",
    "TIGHTENINGS",
    "compare_taskset",
    "run_specs",
    "scenario_settings",
    "scenario_task",
    "settings_fields",
]

#: The name of the scenario set.
SCENARIO_SET = "compare"
#: The environment of every scenario: the generic trigger environment (`robot=` a name or a URDF path).
GENERIC_TRIGGER = "etmpc_gym/ManipulatorTrigger-v0"
#: The constraint tightenings of `--tightening` (`MPCSettings.tightening`): `lipschitz` (the paper's, whose
#: robust-feasibility bound is about 0 on the arms), `feedback` (the self-designing tube: a valid
#: guarantee up to its bound, e.g. 0.042 on the 2-link arm and 0.018 on UR5 at N = 20 designed for 0.01)
#: and `auto` (the default: the tube where it designs and covers the bound, else the Lipschitz one).
TIGHTENINGS = ("lipschitz", "feedback", "auto")


def scenario_task(robot: str, disturbance: str) -> BenchTask:
    """The task of one scenario: `robot`'s fixed task under the disturbance spec `NAME[:BOUND]`.

    Raises:
        ValueError: An unknown disturbance or a bad bound (`benchmarks.checks.parse_disturbance`).
    """
    name, bound = parse_disturbance(disturbance)
    return BenchTask(f"{robot}/{disturbance}", GENERIC_TRIGGER, (("robot", robot),), name, bound)


def scenario_settings(settings: Any, tightening: str = "auto") -> Any:
    """`settings` with the constraint tightening `tightening` (the feedback tube designs itself).

    Raises:
        ValueError: `tightening` is not one of `TIGHTENINGS`.
    """
    if tightening not in TIGHTENINGS:
        raise ValueError(f"tightening must be one of {', '.join(TIGHTENINGS)}, got {tightening!r}")
    if settings.tightening == tightening:
        return settings
    return dataclasses.replace(settings, tightening=tightening)


def settings_fields(settings: Any) -> tuple[tuple[str, Any], ...]:
    """Every init field of `settings` as sorted JSON-ready pairs (what a cell carries of the NMPC)."""
    values = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings) if f.init}
    return tuple(sorted((k, v.tolist() if hasattr(v, "tolist") else v) for k, v in values.items()))


def compare_taskset(
    robots: Sequence[str],
    disturbances: Sequence[str],
    seeds: Sequence[int],
    steps: int,
    settings: Any,
    tightening: str = "auto",
) -> TaskSet:
    """The scenario set of a comparison: a task per (robot, disturbance), every time model allowed.

    With the feedback tube a robot whose tube does not design (Panda today) runs the Lipschitz tightening,
    labelled uncertified, as on the benchmark (`TaskSet.tube_fallback`).

    Raises:
        ValueError: A bad disturbance, tightening, or negative seed.
    """
    negative = [seed for seed in seeds if seed < 0]
    if negative:
        raise ValueError(f"--seeds must be integers >= 0 (episode seeds), got {negative[0]}")
    tasks = tuple(scenario_task(robot, disturbance) for robot in robots for disturbance in disturbances)
    settings = scenario_settings(settings, tightening)
    return TaskSet(
        SCENARIO_SET,
        tasks,
        tuple(int(seed) for seed in seeds),
        int(steps),
        settings_fields(settings),
        tube_fallback="lipschitz" if tightening == "feedback" else None,
        time_models=("discrete", "continuous"),
    )


def run_specs(
    robot: str,
    disturbance: str,
    steps: int,
    settings: Any,
    specs: Sequence[str],
    seed: int,
    envs: dict[tuple, Any] | None = None,
    **env_kwargs: Any,
) -> dict[str, Any]:
    """One episode per agent spec from the same seed, in this process; specs of equal options share an env.

    Args:
        robot: Robot name or URDF path.
        disturbance: Disturbance spec, e.g. `"uniform:0.01"`.
        steps: Episode length.
        settings: The NMPC settings.
        specs: Agent specs (`agents.specs`).
        seed: The episode seed (the same for every agent).
        envs: A cache of environments by their options, reused across calls (filled in here).
        **env_kwargs: Arguments of every environment (e.g. the torque environment's `dt`).

    Returns:
        `agents.evaluation.EpisodeLog` per spec.
    """
    from agents.evaluation import run_episode
    from agents.specs import parse_agent_spec
    from etmpc_gym.errors import GuaranteeWarning

    envs = {} if envs is None else envs
    task = scenario_task(robot, disturbance)
    taskset = TaskSet(SCENARIO_SET, (task,), (seed,), steps, settings_fields(settings))
    logs = {}
    for text in specs:
        spec = parse_agent_spec(text)
        key = (robot, disturbance, steps, settings, spec.env_options, tuple(sorted(env_kwargs.items())))
        if key not in envs:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", GuaranteeWarning)
                envs[key] = make_env(task, taskset, settings, **env_kwargs, **spec.env_kwargs)
        logs[text] = run_episode(envs[key], spec.build(envs[key], seed), seed)
    return logs
