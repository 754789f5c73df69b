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
    "self:tube,0.5,0.12",
    "self:tube,0.5,0.3",
    "self:paper,0.5",
    "ball:3,0.9",
    "ball:3.2,0.9",
    "ball:3.5,0.9",
)
#: Ten episode seeds (the first three are those of the earlier three-seed tables).
DEFAULT_SEEDS = (11, 23, 37, 41, 53, 67, 79, 83, 97, 101)
#: The tasks: the robot's own start and goal (`fixed`), or a start and a goal drawn per seed (`reach`).
TASKS = ("fixed", "reach")
#: The ball self-trigger's short spec prefix: `ball:RADIUS[,SPREAD]` is `self:ball,RADIUS[,SPREAD]`.
BALL = "ball"
#: Learned self-triggers: `--train-ppo STEPS` trains one per `--train-seeds` through `agents.learned.train`.
LEARNED_PENALTY = 1e-4
BASELINE = "every:1"
#: The robust design every run uses: the feedback tube, robust at the uniform bound 0.01.
TIGHTENING = "feedback"
#: The issue's target: at a UB ratio <= 1.6, >= 60 % of the measurements saved at a cost ratio <= 1.01.
TARGET = {"ultimate_bound_ratio": 1.6, "measurements_saved_pct": 60.0, "cost_ratio": 1.01}


@dataclasses.dataclass(frozen=True)
class Scenario:
    """What every agent of a benchmark runs on.

    Attributes:
        robot: Robot name or URDF path.
        task: One of `TASKS`.
        steps: Plant steps per episode.
        bound: The uniform disturbance's bound.
        horizon: The NMPC's horizon `N`.
        tightening: The robust design (`MPCSettings.tightening`).
        disturbance: The disturbance's name (the torque environment's `disturbance`).
    """

    robot: str
    task: str = "fixed"
    steps: int = 200
    bound: float = 0.01
    horizon: int = 20
    tightening: str = TIGHTENING
    disturbance: str = "uniform"

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")

    def env_kwargs(self) -> dict[str, Any]:
        """The environment arguments every agent shares."""
        kwargs = {
            "robot": self.robot,
            "disturbance": self.disturbance,
            "disturbance_bound": self.bound,
            "mpc_settings": MPCSettings(horizon=self.horizon, tightening=self.tightening),
        }
        if self.task == "reach":
            kwargs["task"] = "reach"
        return kwargs

    def env_id(self, self_triggered: bool) -> str:
        """The registered id of the task's self-triggered or recompute-or-hold environment."""
        reach = "Reach" if self.task == "reach" else ""
        return f"etmpc_gym/Manipulator{reach}{'SelfTrigger' if self_triggered else 'Trigger'}-v0"


def canonical(text: str) -> str:
    """The project's spec of an agent: `ball:RADIUS[,SPREAD]` is short for `self:ball,RADIUS[,SPREAD]`."""
    kind, sep, raw = text.partition(":")
    return f"self:ball,{raw}" if kind == BALL and sep else text


def check_agent(text: str) -> None:
    """Fail early on a bad spec (the project's specs, or `ball:`)."""
    parse_agent_spec(canonical(text))


def _env(scenario: Scenario, options: dict[str, Any], self_triggered: bool) -> gym.Env:
    common = {**scenario.env_kwargs(), "solve_penalty": 0.0, "report_timing": False, **options}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        if self_triggered:
            return gym.make(scenario.env_id(True), episode_steps=scenario.steps, **common).unwrapped
        return gym.make(scenario.env_id(False), max_episode_steps=scenario.steps, **common)


def build(scenario: Scenario, text: str) -> tuple[Any, Any, bool]:
    """The environment, the agent and whether it is self-triggered, for one agent spec."""
    spec = parse_agent_spec(canonical(text))
    learned_self = spec.kind == "learned" and "SelfTrigger" in _learned_env_id(spec.path)
    options = spec.env_kwargs
    self_triggered = bool(options.pop("self_triggered", False)) or learned_self
    env = _env(scenario, options, self_triggered)
    return env, make_agent(spec, env), self_triggered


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


