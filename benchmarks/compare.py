"""Compare triggering agents: agents x robots x disturbances x seeds, on the same trigger environments.

Per run: solves and % saved against periodic NMPC (period 1, the baseline of every scenario), closed-loop
cost and its ratio to periodic, RMSE to the goal, final distance, ultimate bound (largest distance over
the last 20 % of the steps), state-constraint violations (count, largest), solve time mean and p95, solve
failures, mean and smallest steps between solves, holds in the first 20 steps, the trigger's check time per
step (plan analysis and candidate check) and the episode length. Writes `compare.csv` (one row per run),
`compare.md` (means over seeds), `pareto.png` (solves against the cost ratio, one marker per agent, one
panel per scenario) and `pareto_<robot>.png` (the same, per robot).

    python -m benchmarks.compare --out results/compare
    python -m benchmarks.compare --robots two_link ur5 --disturbances uniform:0.01 box:0.02 --seeds 0 1 2

Agent specs (`agents.specs`): `KIND[:VALUES][@OPTIONS]`, with KIND `periodic:K`, `et:SIGMA` (the discrete
rule (24a)/(24b)), `et_continuous:SIGMA` (the corrected (19), plant in continuous time),
`cost:SIGMA[,LEVEL]` (the certified cost check), `threshold:EPS`, `random:P`, `learned:PATH` (a model
trained by `benchmarks.train_trigger`; needs the `rl` extra), and OPTIONS the trigger environment's hold
law and constants, `+`-joined: `open_loop` | `feedback`, `dual`, `plan` | `box` | `terminal`, `discrete` |
`continuous` (e.g. `cost:2,0.1@feedback+dual`, `et:0.5@box`). Agents with the same options share one
environment per cell; the baseline `periodic:1` runs on the default one. `--learned PATH ...` adds learned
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
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym

import etmpc_gym  # noqa: F401  (registers the environments)
from agents.evaluation import EpisodeLog, run_episode, summarize
from agents.specs import parse_agent_spec
from benchmarks.bench.learned import model_fingerprint
from benchmarks.checks import agent_spec, backend_available, learned_model, output_dir, parse_disturbance
from benchmarks.compare_report import aggregate, guarantee, markdown, pareto
from benchmarks.sweep import EXECUTORS, atomic_output, run_sweep, write_atomic
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot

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
BASELINE = "periodic:1"
#: The constraint tightenings of `--tightening` (`MPCSettings.tightening`): `lipschitz` (the default, whose
#: robust-feasibility bound is about 0 on the arms) and `feedback` (the ancillary-feedback tube, a valid
#: guarantee up to its bound, e.g. 0.038 on the 2-link arm, 0.011 on UR5 at N = 20).
TIGHTENINGS = ("lipschitz", "feedback")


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


def make_env(
    robot: str, disturbance: str, steps: int, settings: MPCSettings, **trigger_kwargs: Any
) -> gym.Env:
    """The trigger environment of one scenario (no solve price: the cost is measured separately).

    `trigger_kwargs` are an agent spec's environment options (`AgentSpec.env_kwargs`: hold law, dual mode,
    rule constants, cost check, time model).
    """
    name, bound = parse_disturbance(disturbance)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # robust bound and tightening cap warnings
        return gym.make(
            "etmpc_gym/ManipulatorTrigger-v0",
            robot=robot,
            disturbance=name,
            disturbance_bound=bound,
            mpc_settings=settings,
            solve_penalty=0.0,
            max_episode_steps=steps,
            **trigger_kwargs,
        )


def run_agents(
    robot: str,
    disturbance: str,
    steps: int,
    settings: MPCSettings,
    specs: list[str],
    seed: int,
    envs: dict[tuple, gym.Env] | None = None,
    **env_kwargs: Any,
) -> dict[str, EpisodeLog]:
    """One episode per agent spec from the same seed; agents with the same environment options share one.

    Args:
        robot: Robot name or URDF path.
        disturbance: Disturbance spec, e.g. `"uniform:0.01"`.
        steps: Episode length.
        settings: The NMPC settings.
        specs: Agent specs (`agents.specs`).
        seed: The episode seed (the same for every agent).
        envs: A cache of environments by their options, reused across calls (filled in here).
        **env_kwargs: Arguments of every environment (e.g. the torque environment's `dt`).
    """
    envs = {} if envs is None else envs
    logs = {}
    for text in specs:
        spec = parse_agent_spec(text)
        key = (robot, disturbance, steps, settings, spec.env_options, tuple(sorted(env_kwargs.items())))
        if key not in envs:
            envs[key] = make_env(robot, disturbance, steps, settings, **env_kwargs, **spec.env_kwargs)
        logs[text] = run_episode(envs[key], spec.build(envs[key], seed), seed)
    return logs


def cell_settings(robot: str, horizon: int, tightening: str = "lipschitz") -> MPCSettings:
    """The NMPC settings of a cell: the defaults, or the feedback tube designed for `robot`.

    `"feedback"` takes `benchmarks.robust_check.settings_for(robot)` (its ancillary-feedback input share)
    for a built-in robot, `MPCSettings(tightening="feedback")` for any other.

    Raises:
        ValueError: `tightening` is not one of `TIGHTENINGS`.
    """
    if tightening not in TIGHTENINGS:
        raise ValueError(f"tightening must be one of {', '.join(TIGHTENINGS)}, got {tightening!r}")
    if tightening == "lipschitz":
        return MPCSettings(horizon=horizon)
    from benchmarks.robust_check import DESIGNS, settings_for

    base = settings_for(robot) if robot in DESIGNS else MPCSettings(tightening="feedback")
    return dataclasses.replace(base, horizon=horizon)


def run_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """One sweep cell: every agent on one (robot, disturbance, seed), periodic NMPC first.

    Runs in a worker process: the environment and its NMPC are built here, never pickled.
    """
    settings = cell_settings(cell["robot"], cell["horizon"], cell.get("tightening", "lipschitz"))
    seed = cell["seed"]
    envs: dict[tuple, gym.Env] = {}
    logs = run_agents(cell["robot"], cell["disturbance"], cell["steps"], settings, cell["agents"], seed, envs)
    bound = float(next(iter(envs.values())).unwrapped.mpc.robust_bound)  # the same NMPC design in every env
    rows = []
    for spec, log in logs.items():
        row = {"robot": cell["robot"], "disturbance": cell["disturbance"], "seed": seed, "agent": spec}
        row["robust_bound"] = bound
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
    tightening: str = "lipschitz",
) -> list[dict[str, Any]]:
    """Run every (robot, disturbance, seed) cell with `benchmarks.sweep.run_sweep`.

    `tightening` (one of `TIGHTENINGS`) selects the NMPC's constraint tightening in every cell
    (`cell_settings`); `settings` gives the horizon.

    Cells are keyed by their parameters under `out/cells/`: a rerun skips the finished ones, and a cell
    that fails is recorded (and reported) without stopping the others.

    Returns:
        One row of metrics per (robot, disturbance, seed, agent) of the cells that finished.
    """
    agents = [BASELINE, *[a for a in agents if a != BASELINE]]
    for spec in agents:  # bad specs fail here, with the valid choices, before any worker starts
        agent_spec(spec, settings.horizon)  # its values and options too (et:1.5, periodic:0, a missing model)
    for disturbance in disturbances:
        parse_disturbance(disturbance)
    cell_settings("two_link", settings.horizon, tightening)  # a bad tightening fails here
    names = [load_robot(robot).name for robot in robots]  # an unknown robot fails here, not in every cell
    models = {}
    for spec in agents:
        path = parse_agent_spec(spec).path
        if path is not None:
            learned_model(spec, path, names)  # a model set without a robot's model fails here
            models[spec] = model_fingerprint(path)  # a retrained model under the same path: new cells
    negative = [seed for seed in seeds if seed < 0]
    if negative:
        raise ValueError(f"--seeds must be integers >= 0 (episode seeds), got {negative[0]}")
    cells = [
        {
            "robot": robot,
            "disturbance": disturbance,
            "seed": seed,
            "agents": agents,
            "steps": steps,
            "horizon": settings.horizon,
            "tightening": tightening,
            **({"models": models} if models else {}),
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
                f"{row['robot']:10s} {row['disturbance']:14s} {guarantee(row)} "
                f"seed {row['seed']} {row['agent']:16s} "
                f"solves {row['solves']:4d} saved {row['solves_saved_pct']:6.1f} % "
                f"cost ratio {row['cost_ratio']:.4f} violations {row['violations']}"
            )
    return rows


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
    tightening: str = "lipschitz",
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
        `{"rows": one row per run, "table": the means over seeds}`.

    Raises:
        ValueError: Every cell failed.
    """
    rows = compare(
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
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    text = markdown(table)
    write_atomic(out / "compare.md", text)
    write_atomic(out / "compare.json", json.dumps({"table": table}, indent=2))
    pareto(table, out / "pareto.png")
    for robot, label in figure_labels(robots).items():  # one figure per robot as well
        pareto([r for r in table if r["robot"] == robot], out / f"pareto_{label}.png")
    print(text)
    print(f"wrote {out / 'compare.csv'}, compare.md, compare.json, pareto.png")
    return {"rows": rows, "table": table}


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
        default="lipschitz",
        help="the NMPC's constraint tightening: lipschitz (default; its robust-feasibility bound is about 0) "
        "or feedback (the ancillary-feedback tube: a valid guarantee up to its bound, printed per row)",
    )
    parser.add_argument("--quick", action="store_true", help="one seed, 60 steps (unless --seeds, --steps)")
    parser.add_argument("--out", type=Path, default=Path("results/compare"), help="output folder")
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
    return run_comparison(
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


if __name__ == "__main__":
    main()
