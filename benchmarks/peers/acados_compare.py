"""acados in the same run as the NMPC: the driver of `benchmarks.peers.acados_peer`.

`etmpc speed --acados-python PATH` (or `ETMPC_ACADOS_PYTHON=PATH`) names the interpreter of a venv with the
`comma-deps-acados` wheel (never etmpc_gym's own: the wheel vendors its CasADi into pip's `casadi` folder).
This module starts the peer there once (`acados_process.AcadosPeer`: a persistent process spoken to over a
pipe, one JSON object a line), exports each robot's OCP to it (`export_problem`: the RK4 map as its SX
algorithm, the weights, the terminal ingredients and the tightened boxes as numbers) and lets it build acados'
SQP and SQP_RTI solvers once. Then, per robot, `repeats` rounds run every variant's closed loop in turn,
interleaved (ours, ours fast, acados SQP, acados SQP_RTI, ours, ...), so that the machine's load hits all
alike:

- `ours`: the NMPC's defaults (`MPCSettings()`: full-step SQP, qrqp), `ours_fast`: its fastest mode
  (`qp_solver="hpipm", real_time_iteration=True`), both `RobustNMPC.for_env` of the robot's torque
  environment with `horizon=20`;
- `acados_sqp`, `acados_rti`: the same OCP in acados (SQP and SQP_RTI, Gauss-Newton, HPIPM with
  `PARTIAL_CONDENSING_HPIPM`);
- the nominal closed loop of `steps` solves from `reset(seed=0)` of the torque environment,
  `x = Plant.nominal_step(x, u_0)`, and a perturbed one (a uniform disturbance of `||w||_inf <= 0.01`
  added to the state after every step, the same sequence for every variant). The driver steps the plant
  for all variants; the peer only solves.

Per variant and loop: the median over the rounds of the warm (all but the first solve) median and p95
of the per-step call's wall time (ours: `Plan.wall_time`; acados: the peer's call that sets `x_0` and
the shifted warm start, solves and reads the plan) and of the solver's own time (`Plan.solver_time`;
acados' `time_tot`), the spread of the warm median over the rounds, its ratio to the counterpart's of
the same round (`acados_sqp` and `ours_fast` against `ours`, `acados_rti` against `ours_fast`; median
and min-max of the per-round ratios), and the closed-loop cost `sum_k L(x_k, u_k) dt` with its
relative difference to the counterpart's.
"""

from __future__ import annotations

import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.peers.acados_process import AcadosPeer
from benchmarks.peers.sx_codec import encode_sx_function

__all__ = [
    "COUNTERPART",
    "ENV_IDS",
    "OURS",
    "PERTURBATION",
    "VARIANTS",
    "compare",
    "export_problem",
    "format_row",
    "run_loop",
    "summarize_rounds",
]

#: The robots' torque environments.
ENV_IDS = {"two_link": "etmpc_gym/TwoLinkArm-v0", "ur5": "etmpc_gym/UR5-v0", "panda": "etmpc_gym/Panda-v0"}
#: Our variants -> `MPCSettings` overrides.
OURS: dict[str, dict[str, Any]] = {
    "ours": {},
    "ours_fast": {"qp_solver": "hpipm", "real_time_iteration": True},
}
#: Every variant in the order of a round; acados' -> the peer's variant.
VARIANTS = ("ours", "ours_fast", "acados_sqp", "acados_rti")
_PEER_VARIANTS = {"acados_sqp": "sqp", "acados_rti": "rti"}
#: What each variant is compared with (ratio of the same round, closed-loop cost).
COUNTERPART = {"ours_fast": "ours", "acados_sqp": "ours", "acados_rti": "ours_fast"}
#: The horizon of every variant (the benchmark's `N`).
HORIZON = 20
#: Bound of the perturbed loop's uniform disturbance (`||w||_inf`), added to the state after each step.
PERTURBATION = 0.01


