"""The cells of a benchmark run: one agent on one task, every seed (`run_cell`), and the sweep's list of them.

A cell builds its environment in the worker (`make_env`: the task's trigger environment, or its
self-triggered twin for a self-triggered spec), with the task set's NMPC settings. With the feedback tube
and a `tube_fallback`, each task is first probed (`probe_cell`, one cached cell per task): a task whose
tube design raises runs that fallback tightening in every agent's cell instead, and the cells say why.
Every cell records the NMPC's design (`design_record`): the tightening it ran, its robust bound, the kind
of certificate behind it, and whether it covers the bound the controller assumes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from benchmarks.bench.agent import BenchAgent
from benchmarks.bench.learned import model_fingerprint
from benchmarks.bench.tasks import BenchTask, TaskSet, make_env

__all__ = [
    "UNCERTIFIED",
    "cells_of",
    "design_record",
    "fallback_settings",
    "probe_cell",
    "probe_task",
    "probes_of",
    "run_cell",
    "taskset_of_cell",
]

#: The certificate kind of a design without a feedback tube (the Lipschitz radii's bound is an estimate
#: that is about 0 on the arms: nothing is certified for the disturbance).
UNCERTIFIED = "uncertified"


def design_record(env: Any, task: BenchTask, fallback: str | None = None) -> dict[str, Any]:
    """The NMPC design of `env`: tightening, robust bound, certificate kind, and whether it covers the task.

    Args:
        env: The task's environment.
        task: The task (its `controller_bound` is what the design must cover).
        fallback: Why the task set's tightening could not be designed (its error's first line), if so.
    """
    mpc = env.unwrapped.mpc
    anc = getattr(mpc, "ancillary", None)
    bound = float(mpc.robust_bound)
    assumed = task.controller_bound or 0.0
    fallback = fallback or getattr(mpc.design, "fallback", None)  # tightening="auto" fell back, and why
    record = {
        "tightening": getattr(mpc, "tightening_used", mpc.settings.tightening),
        "robust_bound": bound if math.isfinite(bound) else None,
        "certificate": UNCERTIFIED if anc is None or fallback else str(anc.certificate),
        "covers": bool(assumed <= bound),
    }
    if fallback is not None:
        record["fallback"] = fallback
    return record


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def probe_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """A sweep cell that builds a task's environment under the set's settings: its design, or why it failed.

    Returns:
        `{"design": design_record}`, or `{"failed": the error's first line}` when the design raises.
    """
    taskset = taskset_of_cell(cell)
    task = taskset.tasks[0]
    try:
        env = make_env(task, taskset)
    except ValueError as err:
        return {"failed": _first_line(err)}
    record = design_record(env, task)
    env.close()
    return {"design": record}


def fallback_settings(taskset: TaskSet) -> dict[str, Any]:
    """The NMPC fields of a task whose tube design raised: the set's, with its `tube_fallback` tightening."""
    return {**dict(taskset.mpc), "tightening": taskset.tube_fallback}


def taskset_of_cell(cell: dict[str, Any]) -> TaskSet:
    """The one-task set a cell runs (what `cells_of` wrote into it)."""
    return TaskSet(
        "cell",
        (BenchTask.from_parameters(cell["task"]),),
        tuple(cell["seeds"]),
        cell["steps"],
        tuple(sorted(cell["mpc"].items())),
        time_models=tuple(cell.get("time_models", ("discrete",))),
    )


def run_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """One sweep cell: one agent on one task, every seed (in a worker: everything is built here).

    Returns:
        `{"status": "ok", "episodes": [...], "design": ...}` (one `episodes.run_scored_episode` row per
        seed, with its seed; the NMPC's `design_record`), or `{"status": "n/a", "reason": ...}` when the
        environment or the agent refuses the task with a `ValueError`.
    """
    from benchmarks.bench.episodes import run_scored_episode

    taskset = taskset_of_cell(cell)
    task = taskset.tasks[0]
    agent = BenchAgent(cell["agent"], cell["factory"])
    options = agent.env_options()
    if cell["agent"].startswith("self:") and dict(task.options).get("task") == "track":
        options["track_terminal"] = "moving"  # the certified holds check against the moving terminal set
    time_model = options.get("time_model", "discrete")
    if time_model not in taskset.time_models:
        return {"status": "n/a", "reason": f"the benchmark's plant is the {taskset.time_models[0]}-time one"}
    try:
        env = make_env(task, taskset, **options)
        agents = [agent.build(env, seed) for seed in taskset.seeds]
    except ValueError as err:
        return {"status": "n/a", "reason": _first_line(err)}
    design = design_record(env, task, cell.get("fallback"))
    episodes = []
    for seed, built in zip(taskset.seeds, agents, strict=True):
        start = time.perf_counter()
        row = run_scored_episode(env, built, seed, taskset.steps)
        episodes.append({"seed": seed, **row, "wall_seconds": time.perf_counter() - start})
    env.close()
    return {"status": "ok", "episodes": episodes, "design": design}


def probe_task(task: BenchTask) -> BenchTask:
    """What a task's design depends on: its environment and options, and the bound the NMPC assumes.

    Tasks that differ only in the disturbance the plant gets share one probe (named `ROBOT/KIND`).
    """
    name = "/".join(task.name.split("/")[:2])
    return BenchTask(name, task.env_id, task.options, "uniform", task.controller_bound)


def probes_of(taskset: TaskSet) -> list[dict[str, Any]]:
    """The `probe_cell`s of a set whose tube may fall back (`tube_fallback`; else none), one per design."""
    if taskset.tube_fallback is None or taskset.settings().tightening != "feedback":
        return []
    probes = {probe_task(task): None for task in taskset.tasks}
    return [{"probe": True, **_cell(task, taskset), "seeds": [], "steps": 1} for task in probes]


def _cell(task: BenchTask, taskset: TaskSet) -> dict[str, Any]:
    cell = {"task": task.parameters(), "seeds": list(taskset.seeds), "steps": taskset.steps}
    cell["mpc"] = dict(taskset.mpc)
    if taskset.time_models != ("discrete",):
        cell["time_models"] = list(taskset.time_models)
    return cell


def cells_of(
    taskset: TaskSet, agents: Sequence[BenchAgent], fallbacks: dict[str, str] | None = None
) -> list[dict[str, Any]]:
    """The sweep's cells: one per (agent, task), keyed by what determines its result.

    Args:
        taskset: The task set.
        agents: The agents.
        fallbacks: Why a task's tube design raised, by task name (`probe_cell`): those tasks run the set's
            `tube_fallback` tightening, and their cells say why.
    """
    fallbacks = fallbacks or {}
    cells = []
    for agent in agents:
        model = agent.model_path()
        source = agent.source_fingerprint()
        for task in taskset.tasks:
            # what determines the result, not the set's name: sets that share a task share its cells
            cell = _cell(task, taskset)
            cell = {"task": cell.pop("task"), "agent": agent.text, "factory": agent.factory, **cell}
            if task.name in fallbacks:
                cell["mpc"] = fallback_settings(taskset)
                cell["fallback"] = f"the feedback tube's design raised: {fallbacks[task.name]}"
            if model is not None:  # a retrained model under the same path is another cell
                cell["model"] = model_fingerprint(model)
            if source is not None:  # so is an edited factory module: cells are keyed by what runs
                cell["source"] = source
            cells.append(cell)
    return cells
