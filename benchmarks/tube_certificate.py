"""The tube's contraction rate: certified (a proven bound) against falsified (the worst a search found).

For the 2-link arm's self-designed tube (N = 20, dt = 0.05) at each disturbance bound, print the falsified
design (rate, worst found, input spread, robust bound), then try to prove the rate with the branch and
bound of `etmpc_gym.mpc.certify_rate` (the design's rate first, then rates with the contraction margin
shrunk by `MARGIN_STEPS`, each on the tube of its own radius, within the time budget), with the cells
evaluated, the largest value found and the time. Where a rate is proven, the robust-feasibility bound of
the design that uses it; for every target, the bound the design *would* have if that rate were proven
(labelled "if proven": the design is redone with that rate and spreads).

`--scan` prints the enclosure of the rate on the 64 cells at the corners of the region for cell sizes
1/8 .. 1/64 of its width (how small the cells must be where the enclosure is widest). A 1-DoF pendulum
is certified first as a control (the method closing where its cells stay few).

`--order` picks the Taylor models (2, or 3 with the cubic terms kept), `--workers` the processes that
evaluate the cells; `--orders` prints, per target, the share of 32 random cells of 1/4, 1/8 and 1/16 of
the width that close at each order (and their median bound). `--region restricted` designs on the
smaller region of `RESTRICTED` (the shoulder's torque box 0.8 of the searched one, pinned through the
settings) instead of the searched one; `--steps` picks the margin factors tried; `--checkpoint DIR`
keeps each target's branch and bound in DIR, so that the same command resumes a run over its budget.
`--estimate LEVEL SAMPLES` estimates, per target, the cells a full certificate needs: it certifies
`SAMPLES` random sub-boxes of `1/2^LEVEL` of the region's width in every coordinate (each a branch and
bound of its own, `--max-cells` each) and scales the mean count by the `2^(6 LEVEL)` sub-boxes.

`--start-fraction F` designs for the task that starts at `x_goal + F (x_start - x_goal)` (the start
`ManipulatorEnv(start_fraction=F)` gives its robot; the region spans start and goal); `--region halfway`
is the restricted region of the task that starts halfway (`HALFWAY`). `--closed-loop EPISODES` runs
periodic NMPC from that start with the design (`--loop-steps` steps, the `--loop-disturbance` at the
bound) and prints the applied inputs' range, the steps outside `U_R` and `X_R` and the failed solves.

    python -m benchmarks.tube_certificate --gamma 0.005 0.01 0.03 --max-seconds 120 --scan
    python -m benchmarks.tube_certificate --gamma 0.01 --region restricted --order 3 --estimate 2 10 \
        --max-seconds 60
    python -m benchmarks.tube_certificate --gamma 0.01 --region halfway --start-fraction 0.5 --order 3 \
        --steps 0.5 --max-seconds 5700 --max-cells 100000000 --checkpoint certificate-runs
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import time
import warnings
from typing import Any
from unittest import mock

import casadi as ca
import numpy as np

from benchmarks.tube_design import design_for
from etmpc_gym.cost import QuadraticCost
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc import tube
from etmpc_gym.mpc.certify_cell import CellEnclosure
from etmpc_gym.mpc.certify_rate import MARGIN_STEPS, certified_ancillary, certify_rate
from etmpc_gym.mpc.design import constants_cache_key, design_robust
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.robots import Robot, load_robot, start_towards_goal

ROBOT = "two_link"
#: The target for the 2-link arm's certified robust bound (N = 20, dt = 0.05).
TARGET_BOUND = 0.01
#: The restricted region's settings: the shoulder's torque box 0.8 of the searched one (about the goal's
#: gravity torque); the positions, the velocities and the elbow's torques kept (the elbow's velocity and
#: torque margins bound the tube-fit bound; the velocity box is the travel floor), the searched gains
#: and metric.
RESTRICTED = {
    "feedback_position_margin": 0.12,
    "feedback_velocity_fraction": 0.25,
    "feedback_input_fraction": (0.475, 0.1586),
    "feedback_metric": "identity",
    "feedback_omega": 15.0,
}
#: The restricted region of the task that starts halfway (`--start-fraction 0.5`, start `q1 = pi/4`): the
#: searched one's gains, metric, position margin and velocity fraction (0.12, which that search picks), and
#: the shoulder's and elbow's torque boxes 0.3 and 0.12 of `U` about the goal's torques (0.51 and 0.76 of the
#: searched ones); periodic NMPC from that start keeps its inputs in them with no failed solve.
HALFWAY = {
    "feedback_position_margin": 0.12,
    "feedback_velocity_fraction": 0.12,
    "feedback_input_fraction": (0.3, 0.12),
    "feedback_metric": "identity",
    "feedback_omega": 15.0,
}
REGIONS = {"searched": {}, "restricted": RESTRICTED, "halfway": HALFWAY}


def moved_start(robot: Robot, fraction: float) -> Robot:
    """`robot`, or (`fraction < 1`) a copy whose start is `x_goal + fraction (x_start - x_goal)`.

    The start `ManipulatorEnv(start_fraction=fraction)` gives the robot it carries (and so the design's
    regions: they span the start and the goal).

    Raises:
        ValueError: `fraction` is not a number in `(0, 1]`.
    """
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)) or not 0 < fraction <= 1:
        raise ValueError(f"the start fraction must be a number in (0, 1], got {fraction!r}")
    return start_towards_goal(robot, fraction)


def design_with(gamma: float, horizon: int, dt: float, start_fraction: float = 1.0, **settings: Any) -> Any:
    """The robust design (`RobustDesign`) of the 2-link arm's feedback tube with the given settings.

    `start_fraction` moves the arm's start towards its goal (`moved_start`): the design is that of the
    task that starts there.
    """
    robot = moved_start(load_robot(ROBOT), start_fraction)
    if not settings and start_fraction == 1:
        return design_for(ROBOT, gamma, horizon, dt)[0]
    s = MPCSettings(tightening="feedback", horizon=horizon, dt=dt, disturbance_bound=gamma, **settings)
    cost = QuadraticCost.for_robot(robot, s.Q, s.R)
    f = continuous_dynamics(robot.model)
    problem = OCPProblem.for_robot(robot, cost, f, rk4_step(f, dt), dt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        return design_robust(problem, s, robot, constants_cache_key(problem, s, robot.model))


def design_using(
    anc: Any, gamma: float, horizon: int, dt: float, start_fraction: float = 1.0, **settings: Any
) -> Any:
    """The robust design of the 2-link arm with the tube `anc` in place of the searched one."""
    with mock.patch.object(tube, "design_tube", lambda *args, **kwargs: anc):
        return design_with(gamma, horizon, dt, start_fraction, **settings)


def estimate_cover(
    F: ca.Function,
    anc: Any,
    *,
    target: float,
    spread_target: np.ndarray,
    radius: float,
    order: int,
    level: int,
    samples: int,
    max_cells: int,
    max_seconds: float,
    seed: int = 5,
) -> dict[str, Any]:
    """Estimate the cells of a full certificate from certificates of random sub-boxes (module docstring).

    A sub-box that does not close within its budget counts as `inf` (the estimate is then a lower bound
    of nothing: it says the method does not close there within the budget).
    """
    rng = np.random.default_rng(seed)
    lo = np.r_[anc.x_lo, anc.u_lo]
    width = np.r_[anc.x_hi - anc.x_lo, anc.u_hi - anc.u_lo]
    nx, d = anc.x_lo.size, width.size
    size = 0.5**level
    cells, evaluated, seconds, closed = [], 0, 0.0, 0
    for _ in range(samples):
        corner = lo + rng.integers(0, 2**level, d) * size * width
        top = corner + size * width
        sub = dataclasses.replace(anc, x_lo=corner[:nx], x_hi=top[:nx], u_lo=corner[nx:], u_hi=top[nx:])
        cert = certify_rate(
            F,
            sub,
            target=target,
            spread_target=spread_target,
            tube_radius=radius,
            order=order,
            max_cells=max_cells,
            max_seconds=max_seconds,
            batch=64,
        )
        closed += cert.certified
        cells.append(cert.cells if cert.certified else np.inf)
        evaluated += cert.evaluated
        seconds += cert.seconds
    boxes = 2.0 ** (d * level)
    per_cell = seconds / max(evaluated, 1)
    return {
        "closed": closed,
        "samples": samples,
        "cells": float(np.mean(cells)) * boxes,
        "evaluated": evaluated / samples * boxes if closed == samples else math.inf,
        "ms_per_cell": 1e3 * per_cell,
        "median_cells": float(np.median(cells)),
    }


def closed_loop(
    gamma: float,
    horizon: int,
    dt: float,
    start_fraction: float,
    settings: dict[str, Any],
    episodes: int,
    steps: int,
    disturbance: str = "uniform",
) -> dict[str, Any]:
    """Periodic NMPC on the 2-link arm's task from its (moved) start, with the design of `settings`.

    Runs `episodes` episodes (seeds 0, 1, ...) of `steps` steps of the trigger environment
    (`tightening="feedback"`, designed for `gamma`, the `disturbance` of bound `gamma`), solving at
    every step, and collects the applied inputs' range, the steps whose applied input leaves `U_R` (by
    more than 1e-6) or whose state leaves `X_R` (by more than 1e-9), the failed solves and the final
    distance to the goal.
    """
    import gymnasium as gym

    import etmpc_gym  # noqa: F401  (registers the environments)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            "etmpc_gym/ManipulatorTrigger-v0",
            robot=ROBOT,
            disturbance=disturbance,
            disturbance_bound=gamma,
            mpc_settings=MPCSettings(
                tightening="feedback", horizon=horizon, dt=dt, disturbance_bound=gamma, **settings
            ),
            solve_penalty=0.0,
            report_timing=False,
            max_episode_steps=steps,
            start_fraction=start_fraction,
        )
    base = env.unwrapped
    anc = base.mpc.ancillary
    counts = {"steps": 0, "u_r_exits": 0, "x_r_exits": 0, "failed_solves": 0}
    u_low, u_high, final = np.full(anc.u_lo.size, np.inf), np.full(anc.u_lo.size, -np.inf), []
    for seed in range(episodes):
        env.reset(seed=seed)
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(1)
            x, u = base.torque_env.state, np.asarray(info["applied_input"])
            u_low, u_high = np.minimum(u_low, u), np.maximum(u_high, u)
            counts["steps"] += 1
            counts["u_r_exits"] += int(np.any(u < anc.u_lo - 1e-6) or np.any(u > anc.u_hi + 1e-6))
            counts["x_r_exits"] += int(np.any(x < anc.x_lo - 1e-9) or np.any(x > anc.x_hi + 1e-9))
            counts["failed_solves"] += int(bool(info["solve_failed"]))
            if terminated or truncated:
                break
        final.append(float(np.linalg.norm(base.torque_env.state - base.mpc.problem.x_goal)))
    env.close()
    return {**counts, "u_low": u_low, "u_high": u_high, "final": max(final)}


def pendulum_control() -> str:
    """Certify a pendulum's tube (the control): one line with the result."""
    from etmpc_gym.mpc.tube_feedback import design_ancillary

    dt = 0.05
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], u - 9.81 * ca.sin(x[0]) - 0.05 * x[1] ** 3)])
    F = rk4_step(f, dt)
    anc = design_ancillary(
        F, 1, dt, np.array([-1.5, -4.0]), np.array([1.5, 4.0]), -np.array([10.0]), np.array([10.0]),
        np.array([1]), omega=6.0, zeta=1.0, input_fraction=1.0, tube_radius=None, gamma=0.01, samples=200,
    )  # fmt: skip
    certified, cert = certified_ancillary(F, anc, cache=False, max_seconds=120)
    return (
        f"control, pendulum (1 DoF, 3 split coordinates): falsified rho {anc.rho:.4f} (found "
        f"{anc.rho_found:.4f}) -> {certified.certificate} {cert.upper:.4f}, largest value at a centre "
        f"{cert.lower_found:.4f}, spread {np.round(cert.spread_upper, 3)} (falsified "
        f"{np.round(anc.input_spread, 3)}); {cert.cells} cells, {cert.evaluated} evaluated, "
        f"{cert.seconds:.2f} s"
    )


