"""The paper's triggering rules under disturbance: the targets table and the rule study.

Targets (per robot): the discrete rule (24a)/(24b) with plan-local constants (`et:SIGMA`) and
the corrected continuous rule (19) (`et_continuous:SIGMA`, plant in continuous time), against periodic
NMPC in the same time model, one episode per seed: holds in the first 20 steps (the target: at least 5
for (24a)/(24b) and 3 for (19) on every seed), solves saved, closed-loop cost ratio, violations.

Both at the default cap on the Lipschitz tightening radii (`MPCSettings.max_tightening = 0.5` of the goal's
margin to X) and at 0.1: with the Lipschitz tightening the radii reach the cap within a few steps, and the
first plan, which the rule holds, is shaped by it. And with the ancillary-feedback tightening
(`tightening="feedback"`, the library's self-designing tube, where it designs and its robust-feasibility
bound covers the disturbance: the guarantee holds).

Study (per robot): constants mode (`plan`, `box`, `terminal`) x `sigma` x `(dt, N, cap)`: the same
columns as means over the seeds, and the smallest number of holds in the first 20 steps over the seeds.

    python -m benchmarks.rule_study --robots two_link ur5 --seeds 10 --out results/rule_study
    python -m benchmarks.rule_study --quick   # two_link, 2 seeds, 40 steps, one (dt, N, cap)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.evaluation import summarize
from benchmarks.bench.scenarios import run_specs as run_agents
from benchmarks.checks import explicit_options, output_dir, parse_disturbance
from benchmarks.sweep import write_atomic
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot
from etmpc_gym.trigger.bounds import RULE_CONSTANTS

SIGMAS = (0.1, 0.5, 0.9)
#: `(dt, N, max_tightening)` of the study: the paper's example with the default cap on the tightening
#: radii and a tighter one, a shorter horizon, a finer period.
GRIDS = ((0.05, 20, 0.5), (0.05, 20, 0.1), (0.05, 10, 0.5), (0.025, 20, 0.5))
#: Caps on the tightening radii (`MPCSettings.max_tightening`) of the targets table.
CAPS = (0.5, 0.1)
COLUMNS = ("solves", "holds_first_20", "solves_saved_pct", "cost_ratio", "violations")


def tube_covers(robot: str, settings: MPCSettings, bound: float) -> bool:
    """Whether the feedback tube of `settings` designs for `robot` at `bound` and its bound covers it."""
    import warnings

    from etmpc_gym.errors import GuaranteeWarning
    from etmpc_gym.mpc.nmpc import RobustNMPC

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)  # the answer is the bound, compared below
            mpc = RobustNMPC(load_robot(robot), settings, disturbance_bound=bound)
    except ValueError:  # the tube's search finds no contracting feedback (Panda today)
        return False
    return bool(mpc.robust_bound >= bound)


def targets(
    robot: str,
    seeds: list[int],
    steps: int,
    sigma: float,
    disturbance: str,
    caps: tuple[float, ...] = CAPS,
    tube: bool = True,
) -> list[dict[str, Any]]:
    """One row per (tightening, rule, seed): the rules against periodic NMPC in the same settings.

    Args:
        robot: Robot name.
        seeds: Episode seeds.
        steps: Episode length.
        sigma: The rules' `sigma`.
        disturbance: Disturbance spec.
        caps: Caps on the Lipschitz tightening radii (`MPCSettings.max_tightening`), one group each.
        tube: Also the ancillary-feedback tightening (`tightening="feedback"`, the library's own design),
            when it designs for the robot and its robust-feasibility bound covers the disturbance (the
            continuous rule does not apply there).
    """
    groups: list[tuple[str, MPCSettings, bool]] = [
        (f"Lipschitz, cap {cap:g}", MPCSettings(horizon=20, max_tightening=cap), True) for cap in caps
    ]
    bound = parse_disturbance(disturbance)[1] or 0.0
    tube_settings = MPCSettings(horizon=20, tightening="feedback")
    if tube and tube_covers(robot, tube_settings, bound):
        groups.append(("feedback tube", tube_settings, False))
    rows = []
    for label, settings, continuous in groups:
        envs: dict[tuple, Any] = {}
        rules = [
            ("(24a)/(24b)", ["periodic:1", f"et:{sigma}"]),
            ("(24a)/(24b), feedback hold", ["periodic:1", f"et:{sigma}@feedback"]),
        ]
        if continuous:
            rules.append(("(19) corrected", ["periodic:1@continuous", f"et_continuous:{sigma}"]))
        for seed in seeds:
            for rule, specs in rules:
                logs = run_agents(robot, disturbance, steps, settings, specs, seed, envs)
                row = summarize(logs[specs[1]], logs[specs[0]])
                rows.append(
                    {"robot": robot, "tightening": label, "rule": rule, "seed": seed}
                    | {k: row[k] for k in COLUMNS}
                )
    return rows


def study(
    robot: str,
    seeds: list[int],
    steps: int,
    disturbance: str,
    grids: tuple[tuple[float, int, float], ...] = GRIDS,
) -> list[dict[str, Any]]:
    """Constants mode x sigma x (dt, N, cap): means over seeds, and the fewest holds in the first 20 steps."""
    rows = []
    for dt, horizon, cap in grids:
        settings = MPCSettings(horizon=horizon, max_tightening=cap)
        specs = [f"et:{sigma}@{mode}" for mode in RULE_CONSTANTS for sigma in SIGMAS]
        per_seed: dict[str, list[dict]] = {spec: [] for spec in specs}
        envs: dict[tuple, Any] = {}
        for seed in seeds:
            logs = run_agents(robot, disturbance, steps, settings, ["periodic:1", *specs], seed, envs, dt=dt)
            for spec in specs:
                per_seed[spec].append(summarize(logs[spec], logs["periodic:1"]))
        for spec, members in per_seed.items():
            sigma, mode = spec.removeprefix("et:").split("@")
            row = {"robot": robot, "dt": dt, "N": horizon, "max_tightening": cap}
            row |= {"constants": mode, "sigma": float(sigma)}
            row.update({k: float(np.mean([m[k] for m in members])) for k in COLUMNS})
            row["min_holds_first_20"] = int(min(m["holds_first_20"] for m in members))
            rows.append(row)
    return rows


def markdown(target_rows: list[dict], study_rows: list[dict], sigma: float) -> str:
    """The targets (per seed, then the worst seed) and the study in Markdown."""
    lines = []
    if target_rows:
        lines += [
            f"Targets (sigma = {sigma}): per rule, the worst seed and the mean over seeds.",
            "",
            "| robot | tightening | rule | seeds | holds in first 20 (min / mean) | saved (mean) "
            "| cost ratio (mean / max) | violations (total) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        groups: dict[tuple, list[dict]] = {}
        for r in target_rows:
            groups.setdefault((r["robot"], r["tightening"], r["rule"]), []).append(r)
        for (robot, tightening, rule), members in groups.items():
            holds = [m["holds_first_20"] for m in members]
            ratios = [m["cost_ratio"] for m in members]
            lines.append(
                f"| {robot} | {tightening} | {rule} | {len(members)} | {min(holds)} / {np.mean(holds):.1f} | "
                f"{np.mean([m['solves_saved_pct'] for m in members]):.1f} % | {np.mean(ratios):.4f} / "
                f"{max(ratios):.4f} | {sum(m['violations'] for m in members)} |"
            )
    if study_rows:
        lines += [
            "",
            "Study: constants mode x sigma x (dt, N, tightening cap), means over the seeds.",
            "",
            "| robot | dt | N | cap | constants | sigma | solves | holds in first 20 (mean / min) | saved "
            "| cost ratio | violations |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in study_rows:
            lines.append(
                f"| {r['robot']} | {r['dt']} | {r['N']} | {r['max_tightening']} | {r['constants']} | "
                f"{r['sigma']} | "
                f"{r['solves']:.1f} | {r['holds_first_20']:.1f} / {r['min_holds_first_20']} | "
                f"{r['solves_saved_pct']:.1f} % | {r['cost_ratio']:.4f} | {r['violations']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    """Run the targets and/or the study; print and write `rule_study.json` and `rule_study.md`."""
    parser = argparse.ArgumentParser(
        prog="etmpc rules", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=["two_link"])
    parser.add_argument(
        "--seeds", type=int, default=None, help="number of seeds (--seed, --seed + 1, ...; default 10)"
    )
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument(
        "--steps", type=int, default=None, help="steps per episode (default 150; 40 with --quick)"
    )
    parser.add_argument("--sigma", type=float, default=0.5, help="sigma of the targets table")
    parser.add_argument("--disturbance", default="uniform:0.01")
    parser.add_argument("--no-targets", action="store_true", help="skip the targets table")
    parser.add_argument("--no-study", action="store_true", help="skip the constants x sigma x (dt, N) study")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="two_link (unless --robots), 2 seeds (unless --seeds), 40 steps (unless --steps), one grid "
        "point",
    )
    parser.add_argument("--out", type=Path, default=Path("results/rule_study"))
    args = parser.parse_args(argv)
    if args.seeds is None:  # explicit --seeds and --steps win over --quick
        args.seeds = 2 if args.quick else 10
    if args.steps is None:
        args.steps = 40 if args.quick else 150
    if args.seeds < 1 or args.steps < 1:
        parser.error("--seeds and --steps must be >= 1")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0 (the first episode seed), got {args.seed}")
    if not 0 < args.sigma < 1:
        parser.error("--sigma must be in (0, 1)")
    try:
        parse_disturbance(args.disturbance)
        for robot in args.robots:
            load_robot(robot)
    except ValueError as error:
        parser.error(str(error))
    output_dir(args.out)  # a file, or a folder that cannot be written, fails now and not after the run
    grids = GRIDS
    if args.quick:
        grids = GRIDS[:1]
        if "robots" not in explicit_options(parser, argv):  # explicit --robots win over --quick
            args.robots = ["two_link"]
    seeds = [args.seed + i for i in range(args.seeds)]
    start = time.perf_counter()
    target_rows, study_rows = [], []
    for robot in args.robots:
        if not args.no_targets:
            target_rows += targets(robot, seeds, args.steps, args.sigma, args.disturbance)
        if not args.no_study:
            study_rows += study(robot, seeds, args.steps, args.disturbance, grids)
    text = markdown(target_rows, study_rows, args.sigma)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "disturbance": args.disturbance,
        "steps": args.steps,
        "seeds": seeds,
        "sigma": args.sigma,
        "seconds": time.perf_counter() - start,
        "targets": target_rows,
        "study": study_rows,
    }
    write_atomic(args.out / "rule_study.json", json.dumps(result, indent=2))
    write_atomic(args.out / "rule_study.md", text)
    print(f"wrote {args.out / 'rule_study.json'}, rule_study.md")
    return result


if __name__ == "__main__":
    main()
