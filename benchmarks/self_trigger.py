"""Self-triggered NMPC against periodic NMPC, fixed schedules and event-triggered agents.

Every agent runs the same seeds on the same task; per agent the means over seeds of: solves saved and
measurements saved against periodic NMPC (which measures and solves every step: `every:1`), the cost
ratio (closed-loop stage cost over periodic's), the ultimate-bound ratio (the largest `||x - x_goal||`
over the last `--tail` steps, over periodic's), and the violations of X and U (steps with a state outside
X, or an input before clipping outside U). Event-triggered agents (`cost:...`) run on the
recompute-or-hold environment and measure every step. `ball:RADIUS[,SPREAD]` is the ball self-trigger
(`SelfTriggeredMPC(env, "tube", 0.5, 0, ball=RADIUS, spread=SPREAD)`). Per robot and task (`--tasks fixed
reach track`; 10 seeds by default; the feedback tube by default, `--tightening`) the table ends with which
self-triggers dominate each fixed schedule (more measurements saved at no larger UB or cost ratio) and
the best self-trigger within the issue's target (UB ratio <= 1.6, cost ratio <= 1.01). Writes
`self_trigger.json`, `self_trigger.md`, `frontier.png` (measurements saved against the ultimate-bound
ratio: fixed schedules, event-triggered agents, self-triggers, learned ones with their spread over
training seeds) and `holds.png` (the hold length `k` along one episode, like the paper's Fig. 2).

`--train-ppo STEPS --train-seeds S ...` trains one PPO self-trigger per seed first. Each training is a cell
of the sweep engine (`OUT/runs/cells`, `--workers` at once, one core each) and so is each agent's set of
episodes (`OUT/evaluations/cells`): a rerun trains and plays only what is missing, and a model retrained
under the same path gets new episodes (its cells carry a hash of its files).

    python -m benchmarks.self_trigger --robots two_link --tasks fixed --train-ppo 80000 --train-seeds 0 1 2

    python -m benchmarks.self_trigger --robots two_link --tasks fixed --out results/self_trigger
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import etmpc_gym  # noqa: F401  (registers the environments)
from benchmarks.self_trigger_report import family, report_text, write_report
from benchmarks.self_trigger_scenario import (
    BASELINE,
    TASKS,
    TIGHTENING,
    Scenario,
    build,
    canonical,
    check_agent,
    run_event,
    run_self,
)
from benchmarks.self_trigger_training import (  # the learned self-triggers' trainings, re-exported
    LEARNED_PENALTY,
    LOCK,
    TRAINING_RECORD,
    learned_cells,
    train_learned,
    train_learned_cell,
)

__all__ = [
    "DEFAULT_AGENTS",
    "DEFAULT_SEEDS",
    "LEARNED_PENALTY",
    "LOCK",
    "TRAINING_RECORD",
    "benchmark",
    "evaluate_cell",
    "evaluation_cells",
    "learned_cells",
    "main",
    "step_overhead",
    "train_learned",
    "train_learned_cell",
]

DEFAULT_AGENTS = (
    "every:1",
    "every:2",
    "every:3",
    "every:4",
    "cost:1,0.01",
    "cost:2,0.1@feedback+dual",
    "self:tube,0.5,0.12",
    "self:tube,0.5,0.3",
    "self:paper,0.5",
    "ball:3,0.9",
    "ball:3.2,0.9",
    "ball:3.5,0.9",
)
#: Ten episode seeds (the first three are those of the earlier three-seed tables).
DEFAULT_SEEDS = (11, 23, 37, 41, 53, 67, 79, 83, 97, 101)


def evaluation_cells(scenario: Scenario, agents: list[str], seeds: list[int]) -> list[dict[str, Any]]:
    """One sweep cell per agent (the baseline first): every seed, keyed by what runs (a model's files)."""
    from agents.specs import parse_agent_spec
    from benchmarks.bench.learned import model_fingerprint

    cells = []
    for text in [BASELINE, *[a for a in agents if a != BASELINE]]:
        cell: dict[str, Any] = {"scenario": scenario.key(), "agent": text, "seeds": list(seeds)}
        spec = parse_agent_spec(canonical(text))
        if spec.kind == "learned":  # a retrained model under the same path is another cell
            cell["model"] = model_fingerprint(spec.path)
        cells.append(cell)
    return cells


def evaluate_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """A sweep cell: one agent's episodes on every seed (`run_self` or `run_event` records)."""
    env, agent, self_triggered = build(Scenario(**cell["scenario"]), cell["agent"])
    runner = run_self if self_triggered else run_event
    runs = [runner(env, agent, seed) for seed in cell["seeds"]]
    env.close()
    return {"self_triggered": self_triggered, "runs": runs}


def benchmark(
    scenario: Scenario,
    agents: list[str],
    seeds: list[int],
    tail: int = 50,
    out: Path | None = None,
    workers: int = 1,
) -> tuple[list[dict[str, Any]], dict[str, list[int]]]:
    """Rows of means over seeds per agent, and the holds of each self-triggered agent's first episode.

    With `out`, each agent's episodes are a cell of the sweep engine in `out` (`workers` at once): a rerun
    with more agents runs only theirs. Without, they run here, one after the other.

    Raises:
        ValueError: An agent's cell failed (its error's last line).
    """
    from benchmarks.sweep import run_sweep

    cells = evaluation_cells(scenario, agents, seeds)
    if out is None:
        results = [evaluate_cell(cell) for cell in cells]
    else:
        label = f"{scenario.robot} {scenario.task}"
        records = run_sweep(cells, evaluate_cell, Path(out), workers=workers, description=label)
        failed = [r for r in records if r["status"] != "ok"]
        if failed:
            last = failed[0]["error"].strip().splitlines()[-1]
            raise ValueError(f"the episodes of {failed[0]['cell']['agent']} failed: {last}")
        results = [r["result"] for r in records]
    runs = {cell["agent"]: result["runs"] for cell, result in zip(cells, results, strict=True)}
    kinds = {cell["agent"]: result["self_triggered"] for cell, result in zip(cells, results, strict=True)}
    rows = []
    base = runs[BASELINE]
    for text, results in runs.items():
        per_seed = []
        for r, b in zip(results, base, strict=True):
            ub, ub_base = max(r["distances"][-tail:]), max(b["distances"][-tail:])
            per_seed.append(
                (
                    100 * (1 - r["solves"] / b["solves"]),
                    100 * (1 - r["measurements"] / b["measurements"]),
                    r["cost"] / b["cost"],
                    ub / ub_base,
                    r["violations"],
                    r["wall"] / b["wall"],
                )
            )
        m = np.mean(per_seed, axis=0)
        rows.append(
            {
                "robot": scenario.robot,
                "task": scenario.task,
                "agent": text,
                "family": family(text, kinds[text]),
                "seeds": len(seeds),
                "solves_saved_pct": float(m[0]),
                "measurements_saved_pct": float(m[1]),
                "cost_ratio": float(m[2]),
                "ultimate_bound_ratio": float(m[3]),
                "ultimate_bound_ratio_max": float(np.max([p[3] for p in per_seed])),
                "violations": int(np.sum([p[4] for p in per_seed])),
                "wall_ratio": float(m[5]),
            }
        )
    holds = {t: r[0]["holds"] for t, r in runs.items() if r[0]["holds"]}
    return rows, holds


def step_overhead(scenario: Scenario, holds: tuple[int, ...], repeats: int = 3) -> dict[int, float]:
    """Wall time of a self-triggered episode over that of its torque steps plus its solves (median).

    Per hold `k` (`every:k`) and repeat, interleaved: one episode of the self-triggered environment
    (its wall time `W` and its solves' own time `S`, `info["solve_time"]`), then the same inputs replayed
    on the bare torque environment (`T`). The ratio `W / (T + S)` is what a self-triggered step costs
    beyond its `k` torque steps and one solve.
    """
    env = gym.make(scenario.env_id(True), episode_steps=scenario.steps, **scenario.env_kwargs()).unwrapped
    torque = env.torque_env
    ratios: dict[int, list[float]] = {k: [] for k in holds}
    for _ in range(repeats):
        for k in holds:
            env.reset(seed=11)
            inputs, solve_time = [], 0.0
            start = time.perf_counter()
            done = False
            while not done:
                _, _, terminated, truncated, info = env.step(k - 1)
                inputs.append(info["inputs"])
                solve_time += info["solve_time"]
                done = terminated or truncated
            wall = time.perf_counter() - start
            replay = np.concatenate(inputs)
            torque.reset(seed=11)
            start = time.perf_counter()
            for u in replay:
                torque.step(u)
            plain = time.perf_counter() - start
            ratios[k].append(wall / (plain + solve_time))
    return {k: float(np.median(v)) for k, v in ratios.items()}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=["two_link"], help="robot names or URDF paths")
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=["fixed"], help="the tasks")
    parser.add_argument(
        "--agents", nargs="+", default=list(DEFAULT_AGENTS), help="agent specs (and ball:RADIUS[,SPREAD])"
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS), help="episode seeds")
    parser.add_argument("--steps", type=int, default=200, help="plant steps per episode")
    parser.add_argument("--bound", type=float, default=0.01, help="uniform disturbance bound")
    parser.add_argument("--horizon", type=int, default=20, help="NMPC horizon N")
    parser.add_argument("--tightening", default=TIGHTENING, help="the robust design (MPCSettings.tightening)")
    parser.add_argument("--tail", type=int, default=50, help="steps of the ultimate bound")
    parser.add_argument(
        "--goal-box",
        type=float,
        default=None,
        help="reaching: half-width (rad) of the goal box and of each goal step (spread, reach; v2 UR5: 0.25)",
    )
    parser.add_argument("--out", type=Path, default=Path("results/self_trigger"), help="output folder")
    parser.add_argument(
        "--train-ppo", type=int, default=0, help="train PPO self-triggers for this many steps"
    )
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2], help="PPO training seeds")
    parser.add_argument(
        "--workers", type=int, default=1, help="trainings at once (cells of the sweep, one core each)"
    )
    parser.add_argument(
        "--overhead",
        action="store_true",
        help="only measure a step's cost against its torque steps and solve",
    )
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    for text in args.agents:
        check_agent(text)  # bad specs fail before any episode
    args.out.mkdir(parents=True, exist_ok=True)
    if args.goal_box is not None and set(args.tasks) != {"reach"}:
        parser.error("--goal-box applies to --tasks reach only")
    scenarios = [
        Scenario(robot, task, args.steps, args.bound, args.horizon, args.tightening, goal_box=args.goal_box)
        for robot in args.robots
        for task in args.tasks
    ]
    if args.overhead:
        for scenario in scenarios:
            ratios = step_overhead(scenario, (1, 2, 4))
            for k, value in ratios.items():
                print(
                    f"{scenario.robot} {scenario.task} every:{k}: episode wall / (torque steps + solves) = "
                    f"{value:.3f} (median of 3)"
                )
        return 0
    rows, holds = [], {}
    for scenario in scenarios:
        agents = list(args.agents)
        if args.train_ppo:
            runs = args.out / "runs"
            agents += train_learned(scenario, args.train_ppo, args.train_seeds, runs, workers=args.workers)
        scenario_rows, scenario_holds = benchmark(
            scenario, agents, args.seeds, args.tail, args.out / "evaluations", args.workers
        )
        rows += scenario_rows
        holds[f"{scenario.robot}/{scenario.task}"] = scenario_holds
    header = (
        f"uniform {args.bound:g}, tightening {args.tightening}, seeds {args.seeds}, {args.steps} steps, "
        f"N = {args.horizon}; UB = max ||x - x_goal|| over the last {args.tail} steps; baseline {BASELINE} "
        "(periodic NMPC)"
    )
    text, summary = report_text(rows, header)
    print(text)
    write_report(text, rows, summary, holds, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
