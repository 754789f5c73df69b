"""Solver speed: build time, cold and warm solve time, and memory of the robust NMPC, against do-mpc.

Per robot (`two_link`, `ur5`, `panda`) and backend (`sqp`: sqpmethod on compiled NLP functions, the
default; `sqp_interpreted`: the same with `compile=False`; `ipopt`), with `horizon=20`, `dt=0.05` and
the default settings otherwise:

- build time, first (empty cache) and cached (second process on the same cache): `build` is
  `mpc.build_time` (the solvers, compiling included), `construct` the whole `RobustNMPC(...)` call
  (terminal set and Lipschitz constants too, which share the cache);
- the cold solve (the first of the closed loop) and the warm solves (all the others): median and p95 of
  both the solver's own time (`Plan.solver_time`) and the wall time of `solve()` (`Plan.wall_time`,
  Python overhead included), and the iterations;
- the nominal closed loop (`--steps`, default 150) from `robot.x_start`, `x = Plant.nominal_step(x,
  plan.u[0])`: its cost `sum_k L(x_k, u_k) dt`, whether it converged (`||x_final - x_goal|| < 1e-3`),
  the first step within that distance, and the solve failures (`Plan.success` false).

Every cell runs in processes of its own, each on a fresh cache folder (`ETMPC_GYM_CACHE`): the first
build in one, then the cached build and the closed loop in a second. Memory is measured in those
processes (Linux):

- peak of the first build of the Panda solver (`RobustNMPC(...)` on an empty cache, C compiler
  included): the largest resident memory of the builder and all its descendants (`gcc` and its `cc1`,
  `as`, `ld`) at once, sampled every 10 ms from `/proc` by a thread of the builder (first builds only),
  or the builder's own peak (`RUSAGE_SELF`) if larger. The JSON also keeps the `getrusage` view:
  `peak_self_mb` and `peak_children_mb` (`RUSAGE_CHILDREN`: the largest waited-for descendant, the
  compiler's children included since `gcc` waits for them). Their sum is a loose upper bound only: on
  Linux a child's `ru_maxrss` starts from the RSS it inherits at fork (here the builder's), so the
  children's figure is never below the builder's.
- memory a built 2-link solver holds: growth of `VmRSS` from after the imports (CasADi, Pinocchio,
  etmpc_gym) and `load_robot` to after `RobustNMPC(...)` and one solve, in the first-build and the
  cached-build process; the larger is held against the target.

The table's last column gives, per cell, the larger held memory and the first build's peak.

do-mpc (the framework a user would pick instead; `pip install -e ".[compare]"`) runs the same problem on
the 2-link arm in a process of its own: a discrete-time model whose right-hand side is `mpc.F` (the same
RK4 step), horizon 20, `t_step` 0.05, the same stage cost as `lterm` (do-mpc's `rterm` penalises input
changes, so it stays zero and the input cost is in `lterm`), the terminal cost `(x - x_g)' P (x - x_g)`
as `mterm`, the same state and input bounds (not the terminal-set constraint `V <= alpha_v`), its
default settings otherwise (IPOPT, output suppressed), and the same closed loop; it reports the wall
time of `make_step` and the solver's own time (the call of its CasADi `nlpsol` inside `make_step`).

    python -m benchmarks.solver_speed --out results/solver_speed
    python -m benchmarks.solver_speed --robots two_link ur5 --backends sqp ipopt --steps 200
    python -m benchmarks.solver_speed --quick  # two_link, sqp, 80 steps (do-mpc if installed), ~10 s
    python -m benchmarks.solver_speed --qp --robots two_link ur5 --horizons 20 80  # benchmarks.qp_speed
    python -m benchmarks.solver_speed --overhead    # benchmarks.trigger_overhead: plan analysis, cost check

Targets (printed with PASS/FAIL; the warm medians are those of `sqp`, judged on the solver's own time,
the wall time shown beside): two_link warm median <= 1 ms, UR5 and Panda <= 10 ms; the first build of
the Panda solver peaks under 2 GB; a built 2-link solver holds under 100 MB; on the 2-link closed loop at
least 10x faster than do-mpc (warm median wall time of `solve()` against `make_step`) with a closed-loop
cost within 1 %. Writes `solver_speed.json` and `solver_speed.md` into `--out`.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.checks import output_dir

ROBOTS = ("two_link", "ur5", "panda")
#: Benchmark backend name -> `RobustNMPC` settings.
BACKENDS: dict[str, dict[str, Any]] = {
    "sqp": {"backend": "sqp", "compile": True},
    "sqp_interpreted": {"backend": "sqp", "compile": False},
    "ipopt": {"backend": "ipopt"},
}
HORIZON = 20
DT = 0.05
CONVERGED = 1e-3
#: Closed-loop steps of `--quick`: the 2-link arm comes within `CONVERGED` of its goal after about 56.
QUICK_STEPS = 80
#: Warm median targets of `sqp` (seconds, the solver's own time).
WARM_TARGETS = {"two_link": 1e-3, "ur5": 10e-3, "panda": 10e-3}
PANDA_PEAK_TARGET_MB = 2048.0
TWO_LINK_HELD_TARGET_MB = 100.0
SPEEDUP_TARGET = 10.0
COST_TARGET_PCT = 1.0
_MARKER = "SOLVER_SPEED_RESULT "
_ROOT = Path(__file__).resolve().parents[1]


# -- measurements, run in child processes ---------------------------------------------------------------
def _rss_mb() -> float:
    """Resident memory of this process (MB), from `/proc/self/status`."""
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


def _peaks_mb() -> dict[str, float]:
    """Peak RSS (MB) of this process and of its largest waited-for descendant (Linux: KB units)."""
    import resource

    return {
        "peak_self_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_children_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


def _tree_rss_mb() -> float:
    """Resident memory (MB) of this process plus all its descendants (the C compiler's processes), now."""
    me, parents, pages = os.getpid(), {}, {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        parents[int(entry)], pages[int(entry)] = int(fields[1]), int(fields[21])  # ppid, rss
    total, frontier = pages.get(me, 0), [me]
    while frontier:
        children = [pid for pid, ppid in parents.items() if ppid in frontier]
        total += sum(pages[pid] for pid in children)
        frontier = children
    return total * os.sysconf("SC_PAGE_SIZE") / 2**20


class _TreeMemorySampler:
    """Samples `_tree_rss_mb` in a thread every `period` seconds; `peak_mb` is the largest sample."""

    def __init__(self, period: float = 0.01) -> None:
        self.period = period
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, _tree_rss_mb())
            self._stop.wait(self.period)

    def __enter__(self) -> _TreeMemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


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
    rss_before = _rss_mb()
    sampler = _TreeMemorySampler() if not spec["loop"] else contextlib.nullcontext()
    with sampler:  # the first build only: the cached build's timing stays undisturbed
        start = time.perf_counter()
        mpc = RobustNMPC(robot, horizon=HORIZON, dt=DT, seed=spec.get("seed", 0), **BACKENDS[spec["backend"]])
        construct = time.perf_counter() - start
    rss_built = _rss_mb()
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
    result["rss_solved_mb"] = _rss_mb()
    result["held_mb"] = result["rss_solved_mb"] - rss_before
    result.update(_peaks_mb())
    # The sampler misses what lasts under a period, the builder's own peak (`RUSAGE_SELF`) does not.
    result["build_peak_mb"] = max(getattr(sampler, "peak_mb", 0.0), result["peak_self_mb"])
    return result


def _dompc_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """The same closed loop with a do-mpc controller on the same discrete dynamics and cost."""
    import casadi as ca
    import do_mpc

    from etmpc_gym.dynamics import Plant
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    robot = load_robot(spec["robot"])
    reference = RobustNMPC(robot, horizon=HORIZON, dt=DT, compile=False)  # F, Q, R, P and the goal
    cost = reference.cost
    start = time.perf_counter()
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x", shape=(robot.nx, 1))
    u = model.set_variable("_u", "u", shape=(robot.nu, 1))
    model.set_rhs("x", reference.F(x, u))
    model.setup()
    dx = x - ca.DM(cost.x_goal)
    du = u - ca.DM(cost.u_goal)
    controller = do_mpc.controller.MPC(model)
    controller.settings.n_horizon = HORIZON
    controller.settings.t_step = DT
    controller.settings.supress_ipopt_output()
    controller.set_objective(
        mterm=ca.bilin(ca.DM(reference.terminal.P), dx, dx),
        lterm=ca.bilin(ca.DM(cost.Q), dx, dx) + ca.bilin(ca.DM(cost.R), du, du),
    )
    controller.set_rterm(u=0.0)  # its default (no penalty on input changes), said explicitly
    controller.bounds["lower", "_x", "x"] = robot.x_min
    controller.bounds["upper", "_x", "x"] = robot.x_max
    controller.bounds["lower", "_u", "u"] = robot.u_min
    controller.bounds["upper", "_u", "u"] = robot.u_max
    controller.setup()
    timed = _TimedSolver(controller.S)
    controller.S = timed
    controller.x0 = np.array(robot.x_start, dtype=float)
    controller.set_initial_guess()
    setup = time.perf_counter() - start

    def step(x_k: np.ndarray) -> tuple[np.ndarray, float, float, int, bool]:
        begin = time.perf_counter()
        u_k = controller.make_step(x_k.reshape(-1, 1))
        wall = time.perf_counter() - begin
        stats = controller.solver_stats
        return (
            np.asarray(u_k, dtype=float).ravel(),
            wall,
            timed.last,
            int(stats.get("iter_count", 0)),
            bool(stats.get("success", False)),
        )

    return {
        "version": do_mpc.__version__,
        "setup_time": setup,
        "loop": closed_loop(step, Plant(robot.model, DT), robot, cost, spec["steps"]),
    }


class _TimedSolver:
    """Wraps do-mpc's CasADi solver `S` to time each call (its own time, as `Plan.solver_time`)."""

    def __init__(self, solver: Any) -> None:
        self.solver = solver
        self.last = float("nan")

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = self.solver(*args, **kwargs)
        self.last = time.perf_counter() - start
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.solver, name)