def export_problem(mpc: Any, x_start: np.ndarray) -> dict[str, Any]:
    """The OCP of a `RobustNMPC` as the peer's `build` takes it (plain JSON data).

    Args:
        mpc: The NMPC (`terminal="set"`, not parametric: the goal is fixed).
        x_start: The closed loop's first state (acados' `x0` at build time; every solve sets its own).

    Returns:
        `f` and `F` (the continuous dynamics' and the RK4 step's SX algorithms, `encode_sx_function`),
        `horizon`, `dt`, `Q`, `R`, `P`, `K`, `alpha_v`, `x_goal`, `u_goal`, `x_start`, `u_min`, `u_max` (the
        terminal controller's clip), the boxes per stage `lbx`, `ubx` (`(N + 1, nx)`, row 0 unused: `x_0` is
        fixed) and `lbu`, `ubu` (`(N, nu)`), as the NMPC writes them into its solvers, and `options` (`tol`,
        `max_iter`).

    Raises:
        ValueError: The NMPC's OCP is not the one the peer builds (another terminal, parametric).
    """
    s = mpc.settings
    if s.terminal != "set" or s.parametric:
        raise ValueError(
            f"the acados peer builds the OCP with the terminal set and a fixed goal: needs terminal='set' "
            f"and parametric=False, got terminal={s.terminal!r}, parametric={s.parametric}"
        )
    bounds, x_index, u_index = mpc._bounds, mpc._x_index, mpc._ocp.u_index
    t, robot = mpc.terminal, mpc.robot
    arrays = {
        "Q": mpc.problem.Q,
        "R": mpc.problem.R,
        "P": t.P,
        "K": t.K,
        "x_goal": mpc.problem.x_goal,
        "u_goal": mpc.problem.u_goal,
        "x_start": x_start,
        "u_min": robot.u_min,
        "u_max": robot.u_max,
        "lbx": bounds["lbx"][x_index],
        "ubx": bounds["ubx"][x_index],
        "lbu": bounds["lbx"][u_index],
        "ubu": bounds["ubx"][u_index],
    }
    problem: dict[str, Any] = {k: np.asarray(v, dtype=float).tolist() for k, v in arrays.items()}
    problem.update(
        f=encode_sx_function(mpc.f),
        F=encode_sx_function(mpc.F),
        horizon=int(s.horizon),
        dt=float(s.dt),
        alpha_v=float(bounds["ubg"][-1]),
        options={"tol": float(s.tol), "max_iter": int(s.max_iter)},
    )
    return problem


def _same_ocp(a: dict[str, Any], b: dict[str, Any]) -> bool:
    keys = ("Q", "R", "P", "K", "x_goal", "u_goal", "lbx", "ubx", "lbu", "ubu", "alpha_v", "horizon", "dt")
    return all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in keys)


def run_loop(
    step: Any,
    reset: Any,
    plant: Any,
    cost: Any,
    x0: np.ndarray,
    dt: float,
    steps: int,
    noise: np.ndarray | None,
) -> dict[str, Any]:
    """One closed loop of `steps` solves from `x0`, cold first; its warm statistics and cost.

    Args:
        step: `x -> (u_0, wall, own, iterations, success, parts)`, `parts` a split of the own time
            (`{}` if none).
        reset: Forgets the controller's warm start.
        plant: The plant (`nominal_step(x, u)`).
        cost: The stage cost `L(x, u)`.
        x0: First state.
        dt: Control period (the cost is `sum_k L(x_k, u_k) dt`).
        steps: Closed-loop steps.
        noise: `(steps, nx)` added to the state after every step; `None` for the nominal loop.
    """
    reset()
    x = np.array(x0, dtype=float)
    wall, own, iterations, parts = [], [], [], []
    total, failures = 0.0, 0
    for k in range(steps):
        u, wall_k, own_k, iterations_k, success, parts_k = step(x)
        parts.append(parts_k)
        wall.append(wall_k)
        own.append(own_k)
        iterations.append(iterations_k)
        failures += not success
        total += float(cost(x, u)) * dt
        x = plant.nominal_step(x, u)
        if noise is not None:
            x = x + noise[k]
    return {
        "wall_median": float(np.median(wall[1:])),
        "wall_p95": float(np.percentile(wall[1:], 95)),
        "own_median": float(np.median(own[1:])),
        "own_p95": float(np.percentile(own[1:], 95)),
        "iterations_mean": float(np.mean(iterations[1:])),
        "cold_wall": float(wall[0]),
        "cost": total,
        "failures": failures,
        "parts_median": {k: float(np.median([p[k] for p in parts[1:]])) for k in parts[-1]},
    }


