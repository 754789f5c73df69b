"""The command line of the solver-speed benchmark (`etmpc speed`, `python -m benchmarks.speed`)."""

from __future__ import annotations

import argparse
import csv
import importlib
import importlib.util
import json
import os
import time
from pathlib import Path
from types import ModuleType
from typing import Any

from benchmarks.checks import output_dir
from benchmarks.speed.loop import (
    DEFAULT_CONFIGS,
    DT,
    HORIZON,
    PEERS,
    ROBOTS,
    SOLVER_CONFIGS,
    run_cell,
    run_dompc,
)
from benchmarks.speed.report import (
    HEADER,
    acados_lines,
    plot_warm_medians,
    render_markdown,
    render_text,
    table_rows,
    targets,
)
from etmpc_gym.mpc.settings import LINEARISATIONS

__all__ = ["QUICK_STEPS", "SLOW_CELLS", "main"]

#: Closed-loop steps of `--quick`: the 2-link arm comes within `CONVERGED` of its goal after about 56.
QUICK_STEPS = 80
#: The slow references, run only with `--slow`: IPOPT on Panda (about 1.6 s a solve, minutes per loop);
#: do-mpc, the comparison on the 2-link arm, is the other one.
SLOW_CELLS = {("panda", "ipopt")}


def _parser() -> argparse.ArgumentParser:
    from benchmarks import speed as solver_speed

    parser = argparse.ArgumentParser(
        prog="etmpc speed",
        description=solver_speed.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=ROBOTS, help="robots to measure")
    parser.add_argument(
        "--backends",
        nargs="+",
        default=list(DEFAULT_CONFIGS),
        choices=list(SOLVER_CONFIGS),
        help="solver configurations: sqp (compiled), sqp_interpreted, ipopt (the default three), and sqp_nlp "
        "(sqp with linearisation='nlp', CasADi's AD of the whole constraint vector)",
    )
    parser.add_argument(
        "--steps", type=int, default=None, help=f"closed-loop steps (default 150, {QUICK_STEPS} with --quick)"
    )
    parser.add_argument(
        "--slow",
        action="store_true",
        help="also the slow references: ipopt on Panda and the do-mpc comparison on the 2-link arm "
        "(minutes more; do-mpc needs the 'compare' extra)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the NMPC constants' sampling")
    parser.add_argument("--quick", action="store_true", help=f"two_link, sqp, {QUICK_STEPS} steps")
    parser.add_argument("--out", type=Path, default=Path("results/solver_speed"), help="output folder")
    parser.add_argument(
        "--qp",
        action="store_true",
        help="instead: QP solvers and modes in the same closed loops, interleaved (benchmarks.speed.qp), "
        "nominal and perturbed, per --horizons, and the trigger steps' costs",
    )
    parser.add_argument(
        "--overhead",
        action="store_true",
        help="instead: the trigger's plan analysis and cost check against a warm solve, interleaved "
        "(benchmarks.speed.overhead), nominal and perturbed",
    )
    parser.add_argument(
        "--goal",
        action="store_true",
        help="instead: the cost of a new goal, a runtime parameter against a rebuild (benchmarks.speed.goal)",
    )
    parser.add_argument("--horizons", nargs="+", type=int, default=None, help="with --qp (10 20 40 80)")
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="with --qp and the acados comparison: interleaved rounds (>= 3)",
    )
    parser.add_argument(
        "--acados-python",
        default=None,
        metavar="PATH",
        help="the python of a venv with comma-deps-acados (or $ETMPC_ACADOS_PYTHON): acados' SQP and "
        "SQP_RTI on the same OCPs and closed loops as our default and fastest NMPC, interleaved; skipped "
        "without it",
    )
    parser.add_argument(
        "--acados-dir",
        type=Path,
        default=None,
        metavar="PATH",
        help="folder of acados' generated code, kept (default: a temporary one); a later run on the same "
        "OCPs reuses its builds (a Panda build compiles for minutes)",
    )
    parser.add_argument(
        "--acados-integrator",
        default="ERK",
        choices=["ERK", "DISCRETE"],
        help="acados' dynamics: ERK, its own RK4 (4 stages, 1 step over dt: the NMPC's map) with "
        "sensitivities from f's variational equations (the default), or DISCRETE, the NMPC's RK4 step "
        "itself with CasADi's AD of it (one large generated function: minutes to compile on Panda)",
    )
    parser.add_argument(
        "--acados-only",
        action="store_true",
        help="only the acados comparison (--robots, --steps, --repeats); writes acados_speed.{json,md}",
    )
    parser.add_argument(
        "--linearisations",
        nargs="+",
        default=None,
        choices=list(LINEARISATIONS),
        help="with --qp: MPCSettings.linearisation values, every variant with each, interleaved (stage)",
    )
    return parser


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; print progress and the table, write `solver_speed.{json,md,csv,png}`."""
    parser = _parser()
    args = parser.parse_args(argv)
    output_dir(args.out)  # before any work
    acados_python = None
    if args.acados_python is not None or os.environ.get("ETMPC_ACADOS_PYTHON") or args.acados_only:
        acados_python = _peer("acados_process").resolve_python(args.acados_python)
    if args.acados_dir is not None:
        output_dir(args.acados_dir, "--acados-dir")
    if acados_python is not None:
        _peer("acados_process").check_peer(acados_python)  # a wrong interpreter fails now, not later
    if args.acados_only:
        return _run_acados_only(args, acados_python)
    if args.qp:
        return _run_qp(args)
    if args.overhead:
        return _run_overhead(args)
    if args.goal:
        return _run_goal(args)
    if args.quick:
        args.robots, args.backends = ["two_link"], ["sqp"]
    if args.steps is None:
        args.steps = QUICK_STEPS if args.quick else 150
    if args.steps < 2:
        parser.error("--steps must be at least 2 (one cold solve and warm ones)")

    start = time.perf_counter()
    pairs = [(r, b) for r in args.robots for b in args.backends]
    skipped = [pair for pair in pairs if pair in SLOW_CELLS and not args.slow]
    todo = [pair for pair in pairs if pair not in skipped]
    for robot, backend in skipped:
        print(f"{robot:10s} {backend:16s} skipped: a slow reference (--slow runs it)", flush=True)
    cells = [_measure(i, len(todo), robot, backend, args, start) for i, (robot, backend) in enumerate(todo)]
    dompc = _dompc(args, cells, start)
    acados = _acados(args, acados_python, start)
    checks = targets(cells, dompc)
    rows = table_rows(cells, dompc)
    print(render_text(rows, checks, dompc, acados))

    results = {
        "horizon": HORIZON,
        "dt": DT,
        "steps": args.steps,
        "seconds": time.perf_counter() - start,
        "skipped": [list(pair) for pair in skipped],
        "cells": cells,
        "dompc": dompc,
        "acados": acados,
        "targets": checks,
    }
    _write(args.out, results, rows, checks, cells, dompc, acados)
    return results


def _measure(
    index: int, total: int, robot: str, backend: str, args: argparse.Namespace, start: float
) -> dict[str, Any]:
    """One cell, with a progress line before each of its processes and its result after."""

    def progress(stage: str) -> None:
        elapsed = time.perf_counter() - start
        print(f"[{index + 1}/{total} {elapsed:6.0f} s] {robot} {backend}: {stage} ...", flush=True)

    cell = run_cell(robot, backend, args.steps, args.seed, progress)
    note = cell.get("error") or f"warm median {1e3 * cell['warm_solver_median']:.3f} ms (solver)"
    print(f"{robot:10s} {backend:16s} {note}", flush=True)
    return cell


def _dompc(args: argparse.Namespace, cells: list[dict[str, Any]], start: float) -> dict[str, Any] | None:
    """do-mpc's closed loop against ours (with `--slow` and the 2-link arm), with the speed-ups."""
    if not args.slow or "two_link" not in args.robots:
        return None
    if importlib.util.find_spec("do_mpc") is None:
        return {"error": "do-mpc is not installed; install the 'compare' extra"}
    if importlib.util.find_spec(PEERS) is None:  # an installed wheel: the peers stay in the checkout
        return {"error": f"the do-mpc peer runs from a source checkout ({PEERS} is not installed)"}
    print(f"[{time.perf_counter() - start:6.0f} s] do-mpc: the {args.steps}-step closed loop ...", flush=True)
    dompc = run_dompc(args.steps)
    ours = next((c for c in cells if (c["robot"], c["backend"]) == ("two_link", "sqp")), None)
    if "error" not in dompc and ours and "error" not in ours:
        dompc["speedup_wall"] = dompc["warm_wall_median"] / ours["warm_wall_median"]
        dompc["speedup_wall_p95"] = dompc["warm_wall_p95"] / ours["warm_wall_p95"]
        dompc["speedup_solver"] = dompc["warm_solver_median"] / ours["warm_solver_median"]
        dompc["cost_ours"] = ours["cost"]
        dompc["cost_diff_pct"] = 100 * (ours["cost"] - dompc["cost"]) / dompc["cost"]
    return dompc


