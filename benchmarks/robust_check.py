"""Monte Carlo check of the feedback tube (`MPCSettings(tightening="feedback")`).

For each robot: build the robust NMPC with the ancillary-feedback tightening for a design disturbance
`gamma`, print the contraction rate and the robust-feasibility bound, then run disturbed episodes of the
trigger environment at that bound's design value (uniform in the ball and sinusoidal, on the joint
velocities) with a solve every `period` steps (the holds in between apply the plan plus the ancillary
feedback), and count violations of X and U and failed solves. Also the nominal (undisturbed) closed-loop
cost of periodic NMPC against the default (Lipschitz) controller on the same start.

    python -m benchmarks.robust_check --robots two_link ur5 --episodes 200
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from etmpc_gym.envs.trigger import TriggerEnv
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot

#: Design per robot: (gamma_d, feedback_input_fraction), N = 20, dt = 0.05.
DESIGNS: dict[str, tuple[float, float | tuple[float, ...]]] = {
    "two_link": (0.01, (1.0, 0.5)),
    "ur5": (0.0045, 0.3),
    "panda": (0.005, 0.3),
}


def settings_for(robot: str) -> MPCSettings:
    """The feedback-tightening settings of `robot` (its `DESIGNS` entry)."""
    _, fraction = DESIGNS[robot]
    return MPCSettings(tightening="feedback", feedback_input_fraction=fraction)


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


def episodes(robot: str, kind: str, gamma: float, count: int, steps: int, period: int) -> dict[str, float]:
    """Disturbed episodes at `gamma`: violations of X and U, failed solves."""
    env = TriggerEnv(
        robot,
        mpc_settings=settings_for(robot),
        disturbance=kind,
        disturbance_bound=gamma,
        report_timing=False,
    )
    robot_model = env.torque_env.robot
    x_violations = u_violations = failed = 0
    worst = 0.0
    for seed in range(count):
        env.reset(seed=seed)
        for k in range(steps):
            _, _, terminated, truncated, info = env.step(1 if k % period == 0 else 0)
            u = info["applied_input"]
            x_violations += info["constraint_violation"] > 0
            u_violations += bool(np.any(u < robot_model.u_min - 1e-9) or np.any(u > robot_model.u_max + 1e-9))
            failed += info["solve_failed"]
            worst = max(worst, info["prediction_error"])
            if terminated or truncated:
                break
    return {"x_violations": x_violations, "u_violations": u_violations, "failed": failed, "worst_e": worst}


def main(argv: list[str] | None = None) -> None:
    """Run the check and print one block per robot."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=["two_link", "ur5"], choices=sorted(DESIGNS))
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--period", type=int, default=4, help="solve every this many steps")
    args = parser.parse_args(argv)
    for robot in args.robots:
        gamma, _ = DESIGNS[robot]
        start = time.perf_counter()
        env = TriggerEnv(
            robot,
            mpc_settings=settings_for(robot),
            disturbance="uniform",
            disturbance_bound=gamma,
            report_timing=False,
        )
        mpc = env.mpc
        anc = mpc.ancillary
        print(
            f"{robot}: design gamma_d = {gamma:g}, rho = {anc.rho:.4f} (sampled {anc.rho_sampled:.4f}), "
            f"robust-feasibility bound {mpc.robust_bound:.3g} (terminal {mpc.robust_bound_terminal:.3g}, "
            f"tube fit {mpc.robust_bound_fit:.3g}); U_R = [{np.round(anc.u_lo, 1)}, {np.round(anc.u_hi, 1)}]"
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)  # today's default: the guarantee is void
            today = nominal_cost(robot, None, 0.0, 150)
        tube = nominal_cost(robot, settings_for(robot), gamma, 150)
        print(
            f"  nominal cost: feedback tube {tube:.5g}, today's default {today:.5g}, ratio {tube / today:.4f}"
        )
        for kind in ("uniform", "sinusoidal"):
            r = episodes(robot, kind, gamma, args.episodes, args.steps, args.period)
            print(
                f"  {kind} at {gamma:g}: {args.episodes} episodes x {args.steps} steps, solve every "
                f"{args.period}: X violations {r['x_violations']}, U violations {r['u_violations']}, "
                f"failed solves {r['failed']}, largest ||x - xhat|| {r['worst_e']:.3g}"
            )
        print(f"  [{time.perf_counter() - start:.0f} s]")


if __name__ == "__main__":
    main()
