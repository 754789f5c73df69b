"""A versioned benchmark of triggering policies: `etmpc bench`.

The benchmark is a frozen task set (`BENCH_V0`, name `etmpc-bench-v0`): trigger environments x disturbances
x seeds x episode length x NMPC settings, every parameter fixed, printed with every run and hashed into
`TaskSet.content_hash`. Changing any parameter changes the hash, and a test pins the hash of v0: a change
must come with a new version (`etmpc-bench-v1`), never a silent edit, so that two results files with the
same name and hash were measured under the same protocol.

    etmpc bench --agent mytriggers:make_agent --out results/bench       # your trigger (a factory)
    etmpc bench --agent threshold:0.02 cost:2,0.1@feedback+dual         # built-in agent specs
    etmpc bench --out results/bench                                     # the scoreboard of the built-ins
    etmpc bench --compare results/a/bench.json results/b/bench.json     # differences, paired over seeds
    etmpc bench --list                                                  # the task set and its hash

An agent is either a built-in spec (`agents.specs`) or `package.module:factory`, a callable that takes the
trigger environment and returns an object with SB3's `predict(obs) -> (action, state)` (0 hold, 1
recompute), e.g. a stable-baselines3 model. The factory's module is imported from the current folder or
`PYTHONPATH`; it is resolved, called on a default environment and checked for `predict` before any cell
runs. A factory (or a spec) that cannot run on a task raises `ValueError` when built there: the task is
then *not applicable* (n/a) for that agent, with the reason in the results.

Every (task, agent) pair is one cell of the sweep engine (`benchmarks.sweep`: process pool or Ray, keyed
and resumable), running all seeds; periodic NMPC (`periodic:1`) is the baseline of every task and runs in
its own cells, so a rerun with another agent in the same `--out` folder reuses the baseline.

The score (`SCORE_DOC`, `docs/benchmark.md`): per episode, against periodic NMPC on the same seed, the
solves saved in percent, counted only when the control quality is that of periodic NMPC; an episode that
does not match it scores 100 points less. Results: `bench.json` (schema `RESULTS_SCHEMA`) and `bench.md`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import inspect
import itertools
import json
import math
import re
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.checks import agent_spec, backend_available, output_dir
from benchmarks.sweep import BACKENDS, run_sweep
from etmpc_gym.disturbances import make_disturbance
from etmpc_gym.errors import GuaranteeWarning

__all__ = [
    "BASELINE",
    "BENCH_QUICK",
    "BENCH_V0",
    "BUILTIN_AGENTS",
    "RESULTS_SCHEMA",
    "SCORE_DOC",
    "TASK_SETS",
    "BenchAgent",
    "BenchTask",
    "QualityTolerance",
    "TaskSet",
    "bench",
    "compare_results",
    "load_results",
    "main",
    "parse_bench_agent",
    "validate_results",
]

#: The version of the results file's layout (independent of the task set's version).
RESULTS_SCHEMA = "etmpc-bench-results/1"
BASELINE = "periodic:1"
#: The scoreboard's agents (the README's table): periodic, every-k, thresholds, random, the paper's rule,
#: the certified cost check and the hold modes.
BUILTIN_AGENTS = (
    "periodic:1",
    "periodic:2",
    "periodic:4",
    "threshold:0.005",
    "threshold:0.02",
    "threshold:0.02@feedback+dual",
    "random:0.3",
    "et:0.5",
    "et:0.5@feedback",
    "et:0.5@feedback+dual",
    "cost:2,0.1@feedback+dual",
    "cost:1,0.1@open_loop+dual",
)
_FACTORY = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")
_BOOTSTRAP = 2000
SCORE_DOC = """\
Per episode e (task t, seed s) against periodic NMPC on the same task and seed:
  saved_e      = 100 (1 - solves / solves_periodic)                       (per step if lengths differ)
  quality_ok_e = cost_e <= 1.01 cost_periodic and ultimate_bound_e <= 1.2 ultimate_bound_periodic
                 and violations_e <= violations_periodic and the episode ran its full length
  score_e      = saved_e if quality_ok_e else saved_e - 100
