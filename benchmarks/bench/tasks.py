"""The task sets of `etmpc bench`: hashed protocols (tasks, seeds, length, NMPC settings) and their envs.

A `TaskSet` fixes every parameter of a run and hashes them (`TaskSet.content_hash`); a test pins the hash of
every published version (`benchmarks.bench.versions`), so that a change comes as a new version, never as a
silent edit. `make_env` builds a task's environment for an agent: the one environment of every runner.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from dataclasses import dataclass
from typing import Any

from etmpc_gym.disturbances import make_disturbance
from etmpc_gym.errors import GuaranteeWarning

__all__ = [
    "BASELINE",
    "SCORE_DOC",
    "STATISTICS_DOC",
    "BenchTask",
    "TaskSet",
    "make_env",
    "self_trigger_id",
]

BASELINE = "periodic:1"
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
#: The statistics of a set that carries them (v2 on): what its overall intervals and `--compare` compute.
STATISTICS_DOC = """\
Overall: the mean score and the interquartile mean (IQM) of the (task, seed) episode scores, each with a
95 % percentile interval from 2000 bootstrap resamples stratified by task (the seeds of every task
resampled with replacement, every task kept). --compare: per task, the paired sign-flip test of B - A over
the seeds, its p-values Holm-adjusted across the tasks compared (family-wise error 0.05)."""


# -- the task set ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BenchTask:
    """One task of a task set: a trigger environment, its task options and a disturbance.

    Attributes:
        name: Short unique name, e.g. `two_link/reach/impulse`.
        env_id: The registered trigger environment.
        options: The environment's task options as sorted `(name, value)` pairs (e.g. `goal_period`).
        disturbance: A name of `etmpc_gym.disturbances.DISTURBANCES`.
        disturbance_bound: The supremum of `||w||` (`None`: the disturbance's own default, e.g. `"none"`).
        disturbance_options: Extra arguments of the disturbance (e.g. the impulses' `rate`), sorted pairs.
        assumed_bound: The bound on `||w||` the controller is designed for (its tightening, robust bound
            and dual-mode invariance), or `None` for `disturbance_bound` itself (v0). Smaller than
            `disturbance_bound` for rare large kicks: the NMPC is not told their amplitude.
    """

    name: str
    env_id: str
    options: tuple[tuple[str, Any], ...]
    disturbance: str
    disturbance_bound: float | None
    disturbance_options: tuple[tuple[str, Any], ...] = ()
    assumed_bound: float | None = None

    @property
    def controller_bound(self) -> float | None:
        """The disturbance bound the NMPC assumes."""
        return self.disturbance_bound if self.assumed_bound is None else self.assumed_bound

    @property
    def robot(self) -> str:
        """The robot: a generic id's `robot` option (a name or a URDF path), else the name's first part."""
        return str(dict(self.options).get("robot", self.name.split("/")[0]))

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
            None if data["disturbance_bound"] is None else float(data["disturbance_bound"]),
            tuple(sorted(data["disturbance_options"].items())),
            None if data.get("assumed_bound") is None else float(data["assumed_bound"]),
        )


@dataclass(frozen=True)
class TaskSet:
    """A named, versioned benchmark protocol: tasks, seeds, episode length, NMPC settings, tolerances.

    Attributes:
        name: The set's name with its version, e.g. `etmpc-bench-v1`.
        tasks: The tasks.
        seeds: Episode seeds, the same for every agent (the comparison is paired over them).
        steps: Steps per episode.
        mpc: Every init field of `MPCSettings`, as sorted `(name, value)` pairs.
        cost_tolerance: Largest cost ratio to periodic NMPC that counts as equal quality.
        bound_tolerance: Largest ultimate-bound ratio to periodic NMPC that counts as equal quality.
        tube_fallback: With `tightening="feedback"`: the tightening a task runs where the tube's design
            raises (`"lipschitz"`, recorded per task as uncertified), or `None` (the task is then n/a).
        time_models: The plant time models an agent may ask for (`discrete`, `continuous`); an agent
            asking for another one is n/a.
        statistics: The set's statistics (`STATISTICS_DOC`: stratified intervals, Holm-adjusted
            comparisons), or `None` (v0, v1: the intervals `SCORE_DOC` describes).
    """

    name: str
    tasks: tuple[BenchTask, ...]
    seeds: tuple[int, ...]
    steps: int
    mpc: tuple[tuple[str, Any], ...]
    cost_tolerance: float = 1.01
    bound_tolerance: float = 1.2
    tube_fallback: str | None = None
    time_models: tuple[str, ...] = ("discrete",)
    statistics: str | None = None

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the protocol as JSON data (what the hash covers).

        `tube_fallback`, `time_models` and `statistics` appear only when they differ from their defaults,
        so that the sets pinned before they existed keep their hashes.
        """
        data = {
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
        if self.tube_fallback is not None:
            data["tube_fallback"] = self.tube_fallback
        if self.time_models != ("discrete",):
            data["time_models"] = list(self.time_models)
        if self.statistics is not None:
            data["statistics"] = self.statistics
        return data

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
        if self.tube_fallback is not None:
            lines.append(
                f"  where the feedback tube's design raises: the {self.tube_fallback} tightening, "
                "labelled uncertified (its design and robust bound printed per task)"
            )
        for task in self.tasks:
            options = ", ".join(f"{k}={v}" for k, v in task.options) or "fixed task"
            extra = "".join(f", {k}={v}" for k, v in task.disturbance_options)
            if task.assumed_bound is not None:
                extra += f", NMPC assumes {task.assumed_bound:g}"
            bound = "" if task.disturbance_bound is None else f" {task.disturbance_bound:g}"
            lines.append(f"  {task.name:26s} {task.env_id} ({options}); {task.disturbance}{bound}{extra}")
        return "\n".join(lines)


#: Fields of `MPCSettings` that choose how the OCP is solved, not what its solution is (the closed loop
#: agrees to round-off, which the NMPC's tests check): a task set leaves them out, so that such a solver
#: option, added or changed, keeps the published hashes and cells; they run at their defaults.
#: `max_solve_time` is a safeguard of a controller in the loop, not part of the OCP; at its default (no
#: limit) every solve runs to its end, and a benchmark never sets it (its results must not depend on the
#: machine's speed).
HOW_NOT_WHAT = ("linearisation", "linearisation_flags", "rti_hpipm_mode", "max_solve_time")
#: The feedback tube's design knobs: they act only with `tightening="feedback"`, so a task set that runs
#: another tightening does not carry the ones added after v1 was pinned, and keeps the two it had at the
#: values they had then (they now default to `None`, "searched"), so that its hash stays what it was.
TUBE_PINNED_AS = {"feedback_input_fraction": 1.0, "feedback_omega": 15.0}
TUBE_ONLY = (
    "feedback_acceleration",
    "feedback_metric",
    "feedback_position_margin",
    "feedback_velocity_fraction",
    "feedback_goal_region",
)
#: Settings that a task set carries only when given: a goal region is a robot's own (no set shares one).
ONLY_WHEN_GIVEN = ("feedback_goal_region",)


def _mpc_fields(**overrides: Any) -> tuple[tuple[str, Any], ...]:
    """Every init field of `MPCSettings` but `HOW_NOT_WHAT`, defaults resolved now (a changed one shows)."""
    from etmpc_gym.mpc.settings import MPCSettings

    settings = MPCSettings(**overrides)
    skipped = HOW_NOT_WHAT + (TUBE_ONLY if settings.tightening == "lipschitz" else ())
    skipped += tuple(name for name in ONLY_WHEN_GIVEN if getattr(settings, name) is None)
    fields = [f.name for f in dataclasses.fields(settings) if f.init and f.name not in skipped]
    values = {name: getattr(settings, name) for name in fields}
    if settings.tightening == "lipschitz":
        values.update({k: v for k, v in TUBE_PINNED_AS.items() if values.get(k) is None})
    return tuple(sorted((k, v.tolist() if hasattr(v, "tolist") else v) for k, v in values.items()))


def self_trigger_id(env_id: str) -> str:
    """The self-triggered twin of a trigger environment id (`...Trigger-v0` -> `...SelfTrigger-v0`).

    Raises:
        ValueError: `env_id` is not a trigger environment's id, or has no registered twin.
    """
    import etmpc_gym

    twin = env_id.removesuffix("Trigger-v0") + "SelfTrigger-v0"
    if not env_id.endswith("Trigger-v0") or twin not in etmpc_gym.SELF_TRIGGER_ENV_IDS:
        raise ValueError(f"{env_id} has no self-triggered twin (self-triggered agents run on one)")
    return twin


def make_env(task: BenchTask, taskset: TaskSet, settings: Any = None, **env_options: Any) -> Any:
    """The environment of `task` (no solve price; `env_options`: an agent spec's options).

    A spec with `self_triggered=True` (`agents.specs.SELF_TRIGGER_KINDS`) gets the task's self-triggered
    twin (`self_trigger_id`), whose episode is `taskset.steps` plant steps; every other one the task's
    trigger environment. `settings` replaces the set's NMPC settings (a tube fallback, a study's grid).
    """
    import gymnasium as gym

    import etmpc_gym  # noqa: F401  (registers the environments)

    self_triggered = env_options.pop("self_triggered", False)
    env_id = self_trigger_id(task.env_id) if self_triggered else task.env_id
    length = {"episode_steps": taskset.steps} if self_triggered else {"max_episode_steps": taskset.steps}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # robust bound, tightening cap, dual-mode warnings
        env = gym.make(
            env_id,
            disturbance=task.disturbance,
            disturbance_bound=task.controller_bound,
            disturbance_kwargs=dict(task.disturbance_options),
            mpc_settings=taskset.settings() if settings is None else settings,
            solve_penalty=0.0,
            **length,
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