def _child() -> None:
    """Entry point of a measuring process: the spec is `sys.argv[1]` (JSON); prints the result."""
    import warnings

    warnings.simplefilter("ignore")  # robust-bound and rterm warnings; not what is measured
    spec = json.loads(sys.argv[1])
    result = _dompc_cell(spec) if spec["kind"] == "dompc" else _build_cell(spec)
    print(_MARKER + json.dumps(result), flush=True)


def _run_child(spec: dict[str, Any], cache: Path, timeout: float = 3600.0) -> dict[str, Any]:
    """Run `_child` with `spec` in a fresh interpreter on the cache folder `cache`."""
    env = dict(os.environ, ETMPC_GYM_CACHE=str(cache))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH", "")) if p)
    code = "from benchmarks.solver_speed import _child; _child()"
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


# -- the benchmark -----------------------------------------------------------------------------------------
def summarize(loop: dict[str, Any]) -> dict[str, Any]:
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


def run_cell(robot: str, backend: str, steps: int, seed: int = 0) -> dict[str, Any]:
    """First build, cached build and closed loop of one robot x backend, each in a process of its own."""
    with tempfile.TemporaryDirectory(prefix="etmpc_solver_speed_") as cache:
        spec = {"kind": "build", "robot": robot, "backend": backend, "steps": steps, "seed": seed}
        first = _run_child({**spec, "loop": False}, Path(cache))
        cached = _run_child({**spec, "loop": True}, Path(cache)) if "error" not in first else first
    cell: dict[str, Any] = {"robot": robot, "backend": backend, "first_build": first, "cached_build": cached}
    if "error" in cached:
        cell["error"] = cached["error"]
        return cell
    cell["cached_build"] = {k: v for k, v in cached.items() if k != "loop"}
    cell["samples"] = cached["loop"]
    cell.update(summarize(cached["loop"]))
    return cell


