"""The self-designed feedback tube per robot: what the search chose, its rates and its bounds.

For each robot, build the robust design of `MPCSettings(tightening="feedback")` (N = 20, dt = 0.05 by
default) with nothing tuned, and print the searched knobs, the sampled and final contraction rates (and
their gap), the certificate kind, the robust-feasibility bound (terminal; tube fit), the bound after
holds of 4, 8 and N steps, the longest hold covered at the design disturbance, the design's time and the
search stage that gave it (the first, or the extended one it escalates to below the bound). The
design is made in a fresh cache folder (the time is a first build; the OCP's solver is not built), then
loaded again from it (the cached time).

    python -m benchmarks.tube_design --robots two_link ur5 panda z1 ur10 --gamma 0.005

With `--closed-loop EPISODES` each robot's trigger environment (`tightening="feedback"`, designed for
`--gamma`) then runs that many episodes of `--steps` steps under the adversarial disturbance at `--gamma`,
solving at every step, from the goal plus `U(-s, s)` on every coordinate (`--start-noise`; the robot's own
start may lie outside the OCP's feasible set), and counts the steps whose state leaves `X` (by more than
1e-9) or the design region `X_R`, whose applied input leaves `U`, whose plan leaves the gravity-relative
band (when the design has one), and the failed solves.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from typing import Any

import numpy as np

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.design import constants_cache_key, design_robust
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.robots import load_robot

#: The robust-bound targets the issue of the self-designed tube set (N = 20, dt = 0.05).
TARGETS = {"two_link": 0.01, "ur5": 0.005, "panda": 0.003}


def design_for(robot_name: str, gamma: float, horizon: int, dt: float) -> tuple[Any, float]:
    """The robust design (`RobustDesign`) of the feedback tube and the seconds it took."""
    robot = load_robot(robot_name)
    settings = MPCSettings(tightening="feedback", horizon=horizon, dt=dt, disturbance_bound=gamma)
    cost = QuadraticCost.for_robot(robot, settings.Q, settings.R)
    f = continuous_dynamics(robot.model)
    problem = OCPProblem.for_robot(robot, cost, f, rk4_step(f, dt), dt)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        design = design_robust(problem, settings, robot, constants_cache_key(problem, settings, robot.model))
    return design, time.perf_counter() - start


def report(robot: str, gamma: float, horizon: int, dt: float) -> dict[str, Any]:
    """Design twice (first build, then from the cache) and collect the numbers."""
    try:
        design, first = design_for(robot, gamma, horizon, dt)
    except ValueError as err:
        return {"robot": robot, "error": str(err)}
    _, cached = design_for(robot, gamma, horizon, dt)
    anc = design.ancillary
    holds = sorted({m for m in (1, 4, 8, horizon) if m <= horizon})
    return {
        "robot": robot,
        "choice": anc.choice,
        "rho_sampled": anc.rho_sampled,
        "rho_found": anc.rho_found,
        "rho": anc.rho,
        "gap": anc.rate_gap,
        "certificate": anc.certificate,
        "spread_gap": float(np.max(anc.input_spread / anc.input_spread_sampled - 1)),
        "robust_bound": design.robust_bound,
        "terminal": design.robust_bound_terminal,
        "fit": design.robust_bound_fit,
        "holds": {m: design.hold_bound(m) for m in holds},
        "max_hold": design.max_hold(gamma),
        "first_seconds": first,
        "cached_seconds": cached,
    }


def closed_loop(
    robot: str, gamma: float, horizon: int, episodes: int, steps: int, noise: float
) -> dict[str, Any]:
    """The closed-loop counts of `--closed-loop` (module docstring), in the current cache folder."""
    import gymnasium as gym

    import etmpc_gym  # noqa: F401  (registers the environments)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make(
            "etmpc_gym/ManipulatorTrigger-v0",
            robot=robot,
            disturbance="adversarial",
            disturbance_bound=gamma,
            mpc_settings=MPCSettings(horizon=horizon, tightening="feedback"),
            solve_penalty=0.0,
            report_timing=False,
            max_episode_steps=steps,
        )
    base = env.unwrapped
    mpc = base.mpc
    x_min, x_max = mpc.robot.x_min, mpc.robot.x_max
    u_min, u_max = mpc.robot.u_min, mpc.robot.u_max
    anc = mpc.ancillary
    band = getattr(mpc.terminal, "input_band", None)
    counts = {
        "steps": 0,
        "x_violations": 0,
        "x_r_exits": 0,
        "u_violations": 0,
        "band_violations": 0,
        "failed_solves": 0,
    }
    start = time.perf_counter()
    for seed in range(episodes):
        rng = np.random.default_rng(seed)
        x0 = mpc.problem.x_goal + rng.uniform(-noise, noise, mpc.problem.x_goal.size)
        env.reset(seed=seed, options={"state": x0})
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(1)
            x, u = base.torque_env.state, np.asarray(info["applied_input"])
            counts["steps"] += 1
            counts["x_violations"] += int(np.any(x < x_min - 1e-9) or np.any(x > x_max + 1e-9))
            counts["x_r_exits"] += int(np.any(x < anc.x_lo - 1e-9) or np.any(x > anc.x_hi + 1e-9))
            counts["u_violations"] += int(np.any(u < u_min - 1e-6) or np.any(u > u_max + 1e-6))
            counts["failed_solves"] += int(bool(info["solve_failed"]))
            plan = base.plan
            if band is not None and plan is not None and not info["solve_failed"]:
                counts["band_violations"] += int(not band.admits(plan.x, plan.u, 1e-6))
            if terminated or truncated:
                break
    counts["seconds"] = time.perf_counter() - start
    return counts


def main(argv: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Print one block per robot; return the numbers."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=["two_link", "ur5", "panda", "z1", "ur10"])
    parser.add_argument("--gamma", type=float, default=0.005, help="design disturbance bound")
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--dt", type=float, default=0.05)
    parser.add_argument("--closed-loop", type=int, default=0, metavar="EPISODES", help="adversarial episodes")
    parser.add_argument("--steps", type=int, default=40, help="steps per closed-loop episode")
    parser.add_argument(
        "--start-noise", type=float, default=0.01, help="closed-loop start noise about the goal"
    )
    args = parser.parse_args(argv)
    if args.gamma < 0 or args.horizon < 1 or args.dt <= 0:
        parser.error("--gamma must be >= 0, --horizon >= 1 and --dt > 0")
    results = {}
    previous = os.environ.get("ETMPC_GYM_CACHE")
    with tempfile.TemporaryDirectory() as folder:
        os.environ["ETMPC_GYM_CACHE"] = folder
        try:
            for robot in args.robots:
                r = results[robot] = report(robot, args.gamma, args.horizon, args.dt)
                if "error" in r:
                    print(f"{robot}: no design: {r['error']}", flush=True)
                    continue
                target = TARGETS.get(robot)
                verdict = (
                    ""
                    if target is None
                    else f" (target {target:g}: {'met' if r['robust_bound'] >= target else 'MISSED'})"
                )
                choice = ", ".join(
                    f"{k}={v:g}"
                    if isinstance(v, float)
                    else f"{k}=({', '.join(f'{x:.3g}' for x in v)})"
                    if isinstance(v, list | tuple)
                    else f"{k}={v}"
                    for k, v in r["choice"].items()
                    if k not in ("input_fraction", "input_centre", "feedback_spread", "gravity_spread")
                    and v is not None
                )
                fraction = np.round(r["choice"].get("input_fraction", []), 3)
                stage = "extended" if "input_shape" in r["choice"] else "first"
                print(
                    f"{robot}: [{stage} search] {choice}, U_R fraction {fraction}\n"
                    f"  rho sampled {r['rho_sampled']:.4f}, worst found {r['rho_found']:.4f}, used "
                    f"{r['rho']:.4f} (gap {r['gap']:.4f}, {r['certificate']}); input spread +"
                    f"{100 * r['spread_gap']:.1f} % over its samples\n"
                    f"  robust bound {r['robust_bound']:.4g}{verdict} (terminal {r['terminal']:.3g}, tube "
                    f"fit {r['fit']:.3g}); after m-step holds "
                    + ", ".join(f"m={m}: {b:.3g}" for m, b in r["holds"].items())
                    + f"; max_hold({args.gamma:g}) = {r['max_hold']}\n"
                    f"  design {r['first_seconds']:.1f} s first, {r['cached_seconds']:.2f} s cached",
                    flush=True,
                )
                if args.closed_loop > 0:
                    c = r["closed_loop"] = closed_loop(
                        robot, args.gamma, args.horizon, args.closed_loop, args.steps, args.start_noise
                    )
                    print(
                        f"  closed loop ({args.closed_loop} adversarial episodes of {args.steps} steps at "
                        f"{args.gamma:g} from the goal +- {args.start_noise:g}, a solve every step): "
                        + ", ".join(f"{k} {v:.0f}" if k == "seconds" else f"{k} {v}" for k, v in c.items()),
                        flush=True,
                    )
        finally:
            if previous is None:
                os.environ.pop("ETMPC_GYM_CACHE", None)
            else:
                os.environ["ETMPC_GYM_CACHE"] = previous
    return results


if __name__ == "__main__":
    main()
