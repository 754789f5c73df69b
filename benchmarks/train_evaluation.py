"""The evaluation of `etmpc train`'s models on held-out seeds, beside the baselines, and its sweep files.

A recompute-or-hold id's models run in `benchmarks.compare`'s comparison (`evaluate`, through
`evaluate_triggered`): solves per episode, the closed-loop cost (without the solve price) and the ultimate
bound against periodic NMPC, written as `sweep.json` / `sweep.csv` (one row per model) beside the
comparison's `compare.csv` / `compare.md` and `pareto.png`. A self-triggered id's models run in
`benchmarks.self_trigger.benchmark` beside self-triggered baselines (`evaluate_self_triggered`): solves and
measurements saved, cost and ultimate-bound ratios against `every:1`, written as `sweep.json` and
`self_trigger.md`. Each evaluation adds its metrics to the models' training records, prints the learned
front and returns the sweep's result.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path
from typing import Any

from benchmarks import compare
from benchmarks.sweep import atomic_output, write_atomic
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["evaluate", "evaluate_self_triggered", "evaluate_triggered"]


def evaluate(
    models: list[Path | str],
    robot: str,
    disturbance: str,
    baselines: list[str],
    seeds: list[int],
    steps: int,
    horizon: int,
    out: Path,
    tightening: str = "auto",
) -> dict[str, Any]:
    """Run the learned models beside the baselines on held-out seeds; write the comparison's outputs.

    `tightening` is the NMPC's (`MPCSettings.tightening`), the one the models were trained on.
    """
    return compare.run_comparison(
        [robot],
        [disturbance],
        baselines,
        seeds,
        steps,
        MPCSettings(horizon=horizon),
        out,
        tightening=tightening,
        learned=[str(m) for m in models],
    )


def evaluate_self_triggered(
    args: argparse.Namespace, robot: str, trained: list[dict[str, Any]], models: list[Path]
) -> dict[str, Any]:
    """Evaluate self-triggered models with `benchmarks.self_trigger` beside the baselines; write the sweep."""
    from agents.learned import load_metadata
    from benchmarks.self_trigger import benchmark
    from benchmarks.self_trigger_report import markdown
    from benchmarks.self_trigger_scenario import Scenario

    start = time.perf_counter()
    name, bound = compare.parse_disturbance(args.disturbance)
    task = "reach" if "Reach" in args.env else "fixed"
    scenario = Scenario(robot, task, args.steps, bound, args.horizon, args.tightening, disturbance=name)
    specs = [f"learned:{Path(model).resolve()}" for model in models]
    rows, _ = benchmark(scenario, [*args.baselines, *specs], args.test_seeds)
    table = {row["agent"]: row for row in rows}
    keys = (
        "solves_saved_pct",
        "measurements_saved_pct",
        "cost_ratio",
        "ultimate_bound_ratio",
        "violations",
    )
    for entry, spec in zip(trained, specs, strict=True):
        entry.update({k: table[spec][k] for k in keys})
        entry["timesteps_of_model"] = load_metadata(Path(spec.partition(":")[2]))["timesteps"]
    baselines = {a: r for a, r in table.items() if not a.startswith("learned:")}
    result = _write_sweep(args, trained, baselines, start)
    write_atomic(args.out / "self_trigger.md", markdown(rows, f"{args.env}, {args.disturbance}"))
    print("\nlearned self-triggers (means over the test seeds, against every:1):")
    print("| solve penalty | solves saved | measurements saved | cost ratio | UB ratio | violations |")
    print("|---|---|---|---|---|---|")
    for t in trained:
        print(
            f"| {t['solve_penalty']:g} | {t['solves_saved_pct']:.1f} % | {t['measurements_saved_pct']:.1f} % "
            f"| {t['cost_ratio']:.4f} | {t['ultimate_bound_ratio']:.2f} | {t['violations']} |"
        )
    print(f"wrote {args.out / 'sweep.json'}, self_trigger.md")
    return result


def evaluate_triggered(
    args: argparse.Namespace, robot: str, trained: list[dict[str, Any]], models: list[Path], options: str
) -> dict[str, Any]:
    """Evaluate trigger models (hold `options`) with `evaluate` beside the baselines; write the sweep."""
    from agents.learned import load_metadata

    start = time.perf_counter()
    specs = [f"{Path(model).resolve()}@{options}" for model in models]
    evaluation = evaluate(
        specs,
        robot,
        args.disturbance,
        args.baselines,
        args.test_seeds,
        args.steps,
        args.horizon,
        args.out,
        args.tightening or "auto",
    )
    table = {row["agent"]: row for row in evaluation["table"]}
    for entry, spec in zip(trained, specs, strict=True):
        row = table[f"learned:{spec}"]
        keys = ("solves", "solves_saved_pct", "cost", "cost_ratio", "ultimate_bound", "violations")
        entry.update({k: row[k] for k in keys})
        entry["timesteps_of_model"] = load_metadata(Path(spec.rpartition("@")[0]))["timesteps"]
    baselines = {
        a: {k: v for k, v in r.items() if k not in ("robot", "disturbance")}
        for a, r in table.items()
        if not a.startswith("learned:")
    }
    result = _write_sweep(args, trained, baselines, start)
    with atomic_output(args.out / "sweep.csv") as partial, open(partial, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(trained[0]))
        writer.writeheader()
        writer.writerows(trained)
    print("\nlearned front (means over the test seeds):")
    print("| solve penalty | solves | saved vs periodic | cost ratio | train wall time |")
    print("|---|---|---|---|---|")
    for t in trained:
        print(
            f"| {t['solve_penalty']:g} | {t['solves']:.1f} | {t['solves_saved_pct']:.1f} % "
            f"| {t['cost_ratio']:.5f} | {t['train_wall_time_s']:.0f} s |"
        )
    print(f"wrote {args.out / 'sweep.json'}, sweep.csv, compare.csv, compare.md, pareto.png")
    return result


def _write_sweep(
    args: argparse.Namespace, trained: list[dict[str, Any]], baselines: dict[str, Any], start: float
) -> dict[str, Any]:
    """The sweep's results (the trained models beside the baselines) written to `args.out/sweep.json`."""
    result = {
        "env": args.env,
        "algo": args.algo,
        "disturbance": args.disturbance,
        "test_seeds": args.test_seeds,
        "steps": args.steps,
        "models": trained,
        "baselines": baselines,
        "eval_wall_time_s": time.perf_counter() - start,
    }
    write_atomic(args.out / "sweep.json", json.dumps(result, indent=2))
    return result
