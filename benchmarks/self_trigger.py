"""Self-triggered NMPC against periodic NMPC, fixed schedules and event-triggered agents.

Every agent runs the same seeds on the same task; per agent the means over seeds of: solves saved and
measurements saved against periodic NMPC (which measures and solves every step: `every:1`), the cost
ratio (closed-loop stage cost over periodic's), the ultimate-bound ratio (the largest `||x - x_goal||`
over the last `--tail` steps, over periodic's), and the violations of X and U (steps with a state outside
X, or an input before clipping outside U). Event-triggered agents (`cost:...`) run on the
recompute-or-hold environment and measure every step. Writes `self_trigger.json`, `self_trigger.md`,
`frontier.png` (measurements saved against the ultimate-bound ratio) and `holds.png` (the hold length
`k` along one episode, like the paper's Fig. 2).

    python -m benchmarks.self_trigger --robots two_link --out results/self_trigger
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import etmpc_gym  # noqa: F401  (registers the environments)
from agents.evaluation import run_episode
from agents.specs import make_agent, parse_agent_spec
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings

DEFAULT_AGENTS = (
    "every:1",
    "every:2",
    "every:3",
    "every:4",
    "cost:1,0.01",
    "cost:2,0.1@feedback+dual",
    "self:tube,0.9,0.03",
    "self:tube,0.9,0.12",
    "self:tube,0.5,0.12",
    "self:cost,0.9,0.12",
    "self:paper,0.5",
)
#: Learned self-triggers: `--train-ppo STEPS` trains one per `--train-seeds` through `agents.learned.train`.
LEARNED_PENALTY = 1e-4
BASELINE = "every:1"


def _env(robot: str, spec: Any, steps: int, bound: float, horizon: int) -> gym.Env:
    kwargs = spec.env_kwargs
    self_triggered = kwargs.pop("self_triggered", False)
    common = {
        "robot": robot,
        "disturbance": "uniform",
        "disturbance_bound": bound,
        "mpc_settings": MPCSettings(horizon=horizon),
        "solve_penalty": 0.0,
        "report_timing": False,
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        if self_triggered:
            return gym.make(
                "etmpc_gym/ManipulatorSelfTrigger-v0", episode_steps=steps, **common, **kwargs
            ).unwrapped
        return gym.make("etmpc_gym/ManipulatorTrigger-v0", max_episode_steps=steps, **common, **kwargs)


def run_self(env: Any, agent: Any, seed: int) -> dict[str, Any]:
    """One self-triggered episode: per plant step distances, costs, violations; the holds."""
    obs, _ = env.reset(seed=seed)
    distances, costs, ks, viol = [], [], [], 0
    start = time.perf_counter()
    while True:
        action, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        distances += info["distances"].tolist()
        costs += info["stage_costs"].tolist()
        ks.append(int(info["steps"]))
        viol += int(np.sum((info["violation_X"] > 1e-9) | (info["violation_U"] > 1e-9)))
        if terminated or truncated:
            break
    return {
        "distances": distances,
        "cost": float(np.sum(costs)),
        "solves": int(info["n_solves"]),
        "measurements": int(info["measurements"]),
        "violations": viol,
        "holds": ks,
        "wall": time.perf_counter() - start,
    }


def run_event(env: gym.Env, agent: Any, seed: int) -> dict[str, Any]:
    """One event-triggered episode (measures every step)."""
    start = time.perf_counter()
    log = run_episode(env, agent, seed)
    a = log.as_arrays()
    dt = env.unwrapped.torque_env.dt
    return {
        "distances": a["distance"].tolist(),
        "cost": float(a["stage_cost"].sum()) / dt,  # `-reward_cost` is `L dt`; the holds record `L`
        "solves": int(a["solved"].sum()),
        "measurements": len(a["distance"]),
        "violations": int((a["constraint_violation"] > 1e-9).sum()),
        "holds": [],
        "wall": time.perf_counter() - start,
    }


def train_learned(
    robot: str, timesteps: int, seeds: list[int], steps: int, bound: float, horizon: int, out: Path
) -> list[str]:
    """Train PPO self-triggers (one per seed) on the self-triggered id; returns their `learned:` specs."""
    from agents.learned import TrainConfig, train

    specs = []
    for seed in seeds:
        config = TrainConfig(
            env_id="etmpc_gym/ManipulatorSelfTrigger-v0",
            env_kwargs={
                "robot": robot,
                "disturbance": "uniform",
                "disturbance_bound": bound,
                "mpc_settings": MPCSettings(horizon=horizon),
                "episode_steps": steps,
                "solve_penalty": LEARNED_PENALTY,
                "measurement_penalty": LEARNED_PENALTY,
            },
            algo="ppo",
            total_timesteps=timesteps,
            seed=seed,
            eval_freq=max(timesteps // 8, 1),
            n_envs=4,
            background_eval=False,  # the evaluation in this process: simplest on a loaded machine
            checkpoint_freq=0,
            tensorboard=False,
        )
        result = train(config, out / f"ppo_{robot}_seed{seed}")
        specs.append(f"learned:{result.model.resolve()}")
    return specs


def benchmark(
    robot: str, agents: list[str], seeds: list[int], steps: int, bound: float, horizon: int, tail: int
) -> tuple[list[dict[str, Any]], dict[str, list[int]]]:
    """Rows of means over seeds per agent, and the holds of each self-triggered agent's first episode."""
    agents = [BASELINE, *[a for a in agents if a != BASELINE]]
    runs: dict[str, list[dict[str, Any]]] = {}
    for text in agents:
        spec = parse_agent_spec(text)
        learned_self = spec.kind == "learned" and "SelfTrigger" in _learned_env_id(spec.path)
        if learned_self:
            spec = dataclasses.replace(spec, env_options=(("self_triggered", True),))
        env = _env(robot, spec, steps, bound, horizon)
        agent = make_agent(spec, env)
        runner = run_self if spec.kind in ("self", "every") or learned_self else run_event
        runs[text] = [runner(env, agent, seed) for seed in seeds]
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
                "robot": robot,
                "agent": text,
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


