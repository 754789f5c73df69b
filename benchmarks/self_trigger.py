"""Self-triggered NMPC against periodic NMPC, fixed schedules and event-triggered agents.

Every agent runs the same seeds on the same task; per agent the means over seeds of: solves saved and
measurements saved against periodic NMPC (which measures and solves every step: `every:1`), the cost
ratio (closed-loop stage cost over periodic's), the ultimate-bound ratio (the largest `||x - x_goal||`
over the last `--tail` steps, over periodic's), and the violations of X and U (steps with a state outside
X, or an input before clipping outside U). Event-triggered agents (`cost:...`) run on the
recompute-or-hold environment and measure every step. `ball:RADIUS[,SPREAD]` is the ball self-trigger
(`SelfTriggeredMPC(env, "tube", 0.5, 0, ball=RADIUS, spread=SPREAD)`). Per robot and task (`--tasks fixed
reach`; 10 seeds by default; the feedback tube by default, `--tightening`) the table ends with which
self-triggers dominate each fixed schedule (more measurements saved at no larger UB or cost ratio) and
the best self-trigger within the issue's target (UB ratio <= 1.6, cost ratio <= 1.01). Writes
`self_trigger.json`, `self_trigger.md`, `frontier.png` (measurements saved against the ultimate-bound
ratio: fixed schedules, event-triggered agents, self-triggers, learned ones) and `holds.png` (the hold
length `k` along one episode, like the paper's Fig. 2).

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
    check_agent,
    run_event,
    run_self,
)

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
#: Learned self-triggers: `--train-ppo STEPS` trains one per `--train-seeds` through `agents.learned.train`.
LEARNED_PENALTY = 1e-4


def train_learned(
    scenario: Scenario, timesteps: int, seeds: list[int], out: Path, penalty: float = LEARNED_PENALTY
) -> list[str]:
    """Train PPO self-triggers (one per seed) on the scenario's self-triggered id; their `learned:` specs."""
    from agents.learned import TrainConfig, train

    specs = []
    for seed in seeds:
        config = TrainConfig(
            env_id=scenario.env_id(True),
            env_kwargs={
                **scenario.env_kwargs(),
                "episode_steps": scenario.steps,
                "solve_penalty": penalty,
                "measurement_penalty": penalty,
            },
            algo="ppo",
            total_timesteps=timesteps,
            seed=seed,
            eval_freq=max(timesteps // 8, 1),
            n_envs=4,
            background_eval=False,  # the evaluation in this process: simplest on a loaded machine
            vec_env="dummy",  # one process, one core
            checkpoint_freq=0,
            tensorboard=False,
        )
        result = train(config, out / f"ppo_{scenario.robot}_{scenario.task}_seed{seed}")
        specs.append(f"learned:{result.model.resolve()}")
    return specs


def benchmark(
    scenario: Scenario, agents: list[str], seeds: list[int], tail: int = 50
) -> tuple[list[dict[str, Any]], dict[str, list[int]]]:
    """Rows of means over seeds per agent, and the holds of each self-triggered agent's first episode."""
    agents = [BASELINE, *[a for a in agents if a != BASELINE]]
    runs: dict[str, list[dict[str, Any]]] = {}
    kinds: dict[str, bool] = {}
    for text in agents:
        env, agent, self_triggered = build(scenario, text)
        runner = run_self if self_triggered else run_event
        runs[text] = [runner(env, agent, seed) for seed in seeds]
        kinds[text] = self_triggered
        env.close()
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
    parser.add_argument("--out", type=Path, default=Path("results/self_trigger"), help="output folder")
    parser.add_argument(
        "--train-ppo", type=int, default=0, help="train PPO self-triggers for this many steps"
    )
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2], help="PPO training seeds")
    parser.add_argument(
        "--overhead",
        action="store_true",
        help="only measure a step's cost against its torque steps and solve",
    )
    args = parser.parse_args(argv)
    for text in args.agents:
        check_agent(text)  # bad specs fail before any episode
    args.out.mkdir(parents=True, exist_ok=True)
    scenarios = [
        Scenario(robot, task, args.steps, args.bound, args.horizon, args.tightening)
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
            agents += train_learned(scenario, args.train_ppo, args.train_seeds, args.out / "runs")
        scenario_rows, scenario_holds = benchmark(scenario, agents, args.seeds, args.tail)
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
