"""Per-goal cost of the goal-conditioned tasks: moving the NMPC to a new goal, against a warm solve.

Per robot, a parametric NMPC (`MPCSettings(parametric=True)`, horizon 20, dt 0.05) and `--goals` tasks
drawn by the robot's `ReachEnv` sampler (seeded). For every task, interleaved:

- `set_goal`: the whole per-goal work (`RobustNMPC.set_goal`: linearisation at the goal, DARE, the levels
  of the terminal set, the new runtime parameter; `GoalTerminalDesign`), wall time;
- the cold solve from the task's start to that goal, then a warm one (wall time), on the same compiled
  solver (checked: never rebuilt);

and whether the cold solve succeeded. The loop is repeated `--repeats` times (default 3); each repeat
gives the median of each call over its goals; the table shows the median over the repeats and their range
(min - max). Target: `set_goal` at most 20 ms on UR5 (a new goal every episode costs less than a
handful of solves).

    python -m benchmarks.speed.goal --robots two_link ur5 --out results/goal_speed
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from etmpc_gym.envs.reach import ReachEnv
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.robots import load_robot

TARGET_MS = {"ur5": 20.0}


def measure(
    robot_name: str, goals: int = 20, repeats: int = 3, horizon: int = 20, seed: int = 0
) -> dict[str, Any]:
    """Time `set_goal` and the solves on `goals` sampled tasks, `repeats` times (see the module docstring)."""
    robot = load_robot(robot_name)
    mpc = RobustNMPC(robot, parametric=True, horizon=horizon)
    env = ReachEnv(robot)
    env.reset(seed=seed)
    tasks = [env.sampler.sample(env.np_random) for _ in range(goals)]
    mpc.set_goal(tasks[0].goal)  # builds the per-goal design once (compiled functions, calibration)
    solver = mpc._solver
    per_repeat = []
    successes = 0
    for _ in range(repeats):
        times: dict[str, list[float]] = {"set_goal": [], "cold_solve": [], "warm_solve": []}
        for task in tasks:
            start = time.perf_counter()
            mpc.set_goal(task.goal)
            times["set_goal"].append(time.perf_counter() - start)
            mpc.reset()
            plan = mpc.solve(task.start)
            times["cold_solve"].append(plan.wall_time)
            successes += plan.success
            times["warm_solve"].append(mpc.solve(plan.x[1], shift=1).wall_time)
        per_repeat.append({key: float(np.median(value)) for key, value in times.items()})
    row: dict[str, Any] = {"robot": robot_name, "goals": goals, "repeats": per_repeat}
    for key in ("set_goal", "cold_solve", "warm_solve"):
        values = [r[key] for r in per_repeat]
        row[key + "_median"] = float(np.median(values))
        row[key + "_range"] = (float(min(values)), float(max(values)))
    row["rebuilt"] = mpc._solver is not solver
    row["cold_success"] = successes / (goals * repeats)
    target = TARGET_MS.get(robot_name)
    row["target_ms"] = target
    row["passed"] = None if target is None else row["set_goal_median"] * 1e3 <= target
    return row


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of the rows."""

    def ms(row: dict[str, Any], key: str) -> str:
        low, high = row[key + "_range"]
        return f"{row[key + '_median'] * 1e3:.2f} ({low * 1e3:.2f} - {high * 1e3:.2f})"

    lines = [
        "| robot | set_goal ms | cold solve ms | warm solve ms | cold success | rebuilt | target |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        target = (
            "-"
            if row["target_ms"] is None
            else f"<= {row['target_ms']:g} ms " + ("PASS" if row["passed"] else "FAIL")
        )
        lines.append(
            f"| {row['robot']} | {ms(row, 'set_goal')} | {ms(row, 'cold_solve')} | {ms(row, 'warm_solve')} "
            f"| {row['cold_success']:.0%} | {'yes' if row['rebuilt'] else 'no'} | {target} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command line: measure, print the table, write `goal_speed.json` and `goal_speed.md`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=["two_link", "ur5"])
    parser.add_argument("--goals", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("results/goal_speed"))
    args = parser.parse_args(argv)
    if args.goals < 1 or args.repeats < 1:
        parser.error("--goals and --repeats must be >= 1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        rows = [measure(name, args.goals, args.repeats, args.horizon) for name in args.robots]
    text = table(rows)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "goal_speed.md").write_text(text)
    (args.out / "goal_speed.json").write_text(json.dumps({"rows": rows}, indent=2))
    return {"rows": rows}


if __name__ == "__main__":
    main()