def step_overhead(
    robot: str, holds: tuple[int, ...], steps: int, bound: float, horizon: int, repeats: int = 3
) -> dict[int, float]:
    """Wall time of a self-triggered episode over that of its torque steps plus its solves (median).

    Per hold `k` (`every:k`) and repeat, interleaved: one episode of the self-triggered environment
    (its wall time `W` and its solves' own time `S`, `info["solve_time"]`), then the same inputs replayed
    on the bare torque environment (`T`). The ratio `W / (T + S)` is what a self-triggered step costs
    beyond its `k` torque steps and one solve.
    """
    env = gym.make(
        "etmpc_gym/ManipulatorSelfTrigger-v0",
        robot=robot,
        disturbance="uniform",
        disturbance_bound=bound,
        mpc_settings=MPCSettings(horizon=horizon),
        episode_steps=steps,
    ).unwrapped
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


def _learned_env_id(path: str | None) -> str:
    """The environment id a learned model was trained on (its metadata)."""
    from agents.learned.storage import resolve_model

    _, meta, _ = resolve_model(path)
    return json.loads(meta.read_text())["env_id"]


def learned_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The learned self-triggers' spread over their training seeds: one row per robot (mean, min, max)."""
    out = []
    for robot in sorted({r["robot"] for r in rows}):
        learned = [r for r in rows if r["robot"] == robot and r["agent"].startswith("learned:")]
        if not learned:
            continue
        row: dict[str, Any] = {"robot": robot, "agent": f"learned PPO ({len(learned)} training seeds)"}
        for key in ("solves_saved_pct", "measurements_saved_pct", "cost_ratio", "ultimate_bound_ratio"):
            values = [r[key] for r in learned]
            row[key] = float(np.mean(values))
            row[key + "_range"] = (float(np.min(values)), float(np.max(values)))
        row["ultimate_bound_ratio_max"] = max(r["ultimate_bound_ratio_max"] for r in learned)
        row["violations"] = int(sum(r["violations"] for r in learned))
        out.append(row)
    return out


def markdown(rows: list[dict[str, Any]], header: str) -> str:
    """The table of rows."""
    lines = [
        header,
        "",
        "| robot | agent | solves saved % | measurements saved % | cost ratio | UB ratio (max) | viol. |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['robot']} | {r['agent']} | {r['solves_saved_pct']:.1f} | "
            f"{r['measurements_saved_pct']:.1f} | {r['cost_ratio']:.4f} | "
            f"{r['ultimate_bound_ratio']:.2f} ({r['ultimate_bound_ratio_max']:.2f}) | {r['violations']} |"
        )
    return "\n".join(lines) + "\n"


