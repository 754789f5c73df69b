"""The measurements of the solver-speed benchmark, each in a process of its own.

`run_cell` builds one robot x solver configuration twice (a first build on an empty cache, then a cached
build that runs the nominal closed loop), `run_dompc` runs do-mpc's closed loop (`benchmarks.speed.
dompc`); each measurement is a fresh interpreter (`child`) on a fresh cache folder, which prints its result
as one marked JSON line. `summarize_loop` turns a closed loop's per-solve times into cold and warm
statistics.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.speed.memory import TreeMemorySampler, peaks_mb, rss_mb

#: The package of the peer comparisons (a source checkout's: they are not installed with the wheel).
PEERS = "benchmarks.peers"

__all__ = [
    "CONVERGED",
    "DEFAULT_CONFIGS",
    "DT",
    "HORIZON",
    "ROBOTS",
    "SOLVER_CONFIGS",
    "child",
    "closed_loop",
    "run_cell",
    "run_dompc",
    "summarize_loop",
]

ROBOTS = ("two_link", "ur5", "panda")
#: Solver configuration (the table's "backend" column) -> `RobustNMPC` settings.
SOLVER_CONFIGS: dict[str, dict[str, Any]] = {
    "sqp": {"backend": "sqp", "compile": True},
    "sqp_interpreted": {"backend": "sqp", "compile": False},
    "ipopt": {"backend": "ipopt"},
    "sqp_nlp": {"backend": "sqp", "compile": True, "linearisation": "nlp"},
}
#: The configurations measured unless `--backends` says otherwise (`sqp_nlp` is the reference of the
#: stage-wise linearisation, `MPCSettings.linearisation`).
DEFAULT_CONFIGS = ("sqp", "sqp_interpreted", "ipopt")
HORIZON = 20
DT = 0.05
CONVERGED = 1e-3
_MARKER = "SOLVER_SPEED_RESULT "
_ROOT = Path(__file__).resolve().parents[2]


def closed_loop(controller: Any, plant: Any, robot: Any, cost: Any, steps: int) -> dict[str, Any]:
    """Run the nominal closed loop of `steps` solves; return its times, iterations and cost.

    Args:
        controller: A callable `x -> (u0, wall_time, solver_time, iterations, success)`.
        plant: The plant (`nominal_step(x, u)`).
        robot: The robot (`x_start`, `x_goal`).
        cost: The stage cost `L(x, u)`.
        steps: Number of closed-loop steps (one solve each).

    Returns:
        Per-solve lists (`wall`, `solver`, `iterations`), the closed-loop cost, the final distance to the
        goal, whether it converged, the first step within `CONVERGED` of the goal and the failures.
    """
    x = np.array(robot.x_start, dtype=float)
    wall, solver, iterations = [], [], []
    failures, total, reached = 0, 0.0, None
    for k in range(steps):
        u, wall_k, solver_k, iterations_k, success = controller(x)
        wall.append(wall_k)
        solver.append(solver_k)
        iterations.append(iterations_k)
        failures += not success
        total += float(cost(x, u)) * DT
        x = plant.nominal_step(x, u)
        if reached is None and np.linalg.norm(x - robot.x_goal) < CONVERGED:
            reached = k + 1
    distance = float(np.linalg.norm(x - robot.x_goal))
    return {
        "steps": steps,
        "wall": wall,
        "solver": solver,
        "iterations": iterations,
        "cost": total,
        "final_distance": distance,
        "converged": bool(distance < CONVERGED),
        "steps_to_converge": reached,
        "failures": failures,
    }


def _build_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Build one robot x backend solver (timed, with memory); run the closed loop if `spec["loop"]`."""
    import casadi  # noqa: F401
    import pinocchio  # noqa: F401

    from etmpc_gym.dynamics import Plant
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    robot = load_robot(spec["robot"])
    rss_before = rss_mb()
    sampler = TreeMemorySampler() if not spec["loop"] else contextlib.nullcontext()
    with sampler:  # the first build only: the cached build's timing stays undisturbed
        start = time.perf_counter()
        mpc = RobustNMPC(
            robot, horizon=HORIZON, dt=DT, seed=spec.get("seed", 0), **SOLVER_CONFIGS[spec["backend"]]
        )
        construct = time.perf_counter() - start
    rss_built = rss_mb()
    plant = Plant(robot.model, DT)

    def controller(x: np.ndarray) -> tuple[np.ndarray, float, float, int, bool]:
        plan = mpc.solve(x)
        return plan.u[0], plan.wall_time, plan.solver_time, plan.iterations, plan.success

    result: dict[str, Any] = {
        "construct_time": construct,
        "build_time": mpc.build_time,
        "compiled": bool(mpc.build_log.get("compiled", False)),
        "cache_hit": bool(mpc.build_log.get("cache_hit", False)),
        "rss_before_mb": rss_before,
        "rss_built_mb": rss_built,
    }
    if spec["loop"]:
        result["loop"] = closed_loop(controller, plant, robot, mpc.cost, spec["steps"])
    else:
        controller(np.array(robot.x_start, dtype=float))
    # After the closed loop the RSS also holds its logs (a few kB per hundred steps): negligible.
    result["rss_solved_mb"] = rss_mb()
    result["held_mb"] = result["rss_solved_mb"] - rss_before
    result.update(peaks_mb())
    # The sampler misses what lasts under a period, the builder's own peak (`RUSAGE_SELF`) does not.
    result["build_peak_mb"] = max(getattr(sampler, "peak_mb", 0.0), result["peak_self_mb"])
    return result