def run_dompc(steps: int) -> dict[str, Any]:
    """do-mpc's closed loop on the 2-link arm, in a process of its own."""
    with tempfile.TemporaryDirectory(prefix="etmpc_solver_speed_") as cache:
        result = _run_child({"kind": "dompc", "robot": "two_link", "steps": steps}, Path(cache))
    if "error" in result:
        return result
    return {"version": result["version"], "setup_time": result["setup_time"], "samples": result["loop"]} | (
        summarize(result["loop"])
    )


def _verdict(ok: bool | None) -> str:
    return "not run" if ok is None else ("PASS" if ok else "FAIL")


def targets(cells: list[dict[str, Any]], dompc: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Check the targets against the results; a target whose cell did not run is `None` (not run)."""
    found = {(c["robot"], c["backend"]): c for c in cells if "error" not in c}
    out = []
    for robot, limit in WARM_TARGETS.items():
        cell = found.get((robot, "sqp"))
        entry = {"target": f"{robot} sqp warm median <= {1e3 * limit:g} ms", "ok": None, "value": "-"}
        if cell:
            entry["ok"] = cell["warm_solver_median"] <= limit
            entry["ok_wall"] = cell["warm_wall_median"] <= limit
            entry["value"] = (
                f"solver {_ms(cell['warm_solver_median'])} ms, wall {_ms(cell['warm_wall_median'])} ms "
                f"(wall: {_verdict(entry['ok_wall'])})"
            )
        out.append(entry)
    panda = found.get(("panda", "sqp"))
    entry = {"target": f"panda first solver build peak memory < {PANDA_PEAK_TARGET_MB:g} MB", "ok": None}
    entry["value"] = "-"
    if panda:
        first = panda["first_build"]
        entry["ok"] = first["build_peak_mb"] < PANDA_PEAK_TARGET_MB
        entry["value"] = (
            f"{first['build_peak_mb']:.0f} MB at once (rusage bound: builder {first['peak_self_mb']:.0f} "
            f"+ largest child {first['peak_children_mb']:.0f})"
        )
    out.append(entry)
    two_link = found.get(("two_link", "sqp"))
    entry = {"target": f"built two_link sqp solver holds < {TWO_LINK_HELD_TARGET_MB:g} MB", "ok": None}
    entry["value"] = "-"
    if two_link:
        held = max(two_link["first_build"]["held_mb"], two_link["cached_build"]["held_mb"])
        entry["ok"] = held < TWO_LINK_HELD_TARGET_MB
        entry["value"] = (
            f"{held:.1f} MB (first build {two_link['first_build']['held_mb']:.1f}, "
            f"cached {two_link['cached_build']['held_mb']:.1f})"
        )
    out.append(entry)
    entry = {"target": f"two_link >= {SPEEDUP_TARGET:g}x faster than do-mpc", "ok": None, "value": "-"}
    cost_entry = {"target": f"two_link closed-loop cost within {COST_TARGET_PCT:g} % of do-mpc", "ok": None}
    cost_entry["value"] = "-"
    if two_link and dompc and "error" not in dompc:
        entry["ok"] = dompc["speedup_wall"] >= SPEEDUP_TARGET
        entry["value"] = f"{dompc['speedup_wall']:.1f}x wall ({dompc['speedup_solver']:.1f}x solver)"
        cost_entry["ok"] = abs(dompc["cost_diff_pct"]) <= COST_TARGET_PCT
        cost_entry["value"] = f"{dompc['cost_diff_pct']:+.4f} %"
    out += [entry, cost_entry]
    return out


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.3f}"


HEADER = (
    "robot",
    "backend",
    "build first / cached (s)",
    "construct first / cached (s)",
    "cold solver / wall (ms)",
    "warm median solver / wall (ms)",
    "warm p95 solver / wall (ms)",
    "iterations cold / warm mean / max",
    "closed-loop cost",
    "converged (step)",
    "failures",
    "held / first-build peak (MB)",
)


def table_rows(cells: list[dict[str, Any]], dompc: dict[str, Any] | None) -> list[list[str]]:
    """One row of strings per cell (and one for do-mpc), in the order of `HEADER`."""
    rows = []
    for c in cells:
        if "error" in c:
            rows.append([c["robot"], c["backend"], f"error: {c['error'][:60]}", *["-"] * (len(HEADER) - 3)])
            continue
        first, cached = c["first_build"], c["cached_build"]
        backend = c["backend"] + ("" if c["backend"] != "sqp" or first["compiled"] else " (not compiled)")
        rows.append(_loop_row(c["robot"], backend, c))
        rows[-1][2] = f"{first['build_time']:.2f} / {cached['build_time']:.2f}"
        rows[-1][3] = f"{first['construct_time']:.2f} / {cached['construct_time']:.2f}"
        rows[-1][-1] = f"{max(first['held_mb'], cached['held_mb']):.1f} / {first['build_peak_mb']:.0f}"
    if dompc and "error" not in dompc:
        rows.append(_loop_row("two_link", f"do-mpc {dompc['version']}", dompc))
        rows[-1][3] = f"{dompc['setup_time']:.2f} (setup)"
    elif dompc:
        rows.append(["two_link", "do-mpc", f"error: {dompc['error'][:60]}", *["-"] * (len(HEADER) - 3)])
    return rows


def _loop_row(robot: str, backend: str, s: dict[str, Any]) -> list[str]:
    return [
        robot,
        backend,
        "-",
        "-",
        f"{_ms(s['cold_solver'])} / {_ms(s['cold_wall'])}",
        f"{_ms(s['warm_solver_median'])} / {_ms(s['warm_wall_median'])}",
        f"{_ms(s['warm_solver_p95'])} / {_ms(s['warm_wall_p95'])}",
        f"{s['cold_iterations']} / {s['warm_iterations_mean']:.2f} / {s['warm_iterations_max']}",
        f"{s['cost']:.6f}",
        f"{'yes' if s['converged'] else 'no'} ({s['steps_to_converge'] or '-'})",
        f"{s['failures']} / {s['steps']}",
        "-",
    ]


def render_text(rows: list[list[str]], checks: list[dict[str, Any]], dompc: dict[str, Any] | None) -> str:
    """The table with aligned columns, the comparison with do-mpc and the targets."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(HEADER)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(HEADER, widths, strict=True))]
    lines += ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]
    lines += ["", *_comparison(dompc), "", "targets:"]
    width = max(len(c["target"]) for c in checks)
    lines += [f"  {_verdict(c['ok']):7s} {c['target'].ljust(width)}  {c['value']}" for c in checks]
    return "\n".join(lines)


