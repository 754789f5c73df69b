"""Compare triggering agents: agents x robots x disturbances x seeds, on the same trigger environments.

The scenario set `compare` (`benchmarks.bench.scenarios`: a task per robot and disturbance, unversioned)
run by the benchmark's runner (`benchmarks.bench.run`: the same environments, cells, scoring and results
document as `etmpc bench`). Per run: solves and % saved against periodic NMPC (period 1, the baseline of
every scenario), closed-loop cost and its ratio to periodic, RMSE to the goal, final distance, ultimate
bound (largest distance over the last 20 % of the steps), the benchmark's score and measurements saved,
state-constraint violations (count, largest), solve time mean and p95, solve failures, mean and smallest
steps between solves, holds in the first 20 steps, the trigger's check time per step (plan analysis and
candidate check) and the episode length. Writes `bench.json` and `bench.md` (the benchmark's results
document and scoreboard of the scenario set), `compare.csv` (one row per run), `compare.md` (means over
seeds), `pareto.png` (solves against the cost ratio, one marker per agent, one panel per scenario) and
`pareto_<robot>.png` (the same, per robot).

    python -m benchmarks.compare --out results/compare
    python -m benchmarks.compare --robots two_link ur5 --disturbances uniform:0.01 box:0.02 --seeds 0 1 2

Agent specs (`agents.specs`): `KIND[:VALUES][@OPTIONS]`, with KIND `periodic:K`, `et:SIGMA` (the discrete
rule (24a)/(24b)), `et_continuous:SIGMA` (the corrected (19), plant in continuous time),
`cost:SIGMA[,LEVEL]` (the certified cost check), `threshold:EPS`, `random:P`, `learned:PATH` (a model
trained by `benchmarks.train_trigger`; needs the `rl` extra), the self-triggered `self:RULE[,...]` and
`every:K` (on the self-triggered twin, measuring once per hold), and OPTIONS the trigger environment's hold
law and constants, `+`-joined: `open_loop` | `feedback`, `dual`, `plan` | `box` | `terminal`, `discrete` |
`continuous` (e.g. `cost:2,0.1@feedback+dual`, `et:0.5@box`). Agents with the same options share one
environment per cell; the baseline `periodic:1` runs on the default one. Each (agent, scenario) pair is
one cell, running every seed. `--learned PATH ...` adds learned
agents and draws them on the Pareto figure as one front (e.g. a solve-penalty sweep), annotated with the
models' directory names.

    python -m benchmarks.compare --learned runs/trigger/ppo_p0.001 runs/trigger/ppo_p0.01 --out results/cmp
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import re
from pathlib import Path
from typing import Any

from benchmarks.bench.agent import FACTORY
from benchmarks.bench.results import markdown as scoreboard
from benchmarks.bench.run import run_agents, score_results
from benchmarks.bench.scenarios import TIGHTENINGS, compare_taskset, scenario_settings
from benchmarks.bench.tasks import BASELINE
from benchmarks.checks import agent_spec, backend_available, output_dir, parse_disturbance
from benchmarks.compare_report import aggregate, comparison_rows, guarantee, markdown, pareto
from benchmarks.sweep import EXECUTORS, atomic_output, write_atomic
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot

__all__ = [
    "BASELINE",
    "DEFAULT_AGENTS",
    "DEFAULT_DISTURBANCES",
    "TIGHTENINGS",
    "aggregate",
    "cell_settings",
    "compare",
    "figure_labels",
    "main",
    "markdown",
    "parse_disturbance",
    "run_comparison",
]

DEFAULT_AGENTS = (
    "periodic:1",
    "periodic:2",
    "periodic:4",
    "et:0.5",
    "et:0.5@feedback",
    "cost:2,0.1@feedback+dual",
    "cost:1,0.1@open_loop+dual",
    "threshold:0.005",
    "threshold:0.02",
    "threshold:0.02@feedback",
    "random:0.3",
)
DEFAULT_DISTURBANCES = ("uniform:0.01",)


def _learned_spec(path: str) -> str:
    """`learned:` + the absolute model path (workers may run elsewhere), keeping an `@OPTIONS` suffix."""
    body, at, options = path.rpartition("@") if "@" in path else (path, "", "")
    return f"learned:{Path(body).resolve()}{at}{options}"


def figure_labels(robots: list[str]) -> dict[str, str]:
    """The per-robot figures' name part: a robot's name, or a URDF path's file stem (unique in the run).

    A path cannot go into a file name as it is: its separators would name folders that do not exist.
    """
    labels: dict[str, str] = {}
    for robot in robots:
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(robot).stem) or "robot"
        label, n = stem, 2
        while label in labels.values():  # two URDFs of the same file name
            label, n = f"{stem}_{n}", n + 1
        labels[robot] = label
    return labels


def cell_settings(robot: str, horizon: int, tightening: str = "auto") -> MPCSettings:
    """The NMPC settings of a scenario: the defaults at `horizon`, with the tightening `tightening`.

    `"feedback"` is the library's self-designing tube (`MPCSettings(tightening="feedback")`, nothing
    tuned per robot); `robot` is accepted for the callers that name it and changes nothing.

    Raises:
        ValueError: `tightening` is not one of `TIGHTENINGS`.
    """
    del robot  # every robot gets the same settings: the tube designs itself
    return scenario_settings(MPCSettings(horizon=horizon), tightening)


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
    tightening: str = "auto",
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run the scenario set of (robots, disturbances, seeds) on the benchmark's runner.

    `tightening` (one of `TIGHTENINGS`) selects the NMPC's constraint tightening in every cell;
    `settings` gives the rest. Cells are keyed by their parameters under `out/cells/`: a rerun skips the
    finished ones, and a cell that fails is recorded (and reported) without stopping the others.

    Returns:
        One row of metrics per (robot, disturbance, seed, agent) of the scenarios periodic NMPC ran, and
        the results document of those scenarios (`benchmarks.bench.results_document`).

    Raises:
        ValueError: A bad robot, disturbance, seed, tightening or agent, before any cell runs.
    """
    names = {f"{r}/{d}": d for r in robots for d in disturbances}
    taskset = compare_taskset(robots, disturbances, seeds, steps, settings, tightening)
    for robot in robots:
        load_robot(robot)  # an unknown robot fails here, not in every cell
    agents = [BASELINE, *[a for a in agents if a != BASELINE]]
    for spec in agents:  # a spec's own error (its kind, values, options) before the benchmark's wording
        if not FACTORY.match(spec):
            agent_spec(spec, settings.horizon)
    _, results = run_agents(agents, taskset, out, backend=backend, workers=workers, address=address)
    ran = [t for t in taskset.tasks if results[BASELINE][t.name]["status"] == "ok"]
    for task in taskset.tasks:
        if task not in ran:
            print(f"{task.name}: FAILED ({results[BASELINE][task.name]['reason']})")
    if not ran:
        return [], {}
    taskset = dataclasses.replace(taskset, tasks=tuple(ran))
    results = {agent: {t.name: cells[t.name] for t in ran} for agent, cells in results.items()}
    doc = score_results(taskset, results)
    rows = comparison_rows(taskset, results, doc, names)
    for row in rows:
        print(
            f"{row['robot']:10s} {row['disturbance']:14s} {guarantee(row)} "
            f"seed {row['seed']} {row['agent']:16s} "
            f"solves {row['solves']:4d} saved {row['solves_saved_pct']:6.1f} % "
            f"cost ratio {row['cost_ratio']:.4f} violations {row['violations']}"
        )
    return rows, doc