Task score = mean over seeds; overall score = mean over the tasks of the task scores, a task where the
agent is not applicable counting 0 (periodic NMPC would run there). Periodic NMPC scores 0; every episode
at periodic quality scores in [0, 100), every other one in [-100, 0): quality is lexicographically first,
saving solves second, and no weight trades one against the other. 95 % intervals: percentile bootstrap
over seeds (2000 resamples, seeds resampled jointly across tasks for the overall score)."""


# -- the task set ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BenchTask:
    """One task of a task set: a trigger environment, its task options and a disturbance.

    Attributes:
        name: Short unique name, e.g. `two_link/reach/impulse`.
        env_id: The registered trigger environment.
        options: The environment's task options as sorted `(name, value)` pairs (e.g. `goal_period`).
        disturbance: A name of `etmpc_gym.disturbances.DISTURBANCES`.
        disturbance_bound: The supremum of `||w||`.
        disturbance_options: Extra arguments of the disturbance (e.g. the impulses' `rate`), sorted pairs.
        assumed_bound: The bound on `||w||` the controller is designed for (its tightening, robust bound
            and dual-mode invariance), or `None` for `disturbance_bound` itself (v0). Smaller than
            `disturbance_bound` for rare large kicks: the NMPC is not told their amplitude.
    """

    name: str
    env_id: str
    options: tuple[tuple[str, Any], ...]
    disturbance: str
    disturbance_bound: float
    disturbance_options: tuple[tuple[str, Any], ...] = ()
    assumed_bound: float | None = None

    @property
    def controller_bound(self) -> float:
        """The disturbance bound the NMPC assumes."""
        return self.disturbance_bound if self.assumed_bound is None else self.assumed_bound

    def parameters(self) -> dict[str, Any]:
        """The task as JSON data (`assumed_bound` only when set, so that v0's hash stays what it was)."""
        data = {
            "name": self.name,
            "env_id": self.env_id,
            "options": dict(self.options),
            "disturbance": self.disturbance,
            "disturbance_bound": self.disturbance_bound,
            "disturbance_options": dict(self.disturbance_options),
        }
        if self.assumed_bound is not None:
            data["assumed_bound"] = self.assumed_bound
        return data

    @classmethod
    def from_parameters(cls, data: dict[str, Any]) -> BenchTask:
        """The inverse of `parameters`."""
        return cls(
            data["name"],
            data["env_id"],
            tuple(sorted(data["options"].items())),
            data["disturbance"],
            float(data["disturbance_bound"]),
            tuple(sorted(data["disturbance_options"].items())),
            None if data.get("assumed_bound") is None else float(data["assumed_bound"]),
        )


@dataclass(frozen=True)
class TaskSet:
    """A named, versioned benchmark protocol: tasks, seeds, episode length, NMPC settings, tolerances.

    Attributes:
        name: The set's name with its version, e.g. `etmpc-bench-v0`.
        tasks: The tasks.
        seeds: Episode seeds, the same for every agent (the comparison is paired over them).
        steps: Steps per episode.
        mpc: Every init field of `MPCSettings`, as sorted `(name, value)` pairs.
        cost_tolerance: Largest cost ratio to periodic NMPC that counts as equal quality.
        bound_tolerance: Largest ultimate-bound ratio to periodic NMPC that counts as equal quality.
    """

    name: str
    tasks: tuple[BenchTask, ...]
    seeds: tuple[int, ...]
    steps: int
    mpc: tuple[tuple[str, Any], ...]
    cost_tolerance: float = 1.01
    bound_tolerance: float = 1.2

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the protocol as JSON data (what the hash covers)."""
        return {
            "name": self.name,
            "tasks": [task.parameters() for task in self.tasks],
            "seeds": list(self.seeds),
            "steps": self.steps,
            "mpc": dict(self.mpc),
            "cost_tolerance": self.cost_tolerance,
            "bound_tolerance": self.bound_tolerance,
            "baseline": BASELINE,
            "score": SCORE_DOC,
        }

    def content_hash(self) -> str:
        """sha256 (16 hex digits) of the canonical JSON of `parameters`."""
        text = json.dumps(self.parameters(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def settings(self) -> Any:
        """The NMPC settings."""
        from etmpc_gym.mpc.settings import MPCSettings

        return MPCSettings(**dict(self.mpc))

    def task(self, name: str) -> BenchTask:
        """The task called `name`."""
        return next(t for t in self.tasks if t.name == name)

    def describe(self) -> str:
        """Every parameter, printed at the start of a run."""
        lines = [f"benchmark {self.name} (hash {self.content_hash()})"]
        lines.append(f"  seeds {list(self.seeds)}, {self.steps} steps per episode, baseline {BASELINE}")
        lines.append(
            f"  equal quality: cost ratio <= {self.cost_tolerance}, ultimate-bound ratio <= "
            f"{self.bound_tolerance}, no more violations, full length"
        )
        lines.append("  NMPC: " + ", ".join(f"{k}={v}" for k, v in self.mpc))
        for task in self.tasks:
            options = ", ".join(f"{k}={v}" for k, v in task.options) or "fixed task"
            extra = "".join(f", {k}={v}" for k, v in task.disturbance_options)
            if task.assumed_bound is not None:
                extra += f", NMPC assumes {task.assumed_bound:g}"
            lines.append(
                f"  {task.name:26s} {task.env_id} ({options}); "
                f"{task.disturbance} {task.disturbance_bound:g}{extra}"
            )
        return "\n".join(lines)


def _mpc_fields(**overrides: Any) -> tuple[tuple[str, Any], ...]:
    """Every init field of `MPCSettings` (defaults resolved now, so the hash sees a changed default)."""
    from etmpc_gym.mpc.settings import MPCSettings

    settings = MPCSettings(**overrides)
    values = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings) if f.init}
    return tuple(sorted((k, v.tolist() if hasattr(v, "tolist") else v) for k, v in values.items()))


#: A disturbance of a task: name, bound (the supremum of `||w||`), extra arguments, and the bound the
#: controller assumes (`None`: the disturbance's own).
Disturbance = tuple[str, float, tuple[tuple[str, Any], ...], float | None]
UNIFORM: Disturbance = ("uniform", 0.01, (), None)
#: Impulses: about 4.5 kicks per 150-step episode, each of norm 2 rad/s on the joint velocities; the
#: terminal set Phi = {V <= alpha} is left from the goal by a kick of 1.23-1.42 (2-link arm) and
#: 1.42-1.61 rad/s (UR5) depending on its direction, so every kick near the goal leaves Phi. In v0 the
#: NMPC is designed for the kick's amplitude (its tightening at the cap from the start, a cautious plan
#: that holding costs nothing against).
IMPULSE_V0: Disturbance = ("impulse", 2.0, (("rate", 0.03),), None)
#: v1: the same kicks, but the NMPC assumes the suite's continuous bound (`UNIFORM`'s 0.01): a kick is a
#: rare event outside its design, which pushes the arm out of Phi and which it must recover from.
IMPULSE_V1: Disturbance = ("impulse", 2.0, (("rate", 0.03),), UNIFORM[1])
_ROBOTS = {"two_link": "TwoLinkArm", "ur5": "UR5"}
_KINDS: dict[str, tuple[str, tuple[tuple[str, Any], ...]]] = {
    "fixed": ("Trigger-v0", ()),
    "reach": ("ReachTrigger-v0", (("goal_period", 2.0),)),
    "track": ("ReachTrigger-v0", (("task", "track"),)),
}


def _tasks(
    robots: Sequence[str], kinds: Sequence[str], disturbances: Sequence[Disturbance]
) -> tuple[BenchTask, ...]:
    return tuple(
        BenchTask(
            f"{robot}/{kind}/{name}",
            f"etmpc_gym/{_ROBOTS[robot]}{_KINDS[kind][0]}",
            _KINDS[kind][1],
            name,
            bound,
            extra,
            assumed,
        )
        for robot in robots
        for kind in kinds
        for name, bound, extra, assumed in disturbances
    )


_ALL = (("two_link", "ur5"), ("fixed", "reach", "track"))
#: The benchmark, version 0: 2 robots x (the paper's fixed task, reaching with a new goal every 2 s,
#: tracking) x (uniform 0.01, impulses 2.0 at rate 0.03, the NMPC designed for 2.0) = 12 tasks, 5 seeds,
#: 150 steps, N = 20. Kept so that its published results stay reproducible (`--task-set etmpc-bench-v0`).
BENCH_V0 = TaskSet(
    "etmpc-bench-v0", _tasks(*_ALL, (UNIFORM, IMPULSE_V0)), (0, 1, 2, 3, 4), 150, _mpc_fields(horizon=20)
)
#: Version 1 (the default): v0 with the impulse tasks' NMPC designed for the continuous bound 0.01.
BENCH_V1 = TaskSet(
    "etmpc-bench-v1", _tasks(*_ALL, (UNIFORM, IMPULSE_V1)), (0, 1, 2, 3, 4), 150, _mpc_fields(horizon=20)
)
#: A small subset for smoke tests (`--quick`): the 2-link arm's three tasks, uniform disturbance, 2 seeds,
#: 30 steps. Its results are not comparable with the full set's (another name and hash).
BENCH_QUICK = TaskSet(
    "etmpc-bench-v1-quick",
    _tasks(("two_link",), ("fixed", "reach", "track"), (UNIFORM,)),
    (0, 1),
    30,
    _mpc_fields(horizon=20),
)
BENCH_V0_QUICK = dataclasses.replace(BENCH_QUICK, name="etmpc-bench-v0-quick")
#: Every task set by name; `DEFAULT_TASK_SET` is the one `etmpc bench` runs.
TASK_SETS = {s.name: s for s in (BENCH_V1, BENCH_V0, BENCH_QUICK, BENCH_V0_QUICK)}
DEFAULT_TASK_SET = BENCH_V1.name
#: The quick subset of each full set.
QUICK_OF = {BENCH_V1.name: BENCH_QUICK, BENCH_V0.name: BENCH_V0_QUICK}


def subset(taskset: TaskSet, patterns: Sequence[str]) -> TaskSet:
    """The tasks of `taskset` whose name contains one of `patterns`, as a set of its own name and hash.

    Raises:
        ValueError: No task matches.
    """
    tasks = tuple(t for t in taskset.tasks if any(p in t.name for p in patterns))
    if not tasks:
        names = ", ".join(t.name for t in taskset.tasks)
        raise ValueError(f"--only {' '.join(patterns)} matches no task of {taskset.name}; tasks: {names}")
    if len(tasks) == len(taskset.tasks):
        return taskset
    return dataclasses.replace(taskset, name=f"{taskset.name}[{','.join(patterns)}]", tasks=tasks)


def make_env(task: BenchTask, taskset: TaskSet, **env_options: Any) -> Any:
    """The trigger environment of `task` (no solve price; `env_options`: an agent spec's options)."""
    import gymnasium as gym

    import etmpc_gym  # noqa: F401  (registers the environments)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # robust bound, tightening cap, dual-mode warnings
        env = gym.make(
            task.env_id,
            disturbance=task.disturbance,
            disturbance_bound=task.controller_bound,
            disturbance_kwargs=dict(task.disturbance_options),
            mpc_settings=taskset.settings(),
            solve_penalty=0.0,
            max_episode_steps=taskset.steps,
            **dict(task.options),
            **env_options,
        )
    if task.assumed_bound is not None:
        # The environment designs its NMPC for the bound of the disturbance it is built with; the plant
        # then gets the real one, whose kicks the controller was not designed for.
        env.unwrapped.torque_env.disturbance = make_disturbance(
            task.disturbance, task.disturbance_bound, **dict(task.disturbance_options)
        )
    return env


# -- agents ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BenchAgent:
    """An agent of the benchmark: a built-in spec or a user factory `package.module:factory`."""

    text: str
    factory: bool

    def env_options(self) -> dict[str, Any]:
        """The trigger-environment options of a built-in spec (a factory gets the default environment)."""
        if self.factory:
            return {}
        from agents.specs import parse_agent_spec

        return parse_agent_spec(self.text).env_kwargs

    def build(self, env: Any, seed: int) -> Any:
        """The agent on `env`, with a `reset()` (a factory's object may lack one)."""
        if not self.factory:
            from agents.specs import parse_agent_spec

            return parse_agent_spec(self.text).build(env, seed)
        return _Adapter(resolve_factory(self.text)(env), self.text)


class _Adapter:
    """A factory's object as an agent: deterministic `predict` when it takes the flag, `reset` if any."""

    def __init__(self, inner: Any, text: str) -> None:
        check_predict(inner, text)
        self.inner = inner
        try:
            self._deterministic = "deterministic" in inspect.signature(inner.predict).parameters
        except (TypeError, ValueError):
            self._deterministic = False

    def reset(self) -> None:
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()

    def predict(self, obs: Any) -> tuple[Any, Any]:
        if self._deterministic:
            return self.inner.predict(obs, deterministic=True)
        return self.inner.predict(obs)


def check_predict(obj: Any, text: str) -> None:
    """Make sure a factory's result has a callable `predict`.

    Raises:
        ValueError: It has none.
    """
    if not callable(getattr(obj, "predict", None)):
        raise ValueError(
            f"agent {text!r}: the factory returned a {type(obj).__name__} without a predict(obs) method; "
            "it must return an object with SB3's predict(obs) -> (action, state)"
        )


def resolve_factory(text: str) -> Callable[[Any], Any]:
    """Import `package.module` and return its callable `factory`.

    Raises:
        ValueError: The module does not import, has no such attribute, or it is not callable.
    """
    module_name, _, attribute = text.partition(":")
    if "" not in sys.path and str(Path.cwd()) not in sys.path:
        sys.path.insert(0, str(Path.cwd()))  # like `python -m`: modules of the current folder import
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"agent {text!r}: cannot import module {module_name!r} ({err})") from None
    factory = getattr(module, attribute, None)
    if factory is None:
        raise ValueError(f"agent {text!r}: module {module_name!r} has no attribute {attribute!r}")
    if not callable(factory):
        raise ValueError(f"agent {text!r}: {attribute!r} is a {type(factory).__name__}, not a callable")
    return factory


def parse_bench_agent(text: str) -> BenchAgent:
    """Tell a built-in spec from a factory path (no import, no environment).

    Raises:
        ValueError: Neither a known agent kind nor `package.module:factory`.
    """
    from agents.specs import AGENT_KINDS, parse_agent_spec

    kind = text.partition(":")[0].partition("@")[0]
    if kind in AGENT_KINDS:
        parse_agent_spec(text)  # the spec's own errors
        return BenchAgent(text, False)
    if _FACTORY.match(text):
        return BenchAgent(text, True)
    raise ValueError(
        f"agent {text!r} is neither a built-in spec (KIND[:VALUES][@OPTIONS], KIND one of "
        f"{', '.join(AGENT_KINDS)}) nor a factory path package.module:factory"
    )


def check_agent(agent: BenchAgent, taskset: TaskSet) -> None:
    """Check an agent completely before any cell runs.

    A spec goes through `benchmarks.checks.agent_spec`; a factory is imported, called on the default
    environment of the set's first task, and its result checked for `predict`.

    Raises:
        ValueError: A bad spec, an unresolvable factory, or one whose result has no `predict`.
    """
    if not agent.factory:
        agent_spec(agent.text, taskset.settings().horizon)
        return
    factory = resolve_factory(agent.text)
    env = make_env(taskset.tasks[0], taskset)
    try:
        obj = factory(env)
    except ValueError as err:
        raise ValueError(
            f"agent {agent.text!r}: the factory refused {taskset.tasks[0].name}: {err}"
        ) from None
    finally:
        env.close()
    check_predict(obj, agent.text)


# -- cells -------------------------------------------------------------------------------------------------
def run_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """One sweep cell: one agent on one task, every seed (in a worker: everything is built here).

    Returns:
        `{"status": "ok", "episodes": [...]}` (one `benchmarks.common.summarize` row per seed, with its
        seed), or `{"status": "n/a", "reason": ...}` when the environment or the agent refuses the task
        with a `ValueError`.
    """
    from agents.evaluation import run_episode, summarize

    taskset = TaskSet(
        "cell",
        (BenchTask.from_parameters(cell["task"]),),
        tuple(cell["seeds"]),
        cell["steps"],
        tuple(sorted(cell["mpc"].items())),
    )
    task = taskset.tasks[0]
    agent = BenchAgent(cell["agent"], cell["factory"])
    options = agent.env_options()
    if options.get("time_model", "discrete") != "discrete":
        return {"status": "n/a", "reason": "the benchmark's plant is the discrete-time one"}
    try:
        env = make_env(task, taskset, **options)
        agents = [agent.build(env, seed) for seed in taskset.seeds]
    except ValueError as err:
        return {"status": "n/a", "reason": str(err).strip().splitlines()[0]}
    episodes = []
    for seed, built in zip(taskset.seeds, agents, strict=True):
        start = time.perf_counter()
        log = run_episode(env, built, seed, taskset.steps)
        row = {"seed": seed, **summarize(log), "wall_seconds": time.perf_counter() - start}
        episodes.append(row)
    env.close()
    return {"status": "ok", "episodes": episodes}


def _cells(taskset: TaskSet, agents: Sequence[BenchAgent]) -> list[dict[str, Any]]:
    return [
        {  # what determines the result, not the set's name: sets that share a task share its cells
            "task": task.parameters(),
            "agent": agent.text,
            "factory": agent.factory,
            "seeds": list(taskset.seeds),
            "steps": taskset.steps,
            "mpc": dict(taskset.mpc),
        }
        for agent in agents
        for task in taskset.tasks
    ]


# -- scoring -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class QualityTolerance:
    """What counts as the control quality of periodic NMPC (from the task set)."""

    cost: float
    bound: float


def score_episode(row: dict[str, Any], base: dict[str, Any], tol: QualityTolerance) -> dict[str, Any]:
    """The per-episode metrics against periodic NMPC on the same seed, and the score (`SCORE_DOC`)."""
    n, nb = row["steps"], base["steps"]
    scale = nb / n if n and n != nb else 1.0  # per step when the lengths differ
    saved = 100.0 * (1 - scale * row["solves"] / base["solves"]) if base["solves"] else math.nan
    cost_ratio = scale * row["cost"] / base["cost"] if base["cost"] > 0 and n else math.inf
    bound_ratio = row["ultimate_bound"] / base["ultimate_bound"] if base["ultimate_bound"] > 0 else math.inf
    extra_violations = max(0, row["violations"] - base["violations"])
    quality_ok = bool(
        n == nb and cost_ratio <= tol.cost and bound_ratio <= tol.bound and extra_violations == 0
    )
    return {
        "seed": row["seed"],
        "solves": row["solves"],
        "solves_saved_pct": saved,
        "cost_ratio": cost_ratio,
        "bound_ratio": bound_ratio,
        "violations": row["violations"],
        "extra_violations": extra_violations,
        "failures": row["solve_failures"] + int(n != nb),
        "solve_ms": 1e3 * row["solve_time_mean"],
        "check_ms": 1e3 * row["check_time_mean"],
        "quality_ok": quality_ok,
        "score": saved if quality_ok else saved - 100.0,
    }


def bootstrap_ci(values: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean of `values` (`_BOOTSTRAP` resamples)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        mean = float(np.mean(values)) if len(values) else math.nan
        return mean, mean
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(values), (_BOOTSTRAP, len(values)))
    means = values[picks].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


_METRICS = ("score", "solves_saved_pct", "cost_ratio", "bound_ratio", "solve_ms", "check_ms")


def scorecard(
    taskset: TaskSet, baseline: dict[str, list[dict]], cells: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """The scorecard of one agent: per task and overall (`SCORE_DOC`).

    Args:
        taskset: The task set.
        baseline: Periodic NMPC's episode rows per task name.
        cells: The agent's cell result per task name (`run_cell`'s return).
    """
    tol = QualityTolerance(taskset.cost_tolerance, taskset.bound_tolerance)
    tasks: dict[str, Any] = {}
    per_seed = np.zeros((len(taskset.seeds), len(taskset.tasks)))  # n/a tasks count 0
    for j, task in enumerate(taskset.tasks):
        result = cells[task.name]
        if result["status"] != "ok":
            tasks[task.name] = {"status": "n/a", "reason": result["reason"]}
            continue
        by_seed = {row["seed"]: row for row in baseline[task.name]}
        episodes = [score_episode(row, by_seed[row["seed"]], tol) for row in result["episodes"]]
        summary: dict[str, Any] = {"status": "ok", "episodes": episodes}
        for name in _METRICS:
            values = np.array([e[name] for e in episodes], dtype=float)
            summary[name] = {"mean": float(values.mean()), "ci95": list(bootstrap_ci(values))}
        summary["quality_ok"] = sum(e["quality_ok"] for e in episodes)
        summary["violations"] = sum(e["violations"] for e in episodes)
        summary["failures"] = sum(e["failures"] for e in episodes)
        tasks[task.name] = summary
        per_seed[:, j] = [e["score"] for e in episodes]
    ok = [t for t in tasks.values() if t["status"] == "ok"]
    overall: dict[str, Any] = {
        "score": {
            "mean": float(per_seed.mean()),
            "ci95": list(bootstrap_ci(per_seed.mean(axis=1) if per_seed.size else per_seed)),
        },
        "applicable": len(ok),
        "tasks": len(taskset.tasks),
        "violations": sum(t["violations"] for t in ok),
        "failures": sum(t["failures"] for t in ok),
        "quality_ok": sum(t["quality_ok"] for t in ok),
        "episodes": len(ok) * len(taskset.seeds),
    }
    for name in _METRICS[1:]:
        overall[name] = float(np.mean([t[name]["mean"] for t in ok])) if ok else math.nan
    return {"overall": overall, "tasks": tasks}


# -- results file ------------------------------------------------------------------------------------------
def results_document(taskset: TaskSet, cards: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The results as JSON data (schema `RESULTS_SCHEMA`, documented in `docs/benchmark.md`)."""
    import etmpc_gym

    return {
        "schema": RESULTS_SCHEMA,
        "benchmark": {
            "name": taskset.name,
            "hash": taskset.content_hash(),
            "parameters": taskset.parameters(),
        },
        "package_version": etmpc_gym.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "agents": cards,
    }


def validate_results(doc: Any, where: str = "results") -> dict[str, Any]:
    """Check a results document against `RESULTS_SCHEMA`.

    Raises:
        ValueError: Another schema, a missing or mistyped field; the message names it.
    """

    def need(container: Any, key: str, kind: type | tuple[type, ...], path: str) -> Any:
        if not isinstance(container, dict) or key not in container:
            raise ValueError(f"{where}: missing field {path}{key}")
        if not isinstance(container[key], kind):
            raise ValueError(f"{where}: field {path}{key} is not a {getattr(kind, '__name__', kind)}")
        return container[key]

    if not isinstance(doc, dict) or doc.get("schema") != RESULTS_SCHEMA:
        found = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{where}: not an {RESULTS_SCHEMA} document (schema {found!r})")
    bench_ = need(doc, "benchmark", dict, "")
    need(bench_, "name", str, "benchmark.")
    need(bench_, "hash", str, "benchmark.")
    parameters = need(bench_, "parameters", dict, "benchmark.")
    seeds = need(parameters, "seeds", list, "benchmark.parameters.")
    task_names = [t["name"] for t in need(parameters, "tasks", list, "benchmark.parameters.")]
    for agent, card in need(doc, "agents", dict, "").items():
        path = f"agents.{agent}."
        overall = need(card, "overall", dict, path)
        need(need(overall, "score", dict, path + "overall."), "mean", (int, float), path + "overall.score.")
        tasks = need(card, "tasks", dict, path)
        for name in task_names:
            task = need(tasks, name, dict, path + "tasks.")
            status = need(task, "status", str, f"{path}tasks.{name}.")
            if status == "n/a":
                need(task, "reason", str, f"{path}tasks.{name}.")
            elif status == "ok":
                episodes = need(task, "episodes", list, f"{path}tasks.{name}.")
                if sorted(e.get("seed") for e in episodes) != sorted(seeds):
                    raise ValueError(f"{where}: {path}tasks.{name}.episodes do not cover the seeds {seeds}")
            else:
                raise ValueError(f"{where}: {path}tasks.{name}.status must be 'ok' or 'n/a', got {status!r}")
    return doc


def load_results(path: Path | str) -> dict[str, Any]:
    """Read and validate a results file.

    Raises:
        ValueError: The file is missing, not JSON, or not a valid results document.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as err:
        raise ValueError(f"cannot read results file {path} ({err.strerror or err})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"results file {path} is not JSON ({err})") from None
    return validate_results(doc, str(path))


# -- Markdown ----------------------------------------------------------------------------------------------
def _ci(stat: dict[str, Any], digits: int = 1) -> str:
    low, high = stat["ci95"]
    return f"{stat['mean']:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def markdown(doc: dict[str, Any]) -> str:
    """The scoreboard (one row per agent) and every agent's scorecard per task."""
    bench_ = doc["benchmark"]
    agents = sorted(doc["agents"].items(), key=lambda kv: -kv[1]["overall"]["score"]["mean"])
    lines = [
        f"Benchmark `{bench_['name']}` (hash `{bench_['hash']}`), "
        f"{len(bench_['parameters']['seeds'])} seeds, {bench_['parameters']['steps']} steps.",
        "",
        "| agent | score [95 % CI] | solves saved | cost ratio | ultimate-bound ratio | episodes at "
        "periodic quality | violations | failures | solve ms | check ms | tasks run |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, card in agents:
        o = card["overall"]
        lines.append(
            f"| `{name}` | {_ci(o['score'])} | {o['solves_saved_pct']:.1f} % | {o['cost_ratio']:.4f} | "
            f"{o['bound_ratio']:.2f} | {o['quality_ok']} / {o['episodes']} | {o['violations']} | "
            f"{o['failures']} | {o['solve_ms']:.2f} | {o['check_ms']:.3f} | "
            f"{o['applicable']} / {o['tasks']} |"
        )
    lines += ["", "Per task (score [95 % CI], solves saved, cost ratio, ultimate-bound ratio):", ""]
    names = [t["name"] for t in bench_["parameters"]["tasks"]]
    lines.append("| agent | " + " | ".join(names) + " |")
    lines.append("|---|" + "---|" * len(names))
    for name, card in agents:
        row = []
        for task in names:
            t = card["tasks"][task]
            if t["status"] != "ok":
                row.append("n/a")
                continue
            row.append(
                f"{_ci(t['score'])}; {t['solves_saved_pct']['mean']:.0f} %, "
                f"{t['cost_ratio']['mean']:.3f}, {t['bound_ratio']['mean']:.2f}"
            )
        lines.append(f"| `{name}` | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


# -- comparison of two results files -----------------------------------------------------------------------
def sign_flip_p(differences: np.ndarray, samples: int = 20000, seed: int = 0) -> float:
    """Two-sided p-value of the paired sign-flip (randomisation) test of a zero mean difference.

    Exact (every sign pattern) for up to 16 pairs, else `samples` random patterns. With n pairs the
    smallest possible p is `2 / 2^n` (1/16 for 5 seeds).
    """
    d = np.asarray(differences, dtype=float)
    d = d[np.isfinite(d)]
    if len(d) == 0 or not np.any(d):
        return 1.0
    observed = abs(d.mean())
    if len(d) <= 16:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=len(d))))
    else:
        signs = np.random.default_rng(seed).choice((1.0, -1.0), (samples, len(d)))
    means = np.abs(signs @ d / len(d))
    return float(np.mean(means >= observed - 1e-12))


def compare_results(a: dict[str, Any], b: dict[str, Any]) -> list[dict[str, Any]]:
    """Score differences B - A per agent pair, per task and overall, paired over seeds.

    Agents with the same name in both files are compared with each other; if the files share none,
    every agent of A is compared with every agent of B. Per task the pairs are the seeds; overall they
    are every (task, seed) episode both ran (n/a tasks left out).

    Raises:
        ValueError: The files are of different benchmarks (name or hash).
    """
    ba, bb = a["benchmark"], b["benchmark"]
    if (ba["name"], ba["hash"]) != (bb["name"], bb["hash"]):
        raise ValueError(
            f"the results are of different benchmarks ({ba['name']} {ba['hash']} vs {bb['name']} "
            f"{bb['hash']}): only results of the same task set compare"
        )
    common = sorted(set(a["agents"]) & set(b["agents"]))
    pairs = [(n, n) for n in common] or list(itertools.product(sorted(a["agents"]), sorted(b["agents"])))
    rows = []
    tasks = [t["name"] for t in ba["parameters"]["tasks"]]
    for name_a, name_b in pairs:
        all_d: list[float] = []
        for task in tasks:
            ta, tb = a["agents"][name_a]["tasks"][task], b["agents"][name_b]["tasks"][task]
            if ta["status"] != "ok" or tb["status"] != "ok":
                continue
            sa = {e["seed"]: e["score"] for e in ta["episodes"]}
            d = np.array([e["score"] - sa[e["seed"]] for e in tb["episodes"] if e["seed"] in sa])
            all_d.extend(d.tolist())
            rows.append(_difference(name_a, name_b, task, ta["score"]["mean"], tb["score"]["mean"], d))
        oa, ob = a["agents"][name_a]["overall"], b["agents"][name_b]["overall"]
        rows.append(
            _difference(name_a, name_b, "overall", oa["score"]["mean"], ob["score"]["mean"], np.array(all_d))
        )
    return rows


def _difference(name_a: str, name_b: str, task: str, mean_a: float, mean_b: float, d: np.ndarray) -> dict:
    low, high = bootstrap_ci(d) if len(d) else (math.nan, math.nan)
    p = sign_flip_p(d)
    return {
        "agent_a": name_a,
        "agent_b": name_b,
        "task": task,
        "score_a": mean_a,
        "score_b": mean_b,
        "difference": float(d.mean()) if len(d) else math.nan,
        "ci95": [low, high],
        "pairs": len(d),
        "p_value": p,
        "significant": bool(p < 0.05 and (low > 0 or high < 0)),
    }


def compare_markdown(rows: list[dict[str, Any]]) -> str:
    """The differences as a Markdown table."""
    lines = [
        "| agent A | agent B | task | score A | score B | B - A [95 % CI] | pairs | p (sign-flip) | |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        low, high = r["ci95"]
        lines.append(
            f"| `{r['agent_a']}` | `{r['agent_b']}` | {r['task']} | "
            f"{r['score_a']:.1f} | {r['score_b']:.1f} | "
            f"{r['difference']:+.1f} [{low:+.1f}, {high:+.1f}] | {r['pairs']} | {r['p_value']:.3g} | "
            f"{'significant' if r['significant'] else ''} |"
        )
    return "\n".join(lines) + "\n"


# -- the run -----------------------------------------------------------------------------------------------
def bench(
    agents: Sequence[str],
    taskset: TaskSet,
    out: Path,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, Any]:
    """Run `agents` (and the baseline) on every task of `taskset`; return the results document.

    Every agent is checked before any cell runs (`check_agent`).

    Raises:
        ValueError: A bad agent, or a baseline cell that failed (no score is possible without it).
    """
    parsed = [parse_bench_agent(text) for text in dict.fromkeys(agents)]
    for agent in parsed:
        check_agent(agent, taskset)
    everyone = [BenchAgent(BASELINE, False), *[a for a in parsed if a.text != BASELINE]]
    records = run_sweep(
        _cells(taskset, everyone),
        run_cell,
        out,
        backend=backend,
        workers=workers,
        address=address,
        description="bench",
    )
    results: dict[str, dict[str, dict]] = {a.text: {} for a in everyone}
    for record in records:
        cell = record["cell"]
        if record["status"] != "ok":
            last = record["error"].strip().splitlines()[-1]
            print(f"{cell['task']['name']:26s} {cell['agent']}: FAILED ({last})")
            result = {"status": "n/a", "reason": f"the cell failed: {last}"}
        else:
            result = record["result"]
        results[cell["agent"]][cell["task"]["name"]] = result
    baseline = {}
    for task, result in results[BASELINE].items():
        if result["status"] != "ok":
            raise ValueError(f"the baseline {BASELINE} could not run on {task}: {result['reason']}")
        baseline[task] = result["episodes"]
    cards = {a.text: scorecard(taskset, baseline, results[a.text]) for a in everyone}
    return results_document(taskset, cards)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark (or compare two results files) and write `bench.json` and `bench.md`."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--agent",
        "--agents",
        nargs="+",
        default=None,
        dest="agents",
        metavar="AGENT",
        help="built-in specs or package.module:factory (default: the built-in scoreboard)",
    )
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("A.json", "B.json"), default=None)
    parser.add_argument("--list", action="store_true", help="print the task set and exit")
    parser.add_argument(
        "--task-set",
        choices=[name for name in TASK_SETS if name in QUICK_OF],
        default=DEFAULT_TASK_SET,
        help=f"the task set (default {DEFAULT_TASK_SET}; earlier versions stay reproducible)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="the task set's quick subset (a smoke test, another hash)"
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="TEXT",
        help="a partial run: the tasks whose name contains one of TEXT (another set name and hash)",
    )
    parser.add_argument("--backend", choices=BACKENDS, default="process", help="where the cells run")
    parser.add_argument("--workers", type=int, default=None, help="parallel cells (default: CPU count)")
    parser.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray)")
    parser.add_argument("--seed", type=int, default=0, help="unused: the task set fixes the seeds")
    parser.add_argument("--out", type=Path, default=Path("results/bench"))
    args = parser.parse_args(argv)
    if args.compare is not None:
        a, b = (load_results(path) for path in args.compare)
        rows = compare_results(a, b)
        text = compare_markdown(rows)
        print(f"benchmark {a['benchmark']['name']} (hash {a['benchmark']['hash']}): B - A, paired over seeds")
        print(text)
        return {"differences": rows}
    taskset = QUICK_OF[args.task_set] if args.quick else TASK_SETS[args.task_set]
    if args.only:
        taskset = subset(taskset, args.only)
    if args.list:
        print(taskset.describe())
        print(SCORE_DOC)
        return {"benchmark": taskset.parameters()}
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    output_dir(args.out)
    backend_available(args.backend)
    print(taskset.describe(), flush=True)
    doc = bench(
        args.agents or list(BUILTIN_AGENTS), taskset, args.out, args.backend, args.workers, args.address
    )
    (args.out / "bench.json").write_text(json.dumps(doc, indent=1))
    text = markdown(doc)
    (args.out / "bench.md").write_text(text)
    print(text)
    print(f"wrote {args.out / 'bench.json'} and bench.md")
    return doc


if __name__ == "__main__":
    main()
