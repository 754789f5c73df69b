"""The feedback tube designed over a reaching task's goal set: design, bounds, failed solves, episode time.

For each robot, build the reach trigger environment with `MPCSettings(tightening="feedback")` and the
tube's regions made over the task sampler's own box (`feedback_goal_region=goal_region(sampler)`), the
sampler restricted to the goals the design's guarantee covers (`goal_guard`), and run `--seeds` episodes of
`--steps` steps under the task's uniform disturbance with two triggers: periodic (a solve every step) and
the prediction-error threshold (`agents.ThresholdTrigger`, which holds). It prints the design's time, its
regions, robust bound and longest hold, and per trigger the failed solves, the solves, the constraint
violations, the final distance and the seconds per episode. `--single-goal` builds the design about the
robot's own goal instead (the regions before the goal set), for comparison.

    python -m benchmarks.tube_goal_set --robots two_link ur5 --seeds 10 --steps 100
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from typing import Any

import numpy as np

from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings


def build(
    robot: str, gamma: float, horizon: int, single_goal: bool, margin: float | None, task_args: dict
) -> tuple[Any, float]:
    """The reach trigger environment with the goal-set tube, and the seconds its construction took."""
    from etmpc_gym.envs.reach import ReachEnv
    from etmpc_gym.mpc.tube_goal_set import goal_guard, goal_region
    from etmpc_gym.trigger.reach import ReachTriggerEnv

    start = time.perf_counter()
    task = ReachEnv(robot, disturbance="uniform", disturbance_bound=gamma, goal_period=2.0, **task_args)
    region = None if single_goal else goal_region(task.sampler)
    settings = MPCSettings(
        tightening="feedback",
        horizon=horizon,
        disturbance_bound=gamma,
        feedback_goal_region=region,
        feedback_position_margin=margin,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = ReachTriggerEnv(env=task, mpc_settings=settings)
    if not single_goal:
        task.sampler.set_admissible(goal_guard(env.mpc))
    return env, time.perf_counter() - start


def run(env: Any, trigger: str, seeds: int, steps: int) -> dict[str, float]:
    """Failed solves, solves, violations, mean final distance and seconds per episode of one trigger."""
    from agents import ThresholdTrigger

    agent = ThresholdTrigger(env, 0.01) if trigger == "threshold" else None
    failed = solves = violations = 0
    distances, times = [], []
    for seed in range(seeds):
        start = time.perf_counter()
        obs, info = env.reset(seed=seed)
        for _ in range(steps):
            action = 1 if agent is None else int(agent.decide(obs))
            obs, _, terminated, truncated, info = env.step(action)
            failed += bool(info["solve_failed"])
            solves += bool(info["solved"])
            violations += info["constraint_violation"] > 0
            if terminated or truncated:
                break
        times.append(time.perf_counter() - start)
        distances.append(float(info["distance"]))
    return {
        "failed": failed,
        "solves": solves,
        "violations": violations,
        "final_distance": float(np.mean(distances)),
        "s_per_episode": float(np.median(times)),
    }


def main(argv: list[str] | None = None) -> None:
    """Print the measurements (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=["two_link", "ur5"])
    parser.add_argument("--gamma", type=float, default=0.01)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--triggers", nargs="+", default=["periodic", "threshold"])
    parser.add_argument("--single-goal", action="store_true", help="the regions about the robot's own goal")
    parser.add_argument(
        "--position-margin", type=float, default=None, help="pin X_R's margin (inf: all of X)"
    )
    parser.add_argument("--spread", type=float, default=0.8, help="the task's workspace half-width (rad)")
    parser.add_argument("--reach", type=float, default=0.8, help="the task's goal distance (rad)")
    args = parser.parse_args(argv)
    task_args = {"spread": args.spread, "reach": args.reach}
    for robot in args.robots:
        env, seconds = build(
            robot, args.gamma, args.horizon, args.single_goal, args.position_margin, task_args
        )
        mpc, anc = env.mpc, env.mpc.ancillary
        print(
            f"{robot}: built in {seconds:.1f} s, robust bound {mpc.robust_bound:.4g} (terminal "
            f"{mpc.robust_bound_terminal:.4g}, fit {mpc.robust_bound_fit:.4g}), rho {anc.rho:.4g}, "
            f"omega {anc.omega:g}, max_hold {env.max_hold}"
        )
        print(f"  X_R {np.round(anc.x_lo, 2).tolist()} .. {np.round(anc.x_hi, 2).tolist()}")
        print(f"  U_R {np.round(anc.u_lo, 1).tolist()} .. {np.round(anc.u_hi, 1).tolist()}")
        for trigger in args.triggers:
            result = run(env, trigger, args.seeds, args.steps)
            cells = ", ".join(
                f"{k} {v:.4g}" if isinstance(v, float) and not math.isnan(v) else f"{k} {v}"
                for k, v in result.items()
            )
            print(f"  {trigger}: {args.seeds} seeds x {args.steps} steps: {cells}", flush=True)
        print(f"  (spread {args.spread:g}, reach {args.reach:g}, goal every 2 s)", flush=True)


if __name__ == "__main__":
    main()
