"""The published task sets of `etmpc bench` (`TASK_SETS`), their quick subsets, and partial runs (`subset`).

`BENCH_V1` is the default; `BENCH_V0` stays defined because results were published under it; `BENCH_V2`
runs the self-designing feedback tube on three arms, three kinds of task and three disturbances.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from benchmarks.bench.tasks import STATISTICS_DOC, BenchTask, TaskSet, _mpc_fields

__all__ = [
    "BENCH_QUICK",
    "BENCH_V0",
    "BENCH_V0_QUICK",
    "BENCH_V1",
    "BENCH_V2",
    "BENCH_V2_QUICK",
    "DEFAULT_TASK_SET",
    "QUICK_OF",
    "TASK_SETS",
    "V2_ROBOT_BOUNDS",
    "V2_ROBOT_OPTIONS",
    "V2_SEEDS",
    "subset",
]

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
#: v2: the adversary (`etmpc_gym.adversary`): a state-aware disturbance that steers, through the NMPC's own
#: model, towards the nearest limit of X, within the same bound as the uniform one (the NMPC's design).
ADVERSARIAL: TaskDisturbance = ("adversarial", 0.01, (), None)
_ROBOTS = {"two_link": "TwoLinkArm", "ur5": "UR5", "panda": "Panda"}
_KINDS: dict[str, tuple[str, tuple[tuple[str, Any], ...]]] = {
    "fixed": ("Trigger-v0", ()),
    "reach": ("ReachTrigger-v0", (("goal_period", 2.0),)),
    "track": ("ReachTrigger-v0", (("task", "track"),)),
}


def _tasks(
    robots: Sequence[str],
    kinds: Sequence[str],
    disturbances: Sequence[TaskDisturbance],
    robot_options: dict[tuple[str, str], tuple[tuple[str, Any], ...]] | None = None,
    robot_bounds: dict[str, float] | None = None,
) -> tuple[BenchTask, ...]:
    """The tasks `robots x kinds x disturbances`; `robot_bounds[robot]` replaces the continuous bound 0.01.

    A robot's own bound replaces every disturbance's bound equal to `UNIFORM`'s (uniform, the adversary)
    and, for the impulses, the bound the NMPC assumes; the kicks keep their amplitude.
    """
    extra_options, bounds = robot_options or {}, robot_bounds or {}

    def own(robot: str, value: float | None) -> float | None:
        return bounds.get(robot, value) if value == UNIFORM[1] else value

    return tuple(
        BenchTask(
            f"{robot}/{kind}/{name}",
            f"etmpc_gym/{_ROBOTS[robot]}{_KINDS[kind][0]}",
            tuple(sorted(_KINDS[kind][1] + extra_options.get((robot, kind), ()))),
            name,
            own(robot, bound),
            extra,
            own(robot, assumed),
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
#: Seeds of v2: enough for a 5-point paired difference on one task to be found at 80 % power under a Holm
#: correction across the set's 27 tasks (the computation is in docs/benchmark.md).
V2_SEEDS = tuple(range(20))
#: Version 2: the NMPC with the self-designing feedback tube (`tightening="feedback"`, nothing tuned by
#: hand), its robust bound and certificate kind recorded per task; 3 robots (the 2-link arm, UR5, Panda) x
#: (fixed, reaching, tracking) x (uniform 0.01, v1's impulses, the adversary at 0.01) = 27 tasks, 20 seeds,
#: 200 steps (10 s: the ultimate bound is read over the last 2 s), N = 20; Panda's at its own bound
#: (`V2_ROBOT_BOUNDS`). Where the tube's design raises the task runs the Lipschitz tightening, labelled
#: uncertified with the design's reason.
#: v2's per-robot task options. UR5's reaching task draws its goals in a box of 0.25 rad about the robot's
#: own goal, each at most 0.25 rad from the last: over the default box (0.8 rad) no ancillary feedback of
#: the tube's search contracts, and the task would run the Lipschitz tightening without a guarantee.
V2_ROBOT_OPTIONS: dict[tuple[str, str], tuple[tuple[str, Any], ...]] = {
    ("ur5", "reach"): (("reach", 0.25), ("spread", 0.25)),
    # over the default sweep (0.8 rad, amplitude 0.3) no tube covers 0.01 (best 0.00059): over this one 0.0128
    ("ur5", "track"): (("amplitude", 0.2), ("spread", 0.25)),
    # Panda at 0.003: its own start (0.80 from the goal) has no first plan; halfway the tube covers 0.0081
    # with holds of up to 13 steps; reaching in 0.1 rad covers 0.0086 (0.25 rad: none covers 0.003);
    # tracking references of amplitude 0.1 about goals in 0.1 rad cover 0.0064
    ("panda", "fixed"): (("start_fraction", 0.5),),
    ("panda", "reach"): (("reach", 0.1), ("spread", 0.1)),
    ("panda", "track"): (("amplitude", 0.1), ("spread", 0.1)),
}
#: v2's per-robot disturbance bounds (in place of 0.01): Panda's tube covers no 0.01 on any task (its
#: robust bound from the robot's own start is 0.0033, and 0.003 is the design target of the tube on Panda).
V2_ROBOT_BOUNDS: dict[str, float] = {"panda": 0.003}
BENCH_V2 = TaskSet(
    "etmpc-bench-v2",
    _tasks(
        ("two_link", "ur5", "panda"),
        ("fixed", "reach", "track"),
        (UNIFORM, IMPULSE_V1, ADVERSARIAL),
        V2_ROBOT_OPTIONS,
        V2_ROBOT_BOUNDS,
    ),
    V2_SEEDS,
    200,
    _mpc_fields(horizon=20, tightening="feedback"),
    tube_fallback="lipschitz",
    statistics=STATISTICS_DOC,
)
#: v2's smoke test: the 2-link arm's fixed and tracking tasks under the adversary, 2 seeds, 30 steps.
BENCH_V2_QUICK = dataclasses.replace(
    BENCH_V2,
    name="etmpc-bench-v2-quick",
    tasks=_tasks(("two_link",), ("fixed", "track"), (ADVERSARIAL,)),
    seeds=(0, 1),
    steps=30,
)
#: Every task set by name; `DEFAULT_TASK_SET` is the one `etmpc bench` runs.
TASK_SETS = {s.name: s for s in (BENCH_V1, BENCH_V0, BENCH_V2, BENCH_QUICK, BENCH_V0_QUICK, BENCH_V2_QUICK)}
DEFAULT_TASK_SET = BENCH_V1.name
#: The quick subset of each full set.
QUICK_OF = {BENCH_V1.name: BENCH_QUICK, BENCH_V0.name: BENCH_V0_QUICK, BENCH_V2.name: BENCH_V2_QUICK}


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