def summarize_rounds(runs: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One row per variant: medians over the rounds, the spread, the ratios to the counterpart's rounds.

    Args:
        runs: Variant -> its rounds (`run_loop` results, the same number for every variant, interleaved:
            round `i` of every variant ran in the same pass).

    Returns:
        Per variant: `wall_median_ms`, `wall_spread_ms` (min-max of the rounds' warm medians),
        `wall_p95_ms`, `own_median_ms`, `own_p95_ms`, `iterations_mean`, `cost` and `failures` (of the
        first round: the loops are deterministic), and when its counterpart ran: `vs`, `ratio` and
        `ratio_spread` (the per-round ratios of the warm median wall time), `ratio_own` (of the own
        time) and `cost_rel_diff`.
    """
    rows = []
    for variant, rounds in runs.items():
        wall = np.array([r["wall_median"] for r in rounds])
        row: dict[str, Any] = {
            "variant": variant,
            "rounds": len(rounds),
            "wall_median_ms": 1e3 * float(np.median(wall)),
            "wall_spread_ms": [1e3 * float(wall.min()), 1e3 * float(wall.max())],
            "wall_p95_ms": 1e3 * float(np.median([r["wall_p95"] for r in rounds])),
            "own_median_ms": 1e3 * float(np.median([r["own_median"] for r in rounds])),
            "own_p95_ms": 1e3 * float(np.median([r["own_p95"] for r in rounds])),
            "iterations_mean": rounds[0]["iterations_mean"],
            "cost": rounds[0]["cost"],
            "failures": rounds[0]["failures"],
        }
        if rounds[0].get("parts_median"):  # acados' own time split, median over the rounds
            names = rounds[0]["parts_median"]
            row["own_parts_ms"] = {
                k: 1e3 * float(np.median([r["parts_median"][k] for r in rounds])) for k in names
            }
        other = COUNTERPART.get(variant)
        if other in runs:
            ratios = wall / np.array([r["wall_median"] for r in runs[other]])
            own = np.array([r["own_median"] for r in rounds])
            own /= np.array([r["own_median"] for r in runs[other]])
            reference = runs[other][0]["cost"]
            row.update(
                vs=other,
                ratio=float(np.median(ratios)),
                ratio_spread=[float(ratios.min()), float(ratios.max())],
                ratio_own=float(np.median(own)),
                cost_rel_diff=abs(row["cost"] - reference) / abs(reference),
            )
        rows.append(row)
    return rows


def compare(
    python: Path,
    robots: list[str],
    steps: int = 150,
    repeats: int = 3,
    seed: int = 0,
    workdir: Path | None = None,
    progress: Any = print,
    acados_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Our NMPC and acados on the same OCPs and closed loops, interleaved (module docstring).

    Args:
        python: The acados interpreter (`resolve_python`).
        robots: Names of `ENV_IDS`.
        steps: Closed-loop steps.
        repeats: Interleaved rounds (>= 1; 3 or more give a spread worth reading).
        seed: Seed of the perturbation.
        workdir: Folder of acados' generated code; a temporary one by default.
        progress: Called with a line before each build and after each row.
        acados_options: Other options of the peer (`integrator`, `qp_solver`, `qp_solver_cond_N`,
            `hpipm_mode`).

    Returns:
        `versions` (the peer's), `qp_solver`, `hpipm_mode`, `qp_solver_cond_N`, `interface` (acados'
        Python wrapper), `steps`, `repeats`, `build_s` per robot and `rows`: one per robot, loop
        (`nominal`, `perturbed`) and variant (`summarize_rounds`).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    unknown = [r for r in robots if r not in ENV_IDS]
    if unknown:
        raise ValueError(f"unknown robots {unknown}; the acados comparison knows {sorted(ENV_IDS)}")
    with tempfile.TemporaryDirectory(prefix="etmpc_acados_") as scratch:
        folder = Path(workdir) if workdir is not None else Path(scratch)
        with AcadosPeer(python, folder) as peer:
            result: dict[str, Any] = {"versions": peer.versions, "steps": steps, "repeats": repeats}
            result.update(rows=[], build_s={})
            for robot in robots:
                _compare_robot(peer, robot, steps, repeats, seed, result, progress, acados_options or {})
    return result


def _compare_robot(
    peer: AcadosPeer,
    robot: str,
    steps: int,
    repeats: int,
    seed: int,
    result: dict[str, Any],
    progress: Any,
    acados_options: dict[str, Any],
) -> None:
    import gymnasium as gym

    import etmpc_gym  # noqa: F401  (registers the environments)
    from etmpc_gym.errors import GuaranteeWarning
    from etmpc_gym.mpc.nmpc import RobustNMPC

    env = gym.make(ENV_IDS[robot])
    x0 = np.asarray(env.reset(seed=0)[0], dtype=float)
    base = env.unwrapped
    progress(f"acados comparison, {robot}: building ours (default, fast) ...")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        mpcs = {name: RobustNMPC.for_env(env, horizon=HORIZON, **o) for name, o in OURS.items()}
    problem = export_problem(mpcs["ours"], x0)
    problem["options"].update(acados_options)
    if not _same_ocp(problem, export_problem(mpcs["ours_fast"], x0)):
        raise RuntimeError(
            f"{robot}: our default and fast NMPC have different OCPs (bounds, terminal set); need one"
        )
    progress(f"acados comparison, {robot}: building acados' SQP and SQP_RTI (code generation, compiling) ...")
    start = time.perf_counter()
    built = peer.build(robot, problem)
    for key in ("qp_solver", "hpipm_mode", "qp_solver_cond_N", "interface", "integrator"):
        result[key] = built[key]
    result["build_s"][robot] = {"acados": built["build_s"], "acados_total": time.perf_counter() - start}
    result["build_s"][robot].update({name: mpc.build_time for name, mpc in mpcs.items()})
    result["build_s"][robot]["acados_reused"] = built["reused"]
    controllers = {name: _our_controller(mpc) for name, mpc in mpcs.items()}
    controllers.update({v: peer.controller(robot, pv) for v, pv in _PEER_VARIANTS.items()})
    noise = np.random.default_rng(seed).uniform(-PERTURBATION, PERTURBATION, (steps, base.robot.nx))
    cost, plant, dt = mpcs["ours"].cost, base.plant, float(base.dt)
    for loop, w in (("nominal", None), ("perturbed", noise)):
        runs: dict[str, list[dict[str, Any]]] = {v: [] for v in VARIANTS}
        for _ in range(repeats):
            for variant in VARIANTS:
                step, reset = controllers[variant]
                runs[variant].append(run_loop(step, reset, plant, cost, x0, dt, steps, w))
        for row in summarize_rounds(runs):
            row.update(robot=robot, loop=loop)
            result["rows"].append(row)
            progress(format_row(row))


def _our_controller(mpc: Any) -> tuple[Any, Any]:
    def step(x: np.ndarray) -> tuple[np.ndarray, float, float, int, bool, dict[str, float]]:
        plan = mpc.solve(x)
        return plan.u[0], plan.wall_time, plan.solver_time, plan.iterations, plan.success, {}

    return step, mpc.reset


def format_row(row: dict[str, Any]) -> str:
    """One printed line of a row of `compare`."""
    low, high = row["wall_spread_ms"]
    text = (
        f"{row['robot']:9s} {row['loop']:9s} {row['variant']:11s} warm median "
        f"{row['wall_median_ms']:7.3f} ms [{low:.3f}, {high:.3f}] p95 {row['wall_p95_ms']:7.3f} ms, "
        f"own {row['own_median_ms']:7.3f} ms"
    )
    if "vs" in row:
        a, b = row["ratio_spread"]
        text += (
            f"  x{row['ratio']:.2f} of {row['vs']} [{a:.2f}, {b:.2f}] (own x{row['ratio_own']:.2f})"
            f"  cost rel diff {row['cost_rel_diff']:.1e}"
        )
    return text + (f"  failures {row['failures']}" if row["failures"] else "")
