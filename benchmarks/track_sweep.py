"""The feedback tube over a tracking task's sweep: its robust bound, `max_hold` and moving terminal sets.

    python -m benchmarks.track_sweep                                  # v2's two tracking tasks
    python -m benchmarks.track_sweep --task ur5/track/uniform --option spread=0.25 --option amplitude=0.2

For each task of `etmpc-bench-v2` (its NMPC settings, the tube over the references' sweep that
`ReachTriggerEnv` designs, `etmpc_gym.mpc.tube_goal_set.sweep_region`): the design's robust bound (its
terminal and tube-fit parts), `rho`, the longest hold it covers at the task's bound (`max_hold`), how many
of the sampler's draws the reference guard refused, and over `--seeds` episodes of dual mode the moving
terminal set's level `alpha` and its invariance bound (`etmpc_gym.mpc.tracking`).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from typing import Any

__all__ = ["main", "summarize"]

DEFAULT_TASKS = ("two_link/track/uniform", "ur5/track/uniform")


def summarize(task_name: str, options: dict[str, Any], seeds: int) -> dict[str, Any]:
    """The design and moving-set numbers of one v2 tracking task under extra task `options`."""
    from benchmarks.bench.tasks import make_env
    from benchmarks.bench.versions import TASK_SETS

    taskset = TASK_SETS["etmpc-bench-v2"]
    start = time.perf_counter()
    env = make_env(taskset.task(task_name), taskset, dual_mode=True, **options)
    built = time.perf_counter() - start
    trigger = env.unwrapped
    sampler = trigger.reach_env.sampler
    guard = sampler.admissible
    draws = [0, 0]
    if guard is not None:

        def counted(task: Any) -> bool:
            draws[0] += 1
            accepted = bool(guard(task))
            draws[1] += accepted
            return accepted

        sampler.set_admissible(counted)
    alphas, invariance = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for seed in range(seeds):
            env.reset(seed=seed)
            alphas.append(trigger.moving_terminal.alpha)
            invariance.append(trigger.invariance_bound)
    design = trigger.mpc.design
    env.close()
    return {
        "task": task_name,
        "options": options,
        "tightening": trigger.mpc.tightening_used,
        "robust_bound": design.robust_bound,
        "terminal": design.robust_bound_terminal,
        "fit": design.robust_bound_fit,
        "rho": None if trigger.mpc.ancillary is None else trigger.mpc.ancillary.rho,
        "max_hold": trigger.max_hold,
        "draws": draws[0],
        "refused": draws[0] - draws[1],
        "alpha": (min(alphas), max(alphas)),
        "invariance": (min(invariance), max(invariance)),
        "build_seconds": built,
    }


def _option(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"an option is NAME=VALUE (a JSON value), got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"{key}'s value must be JSON, got {value!r}") from err


def main(argv: list[str] | None = None) -> None:
    """Print one line per task (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.track_sweep", description=__doc__)
    parser.add_argument("--task", nargs="+", default=list(DEFAULT_TASKS), help="v2 tracking task names")
    parser.add_argument("--option", type=_option, action="append", default=[], help="a task option NAME=JSON")
    parser.add_argument("--seeds", type=int, default=5, help="episodes of dual mode (seeds 0..S-1)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    options = dict(args.option)
    for name in args.task:
        r = summarize(name, options, args.seeds)
        rho = "n/a" if r["rho"] is None else f"{r['rho']:.3f}"
        (a_lo, a_hi), (i_lo, i_hi) = r["alpha"], r["invariance"]
        print(
            f"{name} {json.dumps(r['options'])}: {r['tightening']}, robust bound {r['robust_bound']:.3g} "
            f"(terminal {r['terminal']:.3g}; fit {r['fit']:.3g}), rho {rho}, max_hold {r['max_hold']}, "
            f"guard refused {r['refused']} of {r['draws']} draws, alpha {a_lo:.3g}..{a_hi:.3g}, "
            f"invariance bound {i_lo:.3g}..{i_hi:.3g} ({r['build_seconds']:.0f} s to build)",
            flush=True,
        )


if __name__ == "__main__":
    main()