def corner_scan(F: ca.Function, anc: Any, order: int = 2) -> list[str]:
    """The rate's enclosure on the 64 corner cells of the region, for shrinking cell sizes."""
    enclosure = CellEnclosure(F, anc, anc.tube_radius, order=order)
    d = enclosure.dimension
    corners = np.array(list(itertools.product((0.0, 1.0), repeat=d)))
    lines = []
    for size in (1 / 8, 1 / 16, 1 / 32, 1 / 64):
        cl = corners * (1 - size)
        start = time.perf_counter()
        bound, _, value, _ = enclosure(cl, cl + size)
        seconds = (time.perf_counter() - start) / cl.shape[0]
        lines.append(
            f"  corner cells of 1/{round(1 / size)} of the width: bound median {np.median(bound):.4g}, max "
            f"{np.max(bound):.4g} (value at their centres up to {np.max(value):.4f}); {1e3 * seconds:.0f} ms "
            "per cell"
        )
    return lines


def order_scan(F: ca.Function, anc: Any, target: float, radius: float, cells: int = 32) -> list[str]:
    """Share of random cells closing at `target`, and the median bound, per cell size and order."""
    rng = np.random.default_rng(1)
    lines = []
    enclosures = {order: CellEnclosure(F, anc, radius, order=order) for order in (2, 3)}
    for level in (2, 3, 4):
        size = 0.5**level
        cell_lo = rng.uniform(0, 1 - size, (cells, enclosures[2].dimension))
        parts = []
        for order, enclosure in enclosures.items():
            start = time.perf_counter()
            bound = enclosure(cell_lo, cell_lo + size)[0]
            ms = 1e3 * (time.perf_counter() - start) / cells
            parts.append(
                f"order {order}: {100 * np.mean(bound <= target):.0f} % closed, median bound "
                f"{np.median(bound):.4g} ({ms:.0f} ms per cell)"
            )
        lines.append(f"  random cells of 1/{2**level} at the target {target:.4f}: " + "; ".join(parts))
    return lines