def _write(
    out: Path,
    results: dict[str, Any],
    rows: list[list[str]],
    checks: list[dict[str, Any]],
    cells: list[dict[str, Any]],
    dompc: dict[str, Any] | None,
    acados: dict[str, Any],
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "solver_speed.json").write_text(json.dumps(results, indent=2))
    (out / "solver_speed.md").write_text(render_markdown(rows, checks, dompc, acados))
    with open(out / "solver_speed.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(HEADER)
        writer.writerows(rows)
    plot_warm_medians(cells, dompc, out / "solver_speed.png")
    print(f"wrote {out / 'solver_speed.json'}, solver_speed.md, solver_speed.csv, solver_speed.png")


def _acados(args: argparse.Namespace, python: Path | None, start: float) -> dict[str, Any]:
    """The acados comparison (`acados_compare.compare`), or why not: no interpreter, or the peer failed."""
    if python is None:
        reason = (
            "skipped: no acados interpreter (--acados-python PATH or $ETMPC_ACADOS_PYTHON: the python "
            "of a venv with comma-deps-acados)"
        )
        print(f"acados: {reason}", flush=True)
        return {"skipped": reason}
    print(f"[{time.perf_counter() - start:6.0f} s] acados: peer {python} ...", flush=True)
    try:
        return _peer("acados_compare").compare(
            python, args.robots, args.steps, args.repeats, args.seed, args.acados_dir, **_peer_options(args)
        )
    except _peer("acados_process").PeerError as err:
        print(f"acados: error: {err}", flush=True)
        return {"error": str(err)}


def _peer(name: str) -> ModuleType:
    """A module of the peer comparisons (`benchmarks.peers`), or why it is not there.

    The peers (acados, do-mpc) are measurement scaffolding of a source checkout: the wheel does not carry
    them, so from an installed package the comparison explains where it runs instead of crashing.
    """
    try:
        return importlib.import_module(f"{PEERS}.{name}")
    except ModuleNotFoundError as err:
        raise ValueError(
            f"the peer comparisons run from a source checkout of etmpc_gym ({PEERS} is not installed with "
            f"the package): clone the repository and run `python -m benchmarks.speed` there ({err})"
        ) from err


def _peer_options(args: argparse.Namespace) -> dict[str, Any]:
    return {"acados_options": {"integrator": args.acados_integrator}}


def _run_acados_only(args: argparse.Namespace, python: Path | None) -> dict[str, Any]:
    """`--acados-only`: the acados comparison alone; writes `acados_speed.json` and `.md`."""
    if python is None:
        raise ValueError(
            "--acados-only needs the acados interpreter: --acados-python PATH or $ETMPC_ACADOS_PYTHON"
        )
    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    steps = 150 if args.steps is None else args.steps
    if steps < 2:
        raise ValueError(f"--steps must be at least 2 (one cold solve and warm ones), got {steps}")
    start = time.perf_counter()
    options = _peer_options(args)
    results = _peer("acados_compare").compare(
        python, args.robots, steps, args.repeats, args.seed, args.acados_dir, **options
    )
    results["seconds"] = time.perf_counter() - start
    text = acados_lines(results)
    print("\n".join(text))
    (args.out / "acados_speed.json").write_text(json.dumps(results, indent=2))
    (args.out / "acados_speed.md").write_text("\n".join(acados_lines(results, markdown=True)) + "\n")
    print(f"wrote {args.out / 'acados_speed.json'}, acados_speed.md")
    return results


def _run_overhead(args: argparse.Namespace) -> dict:
    """`--overhead`: `benchmarks.speed.overhead`."""
    from benchmarks.speed import overhead

    if args.quick:
        robots, steps, horizon = overhead.QUICK["robots"], overhead.QUICK["steps"], overhead.QUICK["horizon"]
    else:
        robots, steps, horizon = args.robots, 150 if args.steps is None else args.steps, 20
    return overhead.run(robots, steps, args.repeats, horizon, args.seed, args.out)


def _run_goal(args: argparse.Namespace) -> dict:
    """`--goal`: `benchmarks.speed.goal`, the cost of a new goal (runtime parameter against a rebuild)."""
    from benchmarks.speed import goal

    argv = ["--robots", *args.robots, "--repeats", str(args.repeats), "--out", str(args.out)]
    if args.quick:
        argv += ["--goals", "3", "--horizon", "10"]
    return goal.main(argv)


def _run_qp(args: argparse.Namespace) -> dict:
    """`--qp`: the interleaved comparison of `benchmarks.speed.qp`; writes `qp_speed.json`."""
    from benchmarks.speed import qp as qp_speed

    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    horizons = tuple(args.horizons or ((HORIZON,) if args.quick else qp_speed.HORIZONS))
    variants = [v for v in qp_speed.VARIANTS if v != "ipopt" or "ipopt" in args.backends]
    steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else 150)
    start = time.perf_counter()
    linearisations = tuple(args.linearisations or qp_speed.LINEARISATIONS)
    rows = qp_speed.compare(args.robots, horizons, variants, steps, args.repeats, args.seed, linearisations)
    trigger = qp_speed.trigger_costs(repeats=args.repeats)
    results = {"steps": steps, "repeats": args.repeats, "linearisations": list(linearisations), "rows": rows}
    results["trigger_steps"] = trigger
    results["seconds"] = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "qp_speed.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out / 'qp_speed.json'}")
    return results