def render_markdown(rows: list[list[str]], checks: list[dict[str, Any]], dompc: dict[str, Any] | None) -> str:
    """The same in Markdown."""
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    lines += ["", *_comparison(dompc), "", "| target | result | value |", "|---|---|---|"]
    lines += [f"| {c['target']} | {_verdict(c['ok'])} | {c['value']} |" for c in checks]
    return "\n".join(lines) + "\n"


def _comparison(dompc: dict[str, Any] | None) -> list[str]:
    if not dompc or "error" in dompc or "speedup_wall" not in dompc:
        return ["do-mpc: not run" + (f" ({dompc['error'][:200]})" if dompc and "error" in dompc else "")]
    return [
        f"two_link sqp vs do-mpc {dompc['version']}: warm median {dompc['speedup_wall']:.1f}x faster (wall), "
        f"{dompc['speedup_solver']:.1f}x (solver's own time); p95 {dompc['speedup_wall_p95']:.1f}x (wall); "
        f"closed-loop cost {dompc['cost_ours']:.6f} against {dompc['cost']:.6f} "
        f"({dompc['cost_diff_pct']:+.4f} %)"
    ]


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; print the table and write `solver_speed.json` and `solver_speed.md`."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=ROBOTS)
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=list(BACKENDS))
    parser.add_argument(
        "--steps", type=int, default=None, help=f"closed-loop steps (default 150, {QUICK_STEPS} with --quick)"
    )
    parser.add_argument("--no-dompc", action="store_true", help="skip the do-mpc comparison")
    parser.add_argument("--seed", type=int, default=0, help="seed of the NMPC constants' sampling")
    parser.add_argument("--quick", action="store_true", help=f"two_link, sqp, {QUICK_STEPS} steps")
    parser.add_argument("--out", type=Path, default=Path("results/solver_speed"), help="output folder")
    parser.add_argument(
        "--qp",
        action="store_true",
        help="instead: QP solvers and modes in the same closed loops, interleaved (benchmarks.qp_speed), "
        "nominal and perturbed, per --horizons, and the trigger steps' costs",
    )
    parser.add_argument(
        "--overhead",
        action="store_true",
        help="instead: the trigger's plan analysis and cost check against a warm solve, interleaved "
        "(benchmarks.trigger_overhead), nominal and perturbed",
    )
    parser.add_argument("--horizons", nargs="+", type=int, default=None, help="with --qp (10 20 40 80)")
    parser.add_argument("--repeats", type=int, default=3, help="with --qp: interleaved rounds (>= 3)")
    args = parser.parse_args(argv)
    output_dir(args.out)  # before any work
    if args.qp:
        return _run_qp(args)
    if args.overhead:
        from benchmarks import trigger_overhead as overhead

        if args.quick:
            robots, steps, horizon = (
                overhead.QUICK["robots"],
                overhead.QUICK["steps"],
                overhead.QUICK["horizon"],
            )
        else:
            robots, steps, horizon = args.robots, 150 if args.steps is None else args.steps, 20
        return overhead.run(robots, steps, args.repeats, horizon, args.seed, args.out)
    if args.quick:
        args.robots, args.backends = ["two_link"], ["sqp"]
    if args.steps is None:
        args.steps = QUICK_STEPS if args.quick else 150
    if args.steps < 2:
        parser.error("--steps must be at least 2 (one cold solve and warm ones)")

    start = time.perf_counter()
    cells = []
    for robot in args.robots:
        for backend in args.backends:
            cell = run_cell(robot, backend, args.steps, args.seed)
            cells.append(cell)
            note = cell.get("error") or f"warm median {_ms(cell['warm_solver_median'])} ms (solver)"
            print(f"{robot:10s} {backend:16s} {note}", flush=True)
    dompc: dict[str, Any] | None = None
    wanted = not args.no_dompc and "two_link" in args.robots
    if wanted and importlib.util.find_spec("do_mpc") is None:
        dompc = {"error": "do-mpc is not installed; install the 'compare' extra"}
    elif wanted:
        dompc = run_dompc(args.steps)
        ours = next((c for c in cells if (c["robot"], c["backend"]) == ("two_link", "sqp")), None)
        if "error" not in dompc and ours and "error" not in ours:
            dompc["speedup_wall"] = dompc["warm_wall_median"] / ours["warm_wall_median"]
            dompc["speedup_wall_p95"] = dompc["warm_wall_p95"] / ours["warm_wall_p95"]
            dompc["speedup_solver"] = dompc["warm_solver_median"] / ours["warm_solver_median"]
            dompc["cost_ours"] = ours["cost"]
            dompc["cost_diff_pct"] = 100 * (ours["cost"] - dompc["cost"]) / dompc["cost"]
    checks = targets(cells, dompc)
    rows = table_rows(cells, dompc)
    print(render_text(rows, checks, dompc))

    results = {
        "horizon": HORIZON,
        "dt": DT,
        "steps": args.steps,
        "seconds": time.perf_counter() - start,
        "cells": cells,
        "dompc": dompc,
        "targets": checks,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "solver_speed.json").write_text(json.dumps(results, indent=2))
    (args.out / "solver_speed.md").write_text(render_markdown(rows, checks, dompc))
    with open(args.out / "solver_speed.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(HEADER)
        writer.writerows(rows)
    plot_warm_medians(cells, dompc, args.out / "solver_speed.png")
    print(f"wrote {args.out / 'solver_speed.json'}, solver_speed.md, solver_speed.csv, solver_speed.png")
    return results


def _run_qp(args: argparse.Namespace) -> dict:
    """`--qp`: the interleaved comparison of `benchmarks.qp_speed`; writes `qp_speed.json`."""
    from benchmarks import qp_speed

    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    horizons = tuple(args.horizons or ((HORIZON,) if args.quick else qp_speed.HORIZONS))
    variants = [v for v in qp_speed.VARIANTS if v != "ipopt" or "ipopt" in args.backends]
    steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else 150)
    start = time.perf_counter()
    rows = qp_speed.compare(args.robots, horizons, variants, steps, args.repeats, args.seed)
    trigger = qp_speed.trigger_costs(repeats=args.repeats)
    results = {"steps": steps, "repeats": args.repeats, "rows": rows, "trigger_steps": trigger}
    results["seconds"] = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "qp_speed.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out / 'qp_speed.json'}")
    return results


def plot_warm_medians(cells: list[dict[str, Any]], dompc: dict[str, Any] | None, path: Path) -> None:
    """Bar chart of the warm median solve time (solver's own) per robot and backend, log scale."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the figure needs the 'plots' extra; the tables do not
        return
    bars = [
        (f"{c['robot']} {c['backend']}", 1e3 * c["warm_solver_median"]) for c in cells if "error" not in c
    ]
    if dompc and "warm_solver_median" in dompc:
        bars.append((f"two_link do-mpc {dompc['version']}", 1e3 * dompc["warm_solver_median"]))
    fig, ax = plt.subplots(figsize=(6.4, 0.35 * len(bars) + 1.2))
    ax.barh([b[0] for b in bars], [b[1] for b in bars], color="tab:blue")
    ax.set_xscale("log")
    ax.set_xlabel("warm median solve time (ms, solver's own), N = 20")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