def family(text: str, self_triggered: bool) -> str:
    """`fixed` (`every:K`), `self` (a certified self-trigger), `learned` or `event` (measures every step)."""
    kind = text.partition(":")[0]
    if kind == "every":
        return "fixed"
    if kind == "learned":
        return "learned"
    return "self" if self_triggered else "event"


def dominates(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """`a` saves at least `b`'s measurements at no larger UB ratio or cost ratio, one of them strictly."""
    keys = (("measurements_saved_pct", 1), ("ultimate_bound_ratio", -1), ("cost_ratio", -1))
    at_least = all(sign * (a[k] - b[k]) >= 0 for k, sign in keys)
    return at_least and any(sign * (a[k] - b[k]) > 0 for k, sign in keys)


def frontier_summary(rows: list[dict[str, Any]]) -> list[str]:
    """Per scenario: which self-triggers dominate each fixed schedule, and the target's best candidate."""
    lines = []
    for robot, task in sorted({(r["robot"], r["task"]) for r in rows}):
        group = [r for r in rows if r["robot"] == robot and r["task"] == task]
        selfs = [r for r in group if r["family"] == "self"]
        for fixed in (r for r in group if r["family"] == "fixed" and r["agent"] != BASELINE):
            winners = [s["agent"] for s in selfs if dominates(s, fixed)]
            lines.append(f"{robot} {task}: {fixed['agent']} dominated by {', '.join(winners) or 'none'}")
        eligible = [
            r
            for r in selfs
            if r["ultimate_bound_ratio"] <= TARGET["ultimate_bound_ratio"]
            and r["cost_ratio"] <= TARGET["cost_ratio"]
            and r["violations"] == 0
        ]
        if eligible:
            best = max(eligible, key=lambda r: r["measurements_saved_pct"])
            met = best["measurements_saved_pct"] >= TARGET["measurements_saved_pct"] and (
                best["solves_saved_pct"] >= TARGET["measurements_saved_pct"]
            )
            lines.append(
                f"{robot} {task}: target (UB <= 1.6x, cost <= 1.01x, 0 violations, >= 60 % saved): best "
                f"{best['agent']} saves {best['measurements_saved_pct']:.1f} % at UB "
                f"{best['ultimate_bound_ratio']:.2f}x, cost {best['cost_ratio']:.4f}x: "
                f"{'met' if met else 'not met'}"
            )
        else:
            lines.append(f"{robot} {task}: target: no self-trigger within UB <= 1.6x and cost <= 1.01x")
    return lines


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


def _learned_env_id(path: str | None) -> str:
    """The environment id a learned model was trained on (its metadata)."""
    from agents.learned.storage import resolve_model

    _, meta, _ = resolve_model(path)
    return json.loads(meta.read_text())["env_id"]


def learned_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The learned self-triggers' spread over their training seeds: one row per scenario (mean, min, max)."""
    out = []
    for robot, task in sorted({(r["robot"], r["task"]) for r in rows}):
        learned = [r for r in rows if (r["robot"], r["task"]) == (robot, task) and r["family"] == "learned"]
        if not learned:
            continue
        row: dict[str, Any] = {
            "robot": robot,
            "task": task,
            "agent": f"learned PPO ({len(learned)} training seeds)",
            "family": "learned",
            "seeds": learned[0]["seeds"],
        }
        for key in (
            "solves_saved_pct",
            "measurements_saved_pct",
            "cost_ratio",
            "ultimate_bound_ratio",
        ):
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
        "| robot | task | agent | solves saved % | measurements saved % | cost ratio | UB ratio (max) | "
        "viol. | seeds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['robot']} | {r['task']} | {r['agent']} | {r['solves_saved_pct']:.1f} | "
            f"{r['measurements_saved_pct']:.1f} | {r['cost_ratio']:.4f} | "
            f"{r['ultimate_bound_ratio']:.2f} ({r['ultimate_bound_ratio_max']:.2f}) | {r['violations']} | "
            f"{r['seeds']} |"
        )
    return "\n".join(lines) + "\n"