def child() -> None:
    """Entry point of a measuring process: the spec is `sys.argv[1]` (JSON); prints the result."""
    import warnings

    warnings.simplefilter("ignore")  # robust-bound and rterm warnings; not what is measured
    spec = json.loads(sys.argv[1])
    if "entry" in spec:  # a peer's cell (`module:function`): the peers build on this module, not it on them
        module, name = spec["entry"].split(":")
        result = getattr(importlib.import_module(module), name)(spec)
    else:
        result = _build_cell(spec)
    print(_MARKER + json.dumps(result), flush=True)


def _run_child(spec: dict[str, Any], cache: Path, timeout: float = 3600.0) -> dict[str, Any]:
    """Run `child` with `spec` in a fresh interpreter on the cache folder `cache`."""
    env = dict(os.environ, ETMPC_GYM_CACHE=str(cache))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH", "")) if p)
    code = "from benchmarks.speed.loop import child; child()"
    try:
        out = subprocess.run(
            [sys.executable, "-c", code, json.dumps(spec)],
            capture_output=True,
            text=True,
            env=env,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    for line in reversed(out.stdout.splitlines()):
        if line.startswith(_MARKER):
            return json.loads(line[len(_MARKER) :])
    return {"error": f"exit {out.returncode}: {out.stderr.strip()[-800:]}"}


def summarize_loop(loop: dict[str, Any]) -> dict[str, Any]:
    """Cold and warm statistics of a closed loop (warm: every solve but the first)."""
    wall, solver, iterations = (np.asarray(loop[k], dtype=float) for k in ("wall", "solver", "iterations"))
    return {
        "cold_wall": float(wall[0]),
        "cold_solver": float(solver[0]),
        "cold_iterations": int(iterations[0]),
        "warm_wall_median": float(np.median(wall[1:])),
        "warm_wall_p95": float(np.percentile(wall[1:], 95)),
        "warm_solver_median": float(np.median(solver[1:])),
        "warm_solver_p95": float(np.percentile(solver[1:], 95)),
        "warm_iterations_mean": float(np.mean(iterations[1:])),
        "warm_iterations_max": int(np.max(iterations[1:])),
        "cost": loop["cost"],
        "final_distance": loop["final_distance"],
        "converged": loop["converged"],
        "steps_to_converge": loop["steps_to_converge"],
        "failures": loop["failures"],
        "steps": loop["steps"],
    }


def run_cell(
    robot: str, backend: str, steps: int, seed: int = 0, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """First build, cached build and closed loop of one robot x backend, each in a process of its own.

    Args:
        robot: A name of `ROBOTS`.
        backend: A name of `SOLVER_CONFIGS`.
        steps: Closed-loop steps.
        seed: Seed of the NMPC constants' sampling.
        progress: Called with a short line before each of the two processes (they may take minutes).
    """
    report = progress or (lambda _: None)
    with tempfile.TemporaryDirectory(prefix="etmpc_solver_speed_") as cache:
        spec = {"kind": "build", "robot": robot, "backend": backend, "steps": steps, "seed": seed}
        report("first build (empty cache)")
        first = _run_child({**spec, "loop": False}, Path(cache))
        if "error" not in first:
            report(f"cached build, then a {steps}-step closed loop")
        cached = _run_child({**spec, "loop": True}, Path(cache)) if "error" not in first else first
    cell: dict[str, Any] = {"robot": robot, "backend": backend, "first_build": first, "cached_build": cached}
    if "error" in cached:
        cell["error"] = cached["error"]
        return cell
    cell["cached_build"] = {k: v for k, v in cached.items() if k != "loop"}
    cell["samples"] = cached["loop"]
    cell.update(summarize_loop(cached["loop"]))
    return cell


def run_dompc(steps: int) -> dict[str, Any]:
    """do-mpc's closed loop on the 2-link arm, in a process of its own."""
    with tempfile.TemporaryDirectory(prefix="etmpc_solver_speed_") as cache:
        spec = {"kind": "dompc", "entry": f"{PEERS}.dompc:dompc_cell", "robot": "two_link", "steps": steps}
        result = _run_child(spec, Path(cache))
    if "error" in result:
        return result
    return {"version": result["version"], "setup_time": result["setup_time"], "samples": result["loop"]} | (
        summarize_loop(result["loop"])
    )
