"""Compare triggering agents: agents x robots x disturbances x seeds, on the same trigger environments.

Per run: solves and % saved against periodic NMPC (period 1, the baseline of every scenario), closed-loop
cost and its ratio to periodic, RMSE to the goal, final distance, ultimate bound (largest distance over
the last 20 % of the steps), state-constraint violations (count, largest), solve time mean and p95, solve
failures, mean and smallest steps between solves. Writes `compare.csv` (one row per run),
`compare.md` (means over seeds) and `pareto.png` (solves against cost, one marker per agent).

The rule study (`--rule-study`, on by default) explains the event-triggered agent with data: the terms
of (24a) in a perturbed run on the 2-link arm (which one dominates), and how `sigma`, the constants'
safety factor and the region where they are estimated move its number of solves.

    python -m benchmarks.compare --out results/compare
    python -m benchmarks.compare --robots two_link ur5 --disturbances uniform:0.01 box:0.02 --seeds 0 1 2

Agent specs: `periodic:K`, `et:SIGMA` (discrete rule), `threshold:EPS`, `random:P`, `learned:PATH` (a
model trained by `benchmarks.train_trigger`; needs the `rl` extra). `--learned PATH ...` adds learned
agents and draws them on the Pareto figure as one front (e.g. a solve-penalty sweep), annotated with the
models' directory names.

    python -m benchmarks.compare --learned runs/trigger/ppo_p0.001 runs/trigger/ppo_p0.01 --out results/cmp
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import warnings
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import etmpc_gym  # noqa: F401  (registers the environments)
from agents import EventTriggeredMPC, PeriodicMPC, RandomTrigger, ThresholdTrigger
from benchmarks.checks import agent_spec, backend_available, output_dir
from benchmarks.common import run_episode, summarize
from benchmarks.sweep import BACKENDS, run_sweep
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot

DEFAULT_AGENTS = (
    "periodic:1",
    "periodic:2",
    "periodic:4",
    "et:0.5",
    "threshold:0.005",
    "threshold:0.02",
    "random:0.3",
)
DEFAULT_DISTURBANCES = ("uniform:0.01",)
BASELINE = "periodic:1"
AGENT_KINDS = ("periodic", "et", "et_continuous", "threshold", "random", "learned")


def make_agent(spec: str, env: gym.Env, seed: int) -> Any:
    """Build an agent from its spec (`kind:parameter`)."""
    kind, _, value = spec.partition(":")
    factories: dict[str, Callable[[], Any]] = {
        "periodic": lambda: PeriodicMPC(env, int(value or 1)),
        "et": lambda: EventTriggeredMPC(env, "discrete", float(value or 0.5)),
        "et_continuous": lambda: EventTriggeredMPC(env, "continuous", float(value or 0.5)),
        "threshold": lambda: ThresholdTrigger(env, float(value or 0.01)),
        "random": lambda: RandomTrigger(env, float(value or 0.5), seed=seed),
        "learned": lambda: _learned(env, value),
    }
    if kind not in factories:
        raise ValueError(
            f"unknown agent {spec!r}; use one of {', '.join(k + ':<value>' for k in AGENT_KINDS)}"
        )
    return factories[kind]()


def _learned(env: gym.Env, path: str) -> Any:
    """A `LearnedTrigger` (imported here: torch only loads when a learned agent is asked for)."""
    if not path:
        raise ValueError("learned agents need a path: learned:PATH")
    from agents.learned import LearnedTrigger

    return LearnedTrigger(env, path)


def _front_label(spec: str) -> str:
    """Short label of a learned agent on the figure: its directory name (`best`/`final`: the run's)."""
    path = Path(spec.partition(":")[2])
    if path.suffix == ".zip":
        path = path.parent
    if path.name in ("best", "final") and path.parent.name:
        path = path.parent
    return path.name or str(path)


def parse_disturbance(spec: str) -> tuple[str, float | None]:
    """`"uniform:0.01"` -> `("uniform", 0.01)`; `"none"` -> `("none", None)`.

    Raises:
        ValueError: An unknown disturbance name (the message lists them) or a bound that is not a number.
    """
    from etmpc_gym.disturbances import DISTURBANCES

    name, _, bound = spec.partition(":")
    if name not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {name!r} in {spec!r}; use one of {', '.join(DISTURBANCES)}")
    try:
        value = float(bound) if bound else None
    except ValueError:
        raise ValueError(f"disturbance bound in {spec!r} must be a number, e.g. uniform:0.01") from None
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise ValueError(f"disturbance bound in {spec!r} must be finite and >= 0")
    return name, value


def make_env(robot: str, disturbance: str, steps: int, settings: MPCSettings) -> gym.Env:
    """The trigger environment of one scenario (no solve price: the cost is measured separately)."""
    name, bound = parse_disturbance(disturbance)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # robust bound and tightening cap warnings
        return gym.make(
            "etmpc_gym/ManipulatorTrigger-v0",
            robot=robot,
            disturbance=name,
            disturbance_bound=bound,
            mpc_settings=settings,
            solve_penalty=0.0,
            max_episode_steps=steps,
        )


def run_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """One sweep cell: every agent on one (robot, disturbance, seed), periodic NMPC first.

    Runs in a worker process: the environment and its NMPC are built here, never pickled.
    """
    settings = MPCSettings(horizon=cell["horizon"])
    env = make_env(cell["robot"], cell["disturbance"], cell["steps"], settings)
    seed = cell["seed"]
    logs = {spec: run_episode(env, make_agent(spec, env, seed), seed) for spec in cell["agents"]}
    rows = []
    for spec, log in logs.items():
        row = {"robot": cell["robot"], "disturbance": cell["disturbance"], "seed": seed, "agent": spec}
        row.update(summarize(log, logs[BASELINE]))
        rows.append(row)
    return {"rows": rows}


def compare(
    robots: list[str],
    disturbances: list[str],
    agents: list[str],
    seeds: list[int],
    steps: int,
    settings: MPCSettings,
    out: Path,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Run every (robot, disturbance, seed) cell with `benchmarks.sweep.run_sweep`.

    Cells are keyed by their parameters under `out/cells/`: a rerun skips the finished ones, and a cell
    that fails is recorded (and reported) without stopping the others.

    Returns:
        One row of metrics per (robot, disturbance, seed, agent) of the cells that finished.
    """
    agents = [BASELINE, *[a for a in agents if a != BASELINE]]
    for spec in agents:  # bad specs fail here, with the valid choices, before any worker starts
        kind = spec.partition(":")[0]
        if kind not in AGENT_KINDS:
            raise ValueError(
                f"unknown agent {spec!r}; use one of {', '.join(k + ':<value>' for k in AGENT_KINDS)}"
            )
        agent_spec(spec, settings.horizon)  # its value too (et:1.5, periodic:0, a missing model)
    for disturbance in disturbances:
        parse_disturbance(disturbance)
    for robot in robots:
        load_robot(robot)  # an unknown robot fails here with the known names, not in every cell
    cells = [
        {
            "robot": robot,
            "disturbance": disturbance,
            "seed": seed,
            "agents": agents,
            "steps": steps,
            "horizon": settings.horizon,
        }
        for robot in robots
        for disturbance in disturbances
        for seed in seeds
    ]
    records = run_sweep(
        cells, run_cell, out, backend=backend, workers=workers, address=address, description="compare"
    )
    rows = []
    for record in records:
        cell = record["cell"]
        if record["status"] != "ok":
            last = record["error"].strip().splitlines()[-1]
            print(f"{cell['robot']:10s} {cell['disturbance']:14s} seed {cell['seed']}: FAILED ({last})")
            continue
        for row in record["result"]["rows"]:
            rows.append(row)
            print(
                f"{row['robot']:10s} {row['disturbance']:14s} seed {row['seed']} {row['agent']:16s} "
                f"solves {row['solves']:4d} saved {row['solves_saved_pct']:6.1f} % "
                f"cost ratio {row['cost_ratio']:.4f} violations {row['violations']}"
            )
    return rows


def rule_study(steps: int, settings: MPCSettings, disturbance: str = "uniform:0.01", seed: int = 0) -> dict:
    """Why the discrete rule triggers: its terms, and how sigma, safety factor and region move it."""
    env = make_env("two_link", disturbance, steps, settings)
    log = run_episode(env, EventTriggeredMPC(env, "discrete", 0.5), seed)
    constants = env.unwrapped.mpc.constants
    horizon = settings.horizon
    terms = {
        "L_Z0": constants.L_Z(0, horizon),
        "L_Z(N-1)": constants.L_Z(horizon - 1, horizon),
        "L_fd^(N-1)": float(constants.L_fd) ** (horizon - 1),
        "median e_j": float(np.median(log.prediction_error)),
        "median L_Zj e_j": float(np.median(log.lhs_24a)),
        "median alpha sum ||x||^2": float(np.median(log.sum_24a)),
        "median ratio_24a (sigma needed)": float(np.median(np.asarray(log.ratio_24a))),
    }
    sweep = []
    for region in ("box", "terminal"):
        for safety in (1.0, 1.1, 2.0):
            variant = MPCSettings(
                horizon=horizon,
                dt=settings.dt,
                constants_region=region,
                safety_factor=safety,
                max_tightening=settings.max_tightening,
            )
            env_v = make_env("two_link", disturbance, steps, variant)
            for sigma in (0.1, 0.5, 0.99):
                run = run_episode(env_v, EventTriggeredMPC(env_v, "discrete", sigma), seed)
                sweep.append(
                    {
                        "region": region,
                        "safety_factor": safety,
                        "sigma": sigma,
                        "solves": int(np.sum(run.solved)),
                        "L_fd": env_v.unwrapped.mpc.constants.L_fd,
                        "median_ratio_24a": float(np.median(run.ratio_24a)),
                    }
                )
    return {"terms": terms, "sweep": sweep, "steps": len(log.solved)}


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Means over seeds per (robot, disturbance, agent)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in rows:
        groups[(row["robot"], row["disturbance"], row["agent"])].append(row)
    out = []
    for (robot, disturbance, agent), members in groups.items():
        mean = {"robot": robot, "disturbance": disturbance, "agent": agent, "seeds": len(members)}
        for key in members[0]:
            if key not in mean and isinstance(members[0][key], int | float) and key != "seed":
                mean[key] = float(np.mean([m[key] for m in members]))
        out.append(mean)
    return out


def markdown(table: list[dict[str, Any]], study: dict | None) -> str:
    """The comparison table (and the rule study) in Markdown."""
    lines = [
        "| robot | disturbance | agent | episode length | solves | saved vs periodic | cost ratio | RMSE | "
        "ultimate bound | violations | max violation | solve ms (mean / p95) | failures | "
        "steps between solves (mean / min) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        cells = [
            r["robot"],
            r["disturbance"],
            r["agent"],
            f"{r['steps']:.0f}",
            f"{r['solves']:.1f}",
            # per step when the episode's length differs from periodic's (`summarize`), marked *
            f"{r['solves_saved_pct']:.1f} %{' *' if r.get('unequal_length') else ''}",
            f"{r['cost_ratio']:.4f}{' *' if r.get('unequal_length') else ''}",
            f"{r['rmse']:.3f}",
            f"{r['ultimate_bound']:.2e}",
            f"{r['violations']:.1f}",
            f"{r['max_violation']:.2e}",
            f"{1e3 * r['solve_time_mean']:.2f} / {1e3 * r['solve_time_p95']:.2f}",
            f"{r['solve_failures']:.1f}",
            f"{r['mean_steps_between_solves']:.2f} / {r['min_steps_between_solves']:.0f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if any(r.get("unequal_length") for r in table):
        lines += ["", "\\* an episode of another length than periodic NMPC's: compared per step."]
    if study:
        lines += ["", "Rule study (two_link, perturbed, sigma = 0.5):", ""]
        lines += [f"- {k}: {v:.3g}" for k, v in study["terms"].items()]
        lines += [
            "",
            "| constants region | safety factor | sigma | L_fd | solves | median ratio_24a |",
            "|---|---|---|---|---|---|",
        ]
        for s in study["sweep"]:
            lines.append(
                f"| {s['region']} | {s['safety_factor']} | {s['sigma']} | {s['L_fd']:.3g} | {s['solves']} / "
                f"{study['steps']} | {s['median_ratio_24a']:.3g} |"
            )
    return "\n".join(lines) + "\n"


def pareto(table: list[dict[str, Any]], path: Path) -> None:
    """Solves against closed-loop cost, one marker per agent, one panel per scenario.

    Learned agents (`learned:PATH`) are drawn as one front, a line through their points sorted by solves,
    each annotated with its model's directory name.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({(r["robot"], r["disturbance"]) for r in table})
    columns = min(2, len(scenarios))
    rows_ = math.ceil(len(scenarios) / columns)
    fig, axes = plt.subplots(rows_, columns, figsize=(5.6 * columns, 4.2 * rows_), squeeze=False)
    for ax in axes.flat[len(scenarios) :]:
        ax.set_visible(False)
    markers = "osD^v<>ph*"
    agents = sorted({r["agent"] for r in table if not r["agent"].startswith("learned:")})
    for ax, (robot, disturbance) in zip(axes.flat, scenarios, strict=False):
        front = sorted(
            (r["solves"], r["cost"], _front_label(r["agent"]))
            for r in table
            if (r["robot"], r["disturbance"]) == (robot, disturbance) and r["agent"].startswith("learned:")
        )
        if front:
            ax.plot([f[0] for f in front], [f[1] for f in front], "k-x", label="learned", markersize=8)
            for solves, cost, label in front:
                ax.annotate(label, (solves, cost), fontsize=6, xytext=(3, 3), textcoords="offset points")
        for i, agent in enumerate(agents):
            rows = [
                r for r in table if (r["robot"], r["disturbance"], r["agent"]) == (robot, disturbance, agent)
            ]
            for r in rows:
                ax.plot(r["solves"], r["cost"], markers[i % len(markers)], label=agent, markersize=8)
        ax.set_xlabel("solves per episode")
        ax.set_ylabel("closed-loop cost")
        ax.set_title(f"{robot}, {disturbance}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Run the comparison and write its outputs."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=["two_link"])
    parser.add_argument("--disturbances", nargs="+", default=list(DEFAULT_DISTURBANCES))
    parser.add_argument("--agents", nargs="+", default=list(DEFAULT_AGENTS))
    parser.add_argument(
        "--learned", nargs="+", default=[], metavar="PATH", help="learned models, drawn as one front"
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="default: --seed, +1, +2")
    parser.add_argument("--seed", type=int, default=0, help="first seed when --seeds is not given")
    parser.add_argument("--backend", choices=BACKENDS, default="process", help="where the cells run")
    parser.add_argument("--workers", type=int, default=None, help="parallel cells (default: CPU count)")
    parser.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--no-rule-study", action="store_true", help="skip the study of the discrete rule")
    parser.add_argument("--quick", action="store_true", help="one seed, 60 steps, no rule study")
    parser.add_argument("--out", type=Path, default=Path("results/compare"))
    args = parser.parse_args(argv)
    if args.seeds is None:
        args.seeds = [args.seed + i for i in range(3)]
    if args.quick:
        args.seeds, args.steps, args.no_rule_study = args.seeds[:1], 60, True
    if args.steps < 1 or args.horizon < 1:
        parser.error("--steps and --horizon must be >= 1")
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    output_dir(args.out)  # a file, or a folder that cannot be written, fails now and not after the sweep
    backend_available(args.backend)
    settings = MPCSettings(horizon=args.horizon)
    learned = [f"learned:{Path(path).resolve()}" for path in args.learned]  # workers may run elsewhere
    args.agents = [*args.agents, *learned]
    rows = compare(
        args.robots,
        args.disturbances,
        args.agents,
        args.seeds,
        args.steps,
        settings,
        args.out,
        backend=args.backend,
        workers=args.workers,
        address=args.address,
    )
    if not rows:
        raise ValueError(f"every cell failed; see the records under {args.out / 'cells'}")
    table = aggregate(rows)
    study = None if args.no_rule_study else rule_study(args.steps, settings)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "compare.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    text = markdown(table, study)
    (args.out / "compare.md").write_text(text)
    (args.out / "compare.json").write_text(json.dumps({"table": table, "rule_study": study}, indent=2))
    pareto(table, args.out / "pareto.png")
    print(text)
    print(f"wrote {args.out / 'compare.csv'}, compare.md, compare.json, pareto.png")
    return {"rows": rows, "table": table, "rule_study": study}


if __name__ == "__main__":
    main()