#: Marker and colour of each family in the frontier plot.
_STYLE = {
    "fixed": ("s", "tab:gray"),
    "event": ("^", "tab:orange"),
    "self": ("o", "tab:blue"),
    "learned": ("x", "tab:red"),
}


def figures(rows: list[dict[str, Any]], holds: dict[str, dict[str, list[int]]], out: Path) -> None:
    """`frontier.png` and `holds.png` (skipped without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - optional
        return
    scenarios = sorted({(r["robot"], r["task"]) for r in rows})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4.8), squeeze=False)
    for ax, (robot, task) in zip(axes[0], scenarios, strict=True):
        group = [r for r in rows if (r["robot"], r["task"]) == (robot, task)]
        fixed = sorted((r for r in group if r["family"] == "fixed"), key=lambda r: r["ultimate_bound_ratio"])
        ax.plot(
            [r["ultimate_bound_ratio"] for r in fixed],
            [r["measurements_saved_pct"] for r in fixed],
            color="tab:gray",
            lw=1,
            zorder=1,
        )
        for name, (marker, colour) in _STYLE.items():
            members = [r for r in group if r["family"] == name]
            if not members:
                continue
            ax.scatter(
                [r["ultimate_bound_ratio"] for r in members],
                [r["measurements_saved_pct"] for r in members],
                marker=marker,
                color=colour,
                label={"fixed": "fixed schedule", "event": "event-triggered", "self": "self-triggered"}.get(
                    name, "learned self-trigger"
                ),
                zorder=2,
            )
            for r in members:
                ax.annotate(
                    f"{r['agent'][:28]} ({r['cost_ratio']:.4f}x)",
                    (r["ultimate_bound_ratio"], r["measurements_saved_pct"]),
                    fontsize=6,
                )
        ax.axvline(TARGET["ultimate_bound_ratio"], color="k", ls=":", lw=0.8)
        ax.axhline(TARGET["measurements_saved_pct"], color="k", ls=":", lw=0.8)
        ax.set_xlabel("ultimate bound / periodic's")
        ax.set_ylabel("measurements saved vs periodic (%)")
        ax.set_title(f"{robot}, {task} (cost ratio in brackets)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "frontier.png", dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(8, 3 * len(scenarios)), squeeze=False)
    for ax, (robot, task) in zip(axes[:, 0], scenarios, strict=True):
        for agent, ks in holds.get(f"{robot}/{task}", {}).items():
            if not agent.startswith("every"):
                t = np.concatenate([[0], np.cumsum(ks)[:-1]])
                ax.step(t, ks, where="post", label=agent[:40])
        ax.set_xlabel("step")
        ax.set_ylabel("hold k")
        ax.set_title(f"{robot}, {task}: hold length at each solve (first seed)")
        if ax.get_lines():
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
    text = markdown(rows, header)
    summary = learned_summary(rows)
    if summary:
        text += (
            "\n"
            + "\n".join(
                f"{r['robot']} {r['task']}: {r['agent']}: "
                f"measurements saved {r['measurements_saved_pct']:.1f} % "
                f"({r['measurements_saved_pct_range'][0]:.1f}..{r['measurements_saved_pct_range'][1]:.1f}), "
                f"cost ratio {r['cost_ratio']:.4f} "
                f"({r['cost_ratio_range'][0]:.4f}..{r['cost_ratio_range'][1]:.4f}), "
                f"UB ratio {r['ultimate_bound_ratio']:.2f} ({r['ultimate_bound_ratio_range'][0]:.2f}.."
                f"{r['ultimate_bound_ratio_range'][1]:.2f})"
                for r in summary
            )
            + "\n"
        )
    text += "\n" + "\n".join(frontier_summary(rows)) + "\n"
    print(text)
    (args.out / "self_trigger.md").write_text(text)
    (args.out / "self_trigger.json").write_text(
        json.dumps({"rows": rows, "learned": summary, "holds": holds}, indent=2)
    )
    figures(rows + summary, holds, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