def main(argv: list[str] | None = None) -> dict[float, dict[str, Any]]:
    """Print one block per disturbance bound; return the numbers."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--gamma", type=float, nargs="+", default=[0.005, 0.01, 0.03])
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--dt", type=float, default=0.05)
    parser.add_argument("--max-seconds", type=float, default=120.0, help="budget per disturbance bound")
    parser.add_argument("--max-cells", type=int, default=400_000, help="budget of cells per target")
    parser.add_argument("--scan", action="store_true", help="print the corner cells' enclosures")
    parser.add_argument(
        "--orders", action="store_true", help="print random cells' bounds at orders 2 and 3 per target"
    )
    parser.add_argument("--order", type=int, choices=(2, 3), default=3, help="the Taylor models' order")
    parser.add_argument("--workers", type=int, default=1, help="processes evaluating the cells")
    parser.add_argument("--region", choices=sorted(REGIONS), default="searched")
    parser.add_argument(
        "--steps",
        type=float,
        nargs="+",
        default=list(MARGIN_STEPS),
        help="factors of the contraction margin tried as targets (default: MARGIN_STEPS)",
    )
    parser.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="keep each target's branch and bound in DIR (a run over its budget resumes from it)",
    )
    parser.add_argument(
        "--estimate",
        type=int,
        nargs=2,
        metavar=("LEVEL", "SAMPLES"),
        help="estimate each target's cover from SAMPLES sub-boxes of 1/2^LEVEL (no full run)",
    )
    parser.add_argument(
        "--start-fraction",
        type=float,
        default=1.0,
        metavar="F",
        help="design for the task that starts at x_goal + F (x_start - x_goal), F in (0, 1] (default 1)",
    )
    parser.add_argument(
        "--closed-loop",
        type=int,
        default=0,
        metavar="EPISODES",
        help="run periodic NMPC from the task's start with each design (disturbance bound --gamma)",
    )
    parser.add_argument("--loop-steps", type=int, default=150, help="steps per --closed-loop episode")
    parser.add_argument(
        "--loop-disturbance",
        choices=("uniform", "adversarial"),
        default="uniform",
        help="the --closed-loop episodes' disturbance (bound --gamma)",
    )
    args = parser.parse_args(argv)
    if any(g <= 0 for g in args.gamma) or args.horizon < 1 or args.dt <= 0:
        parser.error("--gamma must be > 0, --horizon >= 1 and --dt > 0")
    if args.max_seconds <= 0 or args.max_cells < 1 or args.workers < 1:
        parser.error("--max-seconds must be > 0, --max-cells >= 1 and --workers >= 1")
    if not all(0 < step <= 1 for step in args.steps):
        parser.error("--steps must be factors in (0, 1]")
    if args.estimate is not None and (args.estimate[0] < 0 or args.estimate[1] < 1):
        parser.error("--estimate needs LEVEL >= 0 and SAMPLES >= 1")
    if not 0 < args.start_fraction <= 1:
        parser.error("--start-fraction must be in (0, 1]")
    if args.closed_loop < 0 or args.loop_steps < 1:
        parser.error("--closed-loop must be >= 0 and --loop-steps >= 1")
    fraction = args.start_fraction
    settings = REGIONS[args.region]
    print(pendulum_control(), flush=True)
    F = rk4_step(continuous_dynamics(load_robot(ROBOT).model), args.dt)
    results: dict[float, dict[str, Any]] = {}
    for gamma in args.gamma:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)
            design = design_with(gamma, args.horizon, args.dt, fraction, **settings)
            anc = design.ancillary
            print(
                f"{ROBOT} ({args.region} region, start fraction {fraction:g}, X_R {np.round(anc.x_lo, 3)} .. "
                f"{np.round(anc.x_hi, 3)}, U_R "
                f"{np.round(anc.u_lo, 2)} .. {np.round(anc.u_hi, 2)}) at gamma {gamma:g}: falsified rho "
                f"{anc.rho:.4f} (worst found {anc.rho_found:.4f}, sampled {anc.rho_sampled:.4f}), input "
                f"spread {np.round(anc.input_spread, 3)}, robust bound {design.robust_bound:.4g} (terminal "
                f"{design.robust_bound_terminal:.3g}, tube fit {design.robust_bound_fit:.3g})",
                flush=True,
            )
            row: dict[str, Any] = {
                "x_lo": anc.x_lo,
                "x_hi": anc.x_hi,
                "u_lo": anc.u_lo,
                "u_hi": anc.u_hi,
                "falsified": anc.rho,
                "bound_falsified": design.robust_bound,
                "targets": [],
            }
            if args.closed_loop:
                loop = row["closed_loop"] = closed_loop(
                    gamma,
                    args.horizon,
                    args.dt,
                    fraction,
                    settings,
                    args.closed_loop,
                    args.loop_steps,
                    args.loop_disturbance,
                )
                print(
                    f"  periodic NMPC from the start, {args.closed_loop} x {args.loop_steps} steps ("
                    f"{args.loop_disturbance} {gamma:g}): applied inputs {np.round(loop['u_low'], 2)} .. "
                    f"{np.round(loop['u_high'], 2)}, {loop['u_r_exits']} outside U_R, {loop['x_r_exits']} "
                    f"states outside X_R, {loop['failed_solves']} failed solves, final distance to the goal "
                    f"<= {loop['final']:.3g}",
                    flush=True,
                )
            budget = args.max_seconds / len(args.steps)
            for step in args.steps:
                rho_t = 1.0 - (1.0 - anc.rho) * step
                radius = anc.disturbance_gain * gamma / (1.0 - rho_t)
                what_if = dataclasses.replace(
                    anc,
                    rho=rho_t,
                    input_spread=anc.input_spread * 1.05,
                    tube_radius=radius,
                    certificate="certified",
                )
                bound_if = design_using(
                    what_if, gamma, args.horizon, args.dt, fraction, **settings
                ).robust_bound
                entry: dict[str, Any] = {"target": rho_t, "radius": radius, "bound_if_proven": bound_if}
                if args.orders:
                    for line in order_scan(F, anc, rho_t, radius):
                        print(line, flush=True)
                verdict = "met" if bound_if >= TARGET_BOUND else "missed"
                head = (
                    f"  target {rho_t:.4f} on the tube of radius {radius:.4g}: robust bound if proven "
                    f"{bound_if:.4g} (target {TARGET_BOUND:g}: {verdict})"
                )
                if args.estimate is not None:
                    level, samples = args.estimate
                    est = estimate_cover(
                        F,
                        anc,
                        target=rho_t,
                        spread_target=anc.input_spread * 1.05,
                        radius=radius,
                        order=args.order,
                        level=level,
                        samples=samples,
                        max_cells=args.max_cells,
                        max_seconds=budget,
                    )
                    hours = est["evaluated"] * est["ms_per_cell"] / 3.6e6
                    print(
                        f"{head}; order {args.order}: {est['closed']}/{samples} sub-boxes of 1/{2**level} "
                        f"closed, median {est['median_cells']:.0f} cells each -> a cover of "
                        f"~{est['cells']:.3g} cells, ~{est['evaluated']:.3g} evaluated at "
                        f"{est['ms_per_cell']:.0f} ms each "
                        f"(~{hours:.3g} h on one core)",
                        flush=True,
                    )
                    entry["estimate"] = est
                    row["targets"].append(entry)
                    continue
                # certified_ancillary adds the target to the name: one file per target.
                start = "" if fraction == 1 else f"-start{fraction:g}"
                name = f"{args.region}{start}-gamma{gamma:g}-order{args.order}.npz"
                resume = {"checkpoint": f"{args.checkpoint}/{name}"} if args.checkpoint else {}
                certified, cert = certified_ancillary(
                    F,
                    anc,
                    gamma,
                    margin_steps=(step,),
                    max_seconds=budget,
                    max_cells=args.max_cells,
                    order=args.order,
                    workers=args.workers,
                    **resume,
                )
                status = (
                    f"CERTIFIED {cert.upper:.4f}"
                    if cert.certified
                    else f"not certified ({cert.reason}; largest value at a centre {cert.lower_found:.4f})"
                )
                line = (
                    f"{head}; order {args.order}: {status}; {cert.evaluated} cells evaluated in "
                    f"{cert.seconds:.1f} s"
                )
                if cert.certified:
                    proven = design_using(
                        certified, gamma, args.horizon, args.dt, fraction, **settings
                    ).robust_bound
                    line += f"; with the proven rate {proven:.4g}"
                print(line, flush=True)
                entry.update(
                    certified=cert.certified, upper=cert.upper, evaluated=cert.evaluated, seconds=cert.seconds
                )
                row["targets"].append(entry)
                if cert.certified:
                    break
            if args.scan:
                for line in corner_scan(F, anc, args.order):
                    print(line, flush=True)
                args.scan = False  # the region is the same at every bound: once is enough
        results[gamma] = row
    return results


if __name__ == "__main__":
    main()