def run_comparison(
    robots: list[str],
    disturbances: list[str],
    agents: list[str],
    seeds: list[int],
    steps: int,
    settings: MPCSettings,
    out: Path,
    learned: list[str] | None = None,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
    tightening: str = "auto",
) -> dict[str, Any]:
    """Run the comparison (`compare`) and write its outputs into `out`: what `main` does once parsed.

    Args:
        robots: Robot names or URDF paths.
        disturbances: Disturbance specs, e.g. `"uniform:0.01"`.
        agents: Agent specs (`agents.specs`); periodic NMPC runs first in any case.
        seeds: Episode seeds.
        steps: Episode length.
        settings: The NMPC settings.
        out: The output folder (its `cells/` keeps the finished cells).
        learned: Learned models, `PATH[@OPTIONS]`, added to `agents` as `learned:` specs (one front).
        backend: Where the cells run (`benchmarks.sweep.EXECUTORS`).
        workers: Parallel cells (`None`: the CPU count).
        address: The Ray cluster to join (with `backend="ray"`).
        tightening: The NMPC's constraint tightening, one of `TIGHTENINGS` (`cell_settings`).

    Returns:
        `{"rows": one row per run, "table": the means over seeds, "results": the results document}`.

    Raises:
        ValueError: Every cell failed.
    """
    rows, doc = compare(
        robots,
        disturbances,
        [*agents, *(_learned_spec(path) for path in learned or ())],
        seeds,
        steps,
        settings,
        out,
        backend=backend,
        workers=workers,
        address=address,
        tightening=tightening,
    )
    if not rows:
        raise ValueError(f"every cell failed; see the records under {out / 'cells'}")
    table = aggregate(rows)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_output(out / "compare.csv") as partial, open(partial, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
        writer.writeheader()
        writer.writerows(rows)
    text = markdown(table)
    write_atomic(out / "compare.md", text)
    write_atomic(out / "compare.json", json.dumps({"table": table}, indent=2))
    write_atomic(out / "bench.json", json.dumps(doc, indent=1))
    write_atomic(out / "bench.md", scoreboard(doc))
    pareto(table, out / "pareto.png")
    for robot, label in figure_labels(robots).items():  # one figure per robot as well
        pareto([r for r in table if r["robot"] == robot], out / f"pareto_{label}.png")
    print(text)
    print(f"wrote {out / 'compare.csv'}, compare.md, compare.json, bench.json, bench.md, pareto.png")
    return {"rows": rows, "table": table, "results": doc}


def main(argv: list[str] | None = None) -> dict:
    """Run the comparison and write its outputs."""
    parser = argparse.ArgumentParser(
        prog="etmpc compare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--robots",
        nargs="+",
        default=["two_link"],
        metavar="ROBOT",
        help="built-in robots (two_link, ur5, panda) or URDF paths (default: two_link)",
    )
    parser.add_argument(
        "--disturbances",
        nargs="+",
        default=list(DEFAULT_DISTURBANCES),
        metavar="NAME:BOUND",
        help="disturbances of etmpc_gym.disturbances with their bound on ||w|| (default: uniform:0.01)",
    )
    parser.add_argument(
        "--agents",
        nargs="+",
        default=list(DEFAULT_AGENTS),
        metavar="SPEC",
        help="agent specs KIND[:VALUES][@OPTIONS] (default: periodic, the paper's rule, the cost check, "
        "thresholds, random); periodic:1 always runs as the baseline",
    )
    parser.add_argument(
        "--learned",
        nargs="+",
        default=[],
        metavar="PATH[@OPTIONS]",
        help="learned models, drawn as one front (OPTIONS: the hold law they were trained with)",
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="default: --seed, +1, +2")
    parser.add_argument("--seed", type=int, default=0, help="first seed when --seeds is not given")
    parser.add_argument("--backend", choices=EXECUTORS, default="process", help="where the cells run")
    parser.add_argument("--workers", type=int, default=None, help="parallel cells (default: CPU count)")
    parser.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray)")
    parser.add_argument(
        "--steps", type=int, default=None, help="steps per episode (default 200; 60 with --quick)"
    )
    parser.add_argument("--horizon", type=int, default=20, help="NMPC horizon N (default 20)")
    parser.add_argument(
        "--tightening",
        choices=TIGHTENINGS,
        default="auto",
        help="the NMPC's constraint tightening: auto (default: the ancillary-feedback tube where it designs "
        "and covers the bound, a valid guarantee printed per row; else lipschitz), feedback (the tube, "
        "raising where it does not design) or lipschitz (the paper's; its robust bound is about 0)",
    )
    parser.add_argument("--quick", action="store_true", help="one seed, 60 steps (unless --seeds, --steps)")
    parser.add_argument("--out", type=Path, default=Path("results/compare"), help="output folder")
    parser.add_argument(
        "--video",
        action="store_true",
        help="also write one episode per agent (first robot, disturbance and seed) as GIFs into OUT/video",
    )
    args = parser.parse_args(argv)
    # Explicit --seeds and --steps win over --quick.
    if args.seeds is None:
        args.seeds = [args.seed] if args.quick else [args.seed + i for i in range(3)]
    if args.steps is None:
        args.steps = 60 if args.quick else 200
    if args.steps < 1 or args.horizon < 1:
        parser.error("--steps and --horizon must be >= 1")
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    output_dir(args.out)  # a file, or a folder that cannot be written, fails now and not after the sweep
    backend_available(args.backend)
    result = run_comparison(
        args.robots,
        args.disturbances,
        args.agents,
        args.seeds,
        args.steps,
        MPCSettings(horizon=args.horizon),
        args.out,
        learned=args.learned,
        backend=args.backend,
        workers=args.workers,
        address=args.address,
        tightening=args.tightening,
    )
    if args.video:
        _videos(args)
    return result


def _videos(args: argparse.Namespace) -> None:
    """One episode per agent the video can show, on the first scenario and seed, into `args.out/video`."""
    from benchmarks.paper_config import PaperExample
    from benchmarks.video import episode_videos, playable

    name, bound = parse_disturbance(args.disturbances[0])
    if bound is None:  # a disturbance without a bound (none): the video's run is undisturbed
        name, bound = "uniform", 0.0
    config = dataclasses.replace(
        PaperExample(tightening="feedback" if args.tightening == "feedback" else "lipschitz"),
        robot=args.robots[0],
        steps=args.steps,
        seed=args.seeds[0],
        horizon=args.horizon,
        disturbance=name,
        disturbance_bound=bound,
    )
    episode_videos(playable([BASELINE, *args.agents]), args.out / "video", config=config)


if __name__ == "__main__":
    main()
