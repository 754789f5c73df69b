"""The task sets of `etmpc bench`: versioned, hashed protocols (tasks, seeds, length, NMPC settings).

A `TaskSet` fixes every parameter of a run and hashes them (`TaskSet.content_hash`); a test pins the hash of
every published version, so that a change comes as a new version, never as a silent edit. `BENCH_V1` is
the default; `BENCH_V0` stays defined because results were published under it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from etmpc_gym.disturbances import make_disturbance
from etmpc_gym.errors import GuaranteeWarning

__all__ = [
    "BASELINE",
    "BENCH_QUICK",
    "BENCH_V0",
    "BENCH_V0_QUICK",
    "BENCH_V1",
    "DEFAULT_TASK_SET",
    "QUICK_OF",
    "SCORE_DOC",
    "TASK_SETS",
    "BenchTask",
    "TaskSet",
    "make_env",
    "subset",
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
        name: The set's name with its version, e.g. `etmpc-bench-v1`.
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
)


def _mpc_fields(**overrides: Any) -> tuple[tuple[str, Any], ...]:
    """Every init field of `MPCSettings` but `HOW_NOT_WHAT`, defaults resolved now (a changed one shows)."""
    from etmpc_gym.mpc.settings import MPCSettings

    settings = MPCSettings(**overrides)
    skipped = HOW_NOT_WHAT + (TUBE_ONLY if settings.tightening != "feedback" else ())
    fields = [f.name for f in dataclasses.fields(settings) if f.init and f.name not in skipped]
    values = {name: getattr(settings, name) for name in fields}
    if settings.tightening != "feedback":
        values.update({k: v for k, v in TUBE_PINNED_AS.items() if values.get(k) is None})
    return tuple(sorted((k, v.tolist() if hasattr(v, "tolist") else v) for k, v in values.items()))


#: A disturbance of a task: name, bound (the supremum of `||w||`), extra arguments, and the bound the
#: controller assumes (`None`: the disturbance's own).
TaskDisturbance = tuple[str, float, tuple[tuple[str, Any], ...], float | None]
UNIFORM: TaskDisturbance = ("uniform", 0.01, (), None)
#: Impulses: about 4.5 kicks per 150-step episode, each of norm 2 rad/s on the joint velocities; the
#: terminal set Phi = {V <= alpha} is left from the goal by a kick of 1.23-1.42 (2-link arm) and
#: 1.42-1.61 rad/s (UR5) depending on its direction, so every kick near the goal leaves Phi. In v0 the
#: NMPC is designed for the kick's amplitude (its tightening at the cap from the start, a cautious plan
#: that holding costs nothing against).
IMPULSE_V0: TaskDisturbance = ("impulse", 2.0, (("rate", 0.03),), None)
#: v1: the same kicks, but the NMPC assumes the suite's continuous bound (`UNIFORM`'s 0.01): a kick is a
#: rare event outside its design, which pushes the arm out of Phi and which it must recover from. (Its
#: Lipschitz radii still reach their cap from step 2 or 3 of the horizon, but the first ones, dual mode's
#: invariance and the robust-bound check follow 0.01.)
IMPULSE_V1: TaskDisturbance = ("impulse", 2.0, (("rate", 0.03),), UNIFORM[1])
_ROBOTS = {"two_link": "TwoLinkArm", "ur5": "UR5"}
_KINDS: dict[str, tuple[str, tuple[tuple[str, Any], ...]]] = {
    "fixed": ("Trigger-v0", ()),
    "reach": ("ReachTrigger-v0", (("goal_period", 2.0),)),
    "track": ("ReachTrigger-v0", (("task", "track"),)),
}


def _tasks(
    robots: Sequence[str], kinds: Sequence[str], disturbances: Sequence[TaskDisturbance]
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
