r"""Train a learned trigger (PPO, A2C or DQN) on a trigger environment, or a solve-penalty sweep of them.

Each model is trained by `agents.learned.train` (vectorised workers, `TriggerFeatures`, `VecNormalize`,
TensorBoard logs under `<run>/tb`, checkpoints, the best model by evaluation on held-out seeds) and then
evaluated with `benchmarks.compare` on other held-out seeds (`--test-seeds`), beside the baselines
(`--baselines`, periodic NMPC first): solves per episode and closed-loop cost (without the solve price),
written as `sweep.json` / `sweep.csv` (one row per model), the comparison's `compare.csv` / `compare.md`
and `pareto.png` (the learned front over the baselines).

    python -m benchmarks.train_trigger --env etmpc_gym/TwoLinkArmTrigger-v0 --algo ppo --timesteps 100000 \
        --solve-penalty 0.001 --n-envs 2 --out runs/trigger
    python -m benchmarks.train_trigger --sweep 0.001 0.003 0.01 0.03 --out runs/trigger_sweep
    python -m benchmarks.train_trigger --hold feedback --dual-mode --out runs/trigger_fb_dual

On a self-triggered id (`...SelfTrigger-v0`, `Discrete(K)`: the hold length) the policy is trained with the
same features and algorithms (`--measurement-penalty` prices each measurement) and evaluated by
`benchmarks.self_trigger` beside self-triggered baselines (`every:K`, `self:...`, `ball:...`): solves and
measurements saved, cost and ultimate-bound ratios against periodic NMPC (`every:1`), with the feedback
tube by default (`--tightening`).

    python -m benchmarks.train_trigger --env etmpc_gym/TwoLinkArmSelfTrigger-v0 --algo dqn --timesteps 20000

The evaluation runs the scenario of the comparison (`ManipulatorTrigger-v0` with the environment's robot,
the disturbance and horizon given here, episodes of `--steps`); the training environment takes the same
disturbance, horizon and episode length.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import gymnasium as gym

import etmpc_gym  # noqa: F401  (registers the environments)
from benchmarks import compare
from benchmarks.checks import backend_available, explicit_options, output_dir, require_rl
from benchmarks.sweep import EXECUTORS, run_sweep, write_atomic
from benchmarks.train_cells import sweep_cells, train_cell, trained_agent_spec
from benchmarks.train_checks import (
    check_baselines,
    check_counts,
    check_self_options,
    is_self_triggered,
    training_robot,
)
from benchmarks.train_evaluation import evaluate_self_triggered, evaluate_triggered
from etmpc_gym.trigger.hold import HOLD_MODES

# The keys of `agents.learned.ALGORITHMS`, here so that `--help` works without the 'rl' extra.
ALGORITHM_NAMES = ("a2c", "dqn", "ppo")

DEFAULT_BASELINES = ("periodic:1", "periodic:2", "periodic:4", "et:0.5", "threshold:0.005", "threshold:0.02")
DEFAULT_TEST_SEEDS = tuple(range(100, 110))
#: The baselines of a self-triggered id (`every:1`, periodic NMPC, first).
DEFAULT_SELF_BASELINES = ("every:1", "every:2", "every:3", "self:tube,0.5,0.12", "ball:3,0.9")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Train (a sweep of) learned triggers, evaluate them, write the results."""
    parser = argparse.ArgumentParser(
        prog="etmpc train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="etmpc_gym/TwoLinkArmTrigger-v0", help="a trigger environment id")
    parser.add_argument("--robot", default=None, help="robot name (default: the id's registered robot)")
    parser.add_argument("--algo", choices=ALGORITHM_NAMES, default="ppo")
    parser.add_argument(
        "--timesteps", type=int, default=100_000, help="training steps per model (default 100000)"
    )
    parser.add_argument(
        "--solve-penalty", type=float, default=0.001, help="reward price of a solve (default 1e-3)"
    )
    parser.add_argument("--sweep", type=float, nargs="+", default=None, help="solve penalties to train")
    parser.add_argument(
        "--n-envs",
        type=int,
        default=None,
        help="training environments per model, one forward pass of the policy for all (default: 8 for "
        "ppo, 2 for a2c and dqn)",
    )
    parser.add_argument(
        "--n-workers",
        type=int,
        default=None,
        help="shares of a model's environments stepped side by side, the first by the training process "
        "itself, the others by worker processes (default: one per CPU, at most --n-envs; does not change "
        "the model); with --vec-env native the native batches, one per process (default 1; more change "
        "the episodes drawn)",
    )
    parser.add_argument(
        "--vec-env",
        choices=("auto", "subproc", "dummy", "native"),
        default="auto",
        help="how the training environments step: 'native' is the id's native vector environment (the "
        "batch as arrays; --n-workers batches in as many processes); 'auto' (default) worker processes "
        "when --n-envs > 1",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--disturbance", default="uniform:0.01", help="NAME:BOUND (or none)")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode")
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument(
        "--hold", choices=HOLD_MODES, default="open_loop", help="what a hold applies (training and test)"
    )
    parser.add_argument("--dual-mode", action="store_true", help="the local controller inside Phi")
    parser.add_argument(
        "--measurement-penalty",
        type=float,
        default=None,
        help="self-triggered ids: reward price of a measurement (default: the environment's, 0.01)",
    )
    parser.add_argument(
        "--tightening",
        default=None,
        help="the NMPC's tightening, in training and evaluation (default: the environment's own, 'auto': the "
        "feedback tube where it designs and covers the disturbance, else 'lipschitz'; 'feedback' on a "
        "self-triggered id)",
    )
    parser.add_argument("--eval-freq", type=int, default=10_000, help="evaluate every this many steps")
    parser.add_argument("--eval-episodes", type=int, default=4)
    parser.add_argument(
        "--eval-envs",
        type=int,
        default=None,
        help="evaluation episodes side by side (<= --eval-episodes; default: up to 4)",
    )
    parser.add_argument("--eval-seed", type=int, default=10_000, help="seed of the model selection")
    parser.add_argument("--checkpoint-freq", type=int, default=50_000)
    parser.add_argument("--no-normalize", action="store_true", help="no VecNormalize")
    parser.add_argument("--no-ratios", action="store_true", help="zero the rules' ratios in the features")
    parser.add_argument("--no-progress-bar", action="store_true")
    parser.add_argument(
        "--baselines",
        nargs="+",
        default=None,
        help=f"agent specs (default {' '.join(DEFAULT_BASELINES)}; on a self-triggered id "
        f"{' '.join(DEFAULT_SELF_BASELINES)})",
    )
    parser.add_argument("--test-seeds", type=int, nargs="+", default=list(DEFAULT_TEST_SEEDS))
    parser.add_argument("--no-eval", action="store_true", help="train only")
    parser.add_argument("--verbose", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/trigger"))
    parser.add_argument("--quick", action="store_true", help="256 steps, 2 environments, 40-step episodes")
    parser.add_argument(
        "--backend", choices=EXECUTORS, default="process", help="where the sweep's models train"
    )
    parser.add_argument("--workers", type=int, default=None, help="models trained at once")
    parser.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray)")
    args = parser.parse_args(argv)

    compare.parse_disturbance(args.disturbance)  # fails early, with the valid choices
    gym.spec(args.env)  # an unknown id fails here (gymnasium names the close matches)
    robot, robot_kwarg = training_robot(args.env, args.robot)
    require_rl("etmpc train")
    backend_available(args.backend)
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    self_triggered = is_self_triggered(args.env)
    if args.baselines is None:
        args.baselines = list(DEFAULT_SELF_BASELINES if self_triggered else DEFAULT_BASELINES)
    check_self_options(args, self_triggered)
    check_baselines(args.baselines, self_triggered, args.horizon)
    output_dir(args.out)
    penalties = args.sweep if args.sweep else [args.solve_penalty]
    for penalty in penalties:
        if not (math.isfinite(penalty) and penalty >= 0):
            raise ValueError(f"--solve-penalty and --sweep must be finite and >= 0, got {penalty}")
    if args.quick:
        # 2 environments: the quick run takes the vectorised path of a sweep's cell, as a full run does.
        # It sets only what was not given: an explicit value wins.
        given = explicit_options(parser, argv)
        quick = {
            "timesteps": 256,
            "n_envs": 2,
            "steps": 40,
            "eval_freq": 128,
            "eval_episodes": 1,
            "eval_envs": 1,
            "checkpoint_freq": 256,
            "test_seeds": args.test_seeds[:1],
            "baselines": ["every:1", "every:2"] if self_triggered else ["periodic:1", "et:0.5"],
        }
        for name, value in quick.items():
            if name not in given:
                setattr(args, name, value)
    if args.n_envs is None:
        from agents.learned.config import DEFAULT_N_ENVS  # the rl extra is there (require_rl)

        args.n_envs = DEFAULT_N_ENVS[args.algo]
    check_counts(parser, args)
    args.out.mkdir(parents=True, exist_ok=True)
    cells = sweep_cells(args, robot_kwarg, penalties)
    # One worker per model, each with its own training workers: keep within the CPU count.
    cpus = os.cpu_count() or 1
    if args.vec_env == "dummy":  # every environment in the training process
        env_workers = 1
    elif args.vec_env == "native":  # one native batch per process, one by default
        env_workers = args.n_workers or 1
    else:
        env_workers = args.n_workers or min(args.n_envs, cpus)
    workers = args.workers or max(1, cpus // env_workers)
    backend = "serial" if len(cells) == 1 and args.backend == "process" else args.backend
    records = run_sweep(
        cells,
        train_cell,
        args.out / "training",  # the evaluation's comparison keeps its own cells under args.out
        backend=backend,
        workers=workers,
        address=args.address,
        description="train",
    )
    failed = [r for r in records if r["status"] != "ok"]
    for record in failed:
        last = record["error"].strip().splitlines()[-1]
        print(f"training with solve penalty {record['cell']['solve_penalty']:g} FAILED: {last}")
    trained = [r["result"] for r in records if r["status"] == "ok"]
    if not trained:
        raise ValueError(f"every training run failed; see the records under {args.out / 'training'}")
    models = [Path(t["model"]) for t in trained]
    from agents.learned.timing import TrainTiming

    options = "+".join([args.hold, *(["dual"] if args.dual_mode else [])])
    for t, record in zip(trained, (r for r in records if r["status"] == "ok"), strict=True):
        # a self-triggered model's spec takes no hold options: its holds are open loop
        t["agent"] = (
            f"learned:{Path(record['cell']['run'])}"
            if self_triggered
            else trained_agent_spec(record["cell"]["run"], options)
        )
        print(
            f"solve penalty {t['solve_penalty']:g}: {t['timesteps']} steps in "
            f"{t['train_wall_time_s']:.0f} s, best eval reward {t['best_eval_reward']:.4f} -> {t['model']}"
        )
        phases = {f.name: t[f"train_{f.name}_s"] for f in dataclasses.fields(TrainTiming)}
        print(f"  time: {TrainTiming(**phases).summary()}")
        print(f"  the agent: {t['agent']}  (etmpc bench --agent {t['agent']}, etmpc compare --agents ...)")
    if args.no_eval:
        write_atomic(args.out / "sweep.json", json.dumps({"models": trained}, indent=2))
        return {"models": trained}
    if self_triggered:
        return evaluate_self_triggered(args, robot, trained, models)
    return evaluate_triggered(args, robot, trained, models, options)


if __name__ == "__main__":
    main()
