"""Monte Carlo check of the feedback tube (`MPCSettings(tightening="feedback")`, the library's own design).

For each robot: build the robust NMPC with the self-designing feedback tube for the design disturbance
`gamma` (`--gamma`, default 0.01, the benchmark's bound), print the contraction rate and the bound, the
nominal (undisturbed) closed-loop cost of periodic NMPC against the default (Lipschitz) controller from the
same start, then run disturbed episodes of the trigger environment at `gamma` (uniform in the ball and
sinusoidal, on the joint velocities) with a solve every `period` steps (the holds in between apply the plan
plus the ancillary feedback), and count violations of X and U and failed solves. A U violation is an input
`u*(m) + K_m (x - xhat_m)` of the feedback outside U before the environment clips it (clipping would hide
it), or a plan input outside U. A robot whose tube does not design (the search raises) is reported as such.

The episodes run in chunks through the sweep machinery (`benchmarks.sweep`: worker processes, one result
file per chunk under `--out`, a rerun skips the finished chunks).

    python -m benchmarks.robust_check --robots two_link ur5 --episodes 200
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.falsify_cells import commanded_input, step_input
from benchmarks.sweep import EXECUTORS, run_sweep
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot
from etmpc_gym.trigger.env import TriggerEnv

#: The design disturbance of the check unless `--gamma` says otherwise: the benchmark's bound.
GAMMA = 0.01
#: The disturbances of the Monte Carlo runs.
KINDS = ("uniform", "sinusoidal")
# Tolerance of the U check (the solver meets its bounds to about its tolerance).
_U_TOL = 1e-6


def settings_for(robot: str | None = None) -> MPCSettings:
    """The feedback-tube settings: the library's self-designing tube, the same for every robot.

    `robot` is accepted for the callers that name it; nothing is tuned per robot.
    """
    del robot
    return MPCSettings(tightening="feedback")


def design_report(robot: str, gamma: float = GAMMA) -> dict[str, Any]:
    """The design's numbers: rate, bounds, `U_R`, build time; `{"error": ...}` if there is no design.

    Args:
        robot: Robot name or URDF path.
        gamma: Design disturbance.
    """
    start = time.perf_counter()
    try:
        mpc = RobustNMPC(load_robot(robot), settings_for(robot), disturbance_bound=gamma)
    except ValueError as err:  # no contraction over the region: no tube for this robot
        return {"robot": robot, "gamma": gamma, "error": str(err)}
    anc = mpc.ancillary
    return {
        "robot": robot,
        "gamma": gamma,
        "rho": anc.rho,
        "rho_sampled": anc.rho_sampled,
        "certificate": anc.certificate,
        "robust_bound": mpc.robust_bound,
        "robust_bound_terminal": mpc.robust_bound_terminal,
        "robust_bound_fit": mpc.robust_bound_fit,
        "u_lo": anc.u_lo.tolist(),
        "u_hi": anc.u_hi.tolist(),
        "build_seconds": time.perf_counter() - start,
    }


def nominal_cost(robot: str, settings: MPCSettings | None, gamma: float, steps: int) -> float:
    """Closed-loop cost `sum L(x_k, u_k)` of periodic NMPC from the start, undisturbed (design: `gamma`)."""
    mpc = RobustNMPC(load_robot(robot), settings, disturbance_bound=gamma)
    x = mpc.robot.x_start.copy()
    total = 0.0
    for _ in range(steps):
        u = mpc.solve(x).u[0]
        total += mpc.cost(x, u)
        x = np.asarray(mpc.F(x, u)).ravel()
    return total


def episodes(cell: dict[str, Any]) -> dict[str, Any]:
    """Disturbed episodes of one chunk (a sweep cell): violations of X and U, failed solves.

    Args:
        cell: `robot`, `kind` (a `KINDS` entry), `gamma`, `seeds` (`[first, stop)`), `steps`, `period`.

    Returns:
        Counts over the chunk: `episodes`, `steps`, `x_violations` and `u_violations` (steps),
        `episodes_violating`, `failed` (solves), `solves`, `held` (feedback holds checked), the largest
        `||x - xhat||` and the largest excess of an input over U (`worst_u_excess`, <= 0 inside).
    """
    robot, gamma = cell["robot"], float(cell["gamma"])
    env = TriggerEnv(
        robot,
        mpc_settings=settings_for(robot),
        disturbance=cell["kind"],
        disturbance_bound=gamma,
        report_timing=False,
    )
    u_min, u_max = env.torque_env.robot.u_min, env.torque_env.robot.u_max
    names = ("episodes", "steps", "x_violations", "u_violations", "failed", "solves", "held")
    totals = dict.fromkeys(names, 0)
    totals |= {"episodes_violating": 0, "worst_e": 0.0, "worst_u_excess": -np.inf}
    for seed in range(*cell["seeds"]):
        env.reset(seed=seed)
        violated = False
        for k in range(cell["steps"]):
            action = 1 if k % cell["period"] == 0 else 0
            commanded = commanded_input(env, bool(action))
            _, _, terminated, truncated, info = env.step(action)
            _, excess = step_input(commanded, info["applied_input"], u_min, u_max)
            totals["worst_u_excess"] = max(totals["worst_u_excess"], excess)
            x_bad, u_bad = info["constraint_violation"] > 0, excess > _U_TOL
            totals["x_violations"] += x_bad
            totals["u_violations"] += u_bad
            violated |= x_bad or u_bad
            totals["failed"] += info["solve_failed"]
            totals["solves"] += info["solved"]
            totals["held"] += commanded is not None
            totals["steps"] += 1
            totals["worst_e"] = max(totals["worst_e"], info["prediction_error"])
            if terminated or truncated:
                break
        totals["episodes"] += 1
        totals["episodes_violating"] += violated
    return totals


def monte_carlo(
    robot: str,
    count: int,
    steps: int,
    period: int,
    out: Path,
    *,
    gamma: float = GAMMA,
    chunk: int = 25,
    backend: str = "process",
    workers: int | None = None,
) -> dict[str, dict[str, Any]]:
    """`count` episodes per disturbance kind at `gamma`, summed per kind."""
    cells = [
        {
            "robot": robot,
            "kind": kind,
            "gamma": gamma,
            "seeds": [first, min(first + chunk, count)],
            "steps": steps,
            "period": period,
        }
        for kind in KINDS
        for first in range(0, count, chunk)
    ]
    records = run_sweep(cells, episodes, out, backend=backend, workers=workers, description=robot)
    errors = [r["error"] for r in records if r["status"] != "ok"]
    if errors:
        raise RuntimeError(f"{len(errors)} Monte Carlo chunks failed; the first: {errors[0]}")
    summary: dict[str, dict[str, Any]] = {}
    for record in records:
        kind, result = record["cell"]["kind"], record["result"]
        total = summary.setdefault(kind, {"gamma": gamma})
        for name, value in result.items():
            if name.startswith("worst"):
                total[name] = max(total.get(name, -np.inf), value)
            else:
                total[name] = total.get(name, 0) + value
    return summary


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the check and print one block per robot; return the numbers."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=["two_link", "ur5"], help="robot names or URDF paths")
    parser.add_argument("--gamma", type=float, default=GAMMA, help=f"design disturbance (default {GAMMA})")
    parser.add_argument("--episodes", type=int, default=200, help="episodes per disturbance kind")
    parser.add_argument("--steps", type=int, default=100, help="steps per episode")
    parser.add_argument("--period", type=int, default=4, help="solve every this many steps")
    parser.add_argument("--nominal-steps", type=int, default=150, help="steps of the nominal cost runs")
    parser.add_argument("--out", type=Path, default=Path("results/robust_check"), help="chunk results")
    parser.add_argument("--backend", choices=EXECUTORS, default="process")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: CPUs)")
    args = parser.parse_args(argv)
    if not (args.gamma >= 0 and np.isfinite(args.gamma)):
        parser.error(f"--gamma must be finite and >= 0, got {args.gamma}")
    for name in ("episodes", "steps", "period", "nominal_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    results: dict[str, Any] = {}
    for robot in args.robots:
        start = time.perf_counter()
        report = design_report(robot, args.gamma)
        results[robot] = report
        if "error" in report:
            print(f"{robot}: no feedback tube at design gamma_d = {report['gamma']:g}: {report['error']}")
            continue
        print(
            f"{robot}: design gamma_d = {report['gamma']:g}, rho = {report['rho']:.4f} (sampled "
            f"{report['rho_sampled']:.4f}, {report['certificate']}), robust-feasibility bound "
            f"{report['robust_bound']:.3g} (terminal "
            f"{report['robust_bound_terminal']:.3g}, tube fit {report['robust_bound_fit']:.3g}); U_R = "
            f"[{np.round(report['u_lo'], 1)}, {np.round(report['u_hi'], 1)}]"
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)  # the default's guarantee is void here
            default = nominal_cost(robot, None, 0.0, args.nominal_steps)
        tube = nominal_cost(robot, settings_for(robot), report["gamma"], args.nominal_steps)
        report["nominal_cost_ratio"] = tube / default
        print(f"  nominal cost: feedback tube {tube:.5g}, default {default:.5g}, ratio {tube / default:.4f}")
        mc = monte_carlo(
            robot,
            args.episodes,
            args.steps,
            args.period,
            args.out / robot,
            gamma=args.gamma,
            backend=args.backend,
            workers=args.workers,
        )
        report["monte_carlo"] = mc
        for kind, r in mc.items():
            print(
                f"  {kind} at {r['gamma']:g}: {r['episodes']} episodes, {r['steps']} steps, {r['solves']} "
                f"solves (every {args.period}): X violations {r['x_violations']}, U violations "
                f"{r['u_violations']} (largest excess {r['worst_u_excess']:.3g}), failed solves "
                f"{r['failed']}, largest ||x - xhat|| {r['worst_e']:.3g}"
            )
        print(f"  [{time.perf_counter() - start:.0f} s]")
    return results


if __name__ == "__main__":
    main()