def figures(rows: list[dict[str, Any]], holds: dict[str, dict[str, list[int]]], out: Path) -> None:
    """`frontier.png` and `holds.png` (skipped without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - optional
        return
    robots = sorted({r["robot"] for r in rows})
    fig, axes = plt.subplots(1, len(robots), figsize=(6 * len(robots), 4.5), squeeze=False)
    for ax, robot in zip(axes[0], robots, strict=True):
        for r in (r for r in rows if r["robot"] == robot):
            kind = r["agent"].split(":")[0]
            marker = {"every": "s", "self": "o", "cost": "^"}.get(kind, "x")
            ax.scatter(r["ultimate_bound_ratio"], r["measurements_saved_pct"], marker=marker)
            ax.annotate(r["agent"], (r["ultimate_bound_ratio"], r["measurements_saved_pct"]), fontsize=7)
        ax.set_xlabel("ultimate bound / periodic's")
        ax.set_ylabel("measurements saved vs periodic (%)")
        ax.set_title(robot)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "frontier.png", dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(len(robots), 1, figsize=(8, 3 * len(robots)), squeeze=False)
    for ax, robot in zip(axes[:, 0], robots, strict=True):
        for agent, ks in holds.get(robot, {}).items():
            if agent.startswith("self"):
                t = np.concatenate([[0], np.cumsum(ks)[:-1]])
                ax.step(t, ks, where="post", label=agent)
        ax.set_xlabel("step")
        ax.set_ylabel("hold k")
        ax.set_title(f"{robot}: hold length at each solve (first seed)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "holds.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=["two_link"], help="robot names or URDF paths")
    parser.add_argument("--agents", nargs="+", default=list(DEFAULT_AGENTS), help="agent specs")
    parser.add_argument("--seeds", nargs="+", type=int, default=[11, 23, 37], help="episode seeds")
    parser.add_argument("--steps", type=int, default=200, help="plant steps per episode")
    parser.add_argument("--bound", type=float, default=0.01, help="uniform disturbance bound")
    parser.add_argument("--horizon", type=int, default=20, help="NMPC horizon N")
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
        parse_agent_spec(text)  # bad specs fail before any episode
    args.out.mkdir(parents=True, exist_ok=True)
    if args.overhead:
        for robot in args.robots:
            ratios = step_overhead(robot, (1, 2, 4), args.steps, args.bound, args.horizon)
            for k, value in ratios.items():
                print(
                    f"{robot} every:{k}: episode wall / (torque steps + solves) = {value:.3f} (median of 3)"
                )
        return 0
    rows, holds = [], {}
    for robot in args.robots:
        agents = list(args.agents)
        if args.train_ppo:
            runs = args.out / "runs"
            agents += train_learned(
                robot, args.train_ppo, args.train_seeds, args.steps, args.bound, args.horizon, runs
            )
        robot_rows, robot_holds = benchmark(
            robot, agents, args.seeds, args.steps, args.bound, args.horizon, args.tail
        )
        rows += robot_rows
        holds[robot] = robot_holds
    header = (
        f"uniform {args.bound:g}, seeds {args.seeds}, {args.steps} steps, N = {args.horizon}; UB = max "
        f"||x - x_goal|| over the last {args.tail} steps; baseline {BASELINE} (periodic NMPC)"
    )
    text = markdown(rows, header)
    summary = learned_summary(rows)
    if summary:
        text += (
            "\n"
            + "\n".join(
                f"{r['robot']}: {r['agent']}: measurements saved {r['measurements_saved_pct']:.1f} % "
                f"({r['measurements_saved_pct_range'][0]:.1f}..{r['measurements_saved_pct_range'][1]:.1f}), "
                f"cost ratio {r['cost_ratio']:.4f} "
                f"({r['cost_ratio_range'][0]:.4f}..{r['cost_ratio_range'][1]:.4f}), "
                f"UB ratio {r['ultimate_bound_ratio']:.2f} ({r['ultimate_bound_ratio_range'][0]:.2f}.."
                f"{r['ultimate_bound_ratio_range'][1]:.2f})"
                for r in summary
            )
            + "\n"
        )
    print(text)
    (args.out / "self_trigger.md").write_text(text)
    (args.out / "self_trigger.json").write_text(
        json.dumps({"rows": rows, "learned": summary, "holds": holds}, indent=2)
    )
    figures(rows, holds, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
