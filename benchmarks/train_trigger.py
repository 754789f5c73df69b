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
import csv
import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import gymnasium as gym

import etmpc_gym  # noqa: F401  (registers the environments)
from benchmarks import compare
from benchmarks.checks import agent_spec, backend_available, explicit_options, output_dir, require_rl
from benchmarks.sweep import EXECUTORS, atomic_output, run_sweep, write_atomic
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot
from etmpc_gym.trigger.hold import HOLD_MODES

# The keys of `agents.learned.ALGORITHMS`, here so that `--help` works without the 'rl' extra.
ALGORITHM_NAMES = ("a2c", "dqn", "ppo")

DEFAULT_BASELINES = ("periodic:1", "periodic:2", "periodic:4", "et:0.5", "threshold:0.005", "threshold:0.02")
DEFAULT_TEST_SEEDS = tuple(range(100, 110))
#: The baselines of a self-triggered id (`every:1`, periodic NMPC, first).
DEFAULT_SELF_BASELINES = ("every:1", "every:2", "every:3", "self:tube,0.5,0.12", "ball:3,0.9")


def is_self_triggered(env_id: str) -> bool:
    """Whether `env_id` is a self-triggered environment (one step is one hold of `k` plant steps)."""
    entry = gym.spec(env_id).entry_point
    name = entry if isinstance(entry, str) else f"{entry.__module__}:{entry.__qualname__}"
    return name.rpartition(":")[2] in ("SelfTriggerEnv", "ReachSelfTriggerEnv")


def robot_of(env_id: str) -> str:
    """The robot name of a registered trigger environment id (from its registered arguments)."""
    robot = gym.spec(env_id).kwargs.get("robot")
    if robot is None:
        raise ValueError(f"{env_id} has no registered robot: pass --robot")
    return robot


def training_robot(env_id: str, robot: str | None) -> tuple[str, str | None]:
    """The robot trained (and evaluated) on, and the `robot=` to pass to the environment (if any).

    Raises:
        ValueError: `robot` contradicts the robot registered with `env_id`, or neither names one.
    """
    registered = gym.spec(env_id).kwargs.get("robot")
    if robot is None:
        if registered is None:
            raise ValueError(f"{env_id} has no registered robot: pass --robot (e.g. --robot ur5)")
        return registered, None
    load_robot(robot)  # an unknown robot fails here, with the known names
    if registered is not None and registered != robot:
        raise ValueError(
            f"--robot {robot} contradicts --env {env_id} (robot {registered}): use "
            f"--env etmpc_gym/ManipulatorTrigger-v0 --robot {robot}"
        )
    return robot, (robot if registered is None else None)


def evaluate(
    models: list[Path | str],
    robot: str,
    disturbance: str,
    baselines: list[str],
    seeds: list[int],
    steps: int,
    horizon: int,
    out: Path,
) -> dict[str, Any]:
    """Run the learned models beside the baselines on held-out seeds; write the comparison's outputs."""
    return compare.run_comparison(
        [robot],
        [disturbance],
        baselines,
        seeds,
        steps,
        MPCSettings(horizon=horizon),
        out,
        learned=[str(m) for m in models],
    )


def check_self_options(args: argparse.Namespace, self_triggered: bool) -> None:
    """The options that only one kind of id takes, and the self-triggered defaults.

    Raises:
        ValueError: `--hold feedback` or `--dual-mode` on a self-triggered id (its holds see no
            measurement), `--measurement-penalty` on a trigger id or negative.
    """
    if self_triggered:
        if args.hold != "open_loop" or args.dual_mode:
            raise ValueError(
                f"{args.env} holds the plan open loop, without measuring: --hold feedback and --dual-mode "
                "need the measured state"
            )
        if args.measurement_penalty is None:
            from etmpc_gym.trigger.self_env import DEFAULT_MEASUREMENT_PENALTY

            args.measurement_penalty = DEFAULT_MEASUREMENT_PENALTY
        if not (math.isfinite(args.measurement_penalty) and args.measurement_penalty >= 0):
            raise ValueError(f"--measurement-penalty must be finite and >= 0, got {args.measurement_penalty}")
        if args.tightening is None:
            args.tightening = "feedback"
    elif args.measurement_penalty is not None:
        raise ValueError(
            f"--measurement-penalty prices the measurements of a self-triggered id, not {args.env}"
        )
    if args.tightening is not None:
        from etmpc_gym.mpc.settings import TIGHTENINGS

        if args.tightening not in TIGHTENINGS:
            raise ValueError(f"--tightening must be one of {', '.join(TIGHTENINGS)}, got {args.tightening!r}")


def evaluate_self_triggered(
    args: argparse.Namespace, robot: str, trained: list[dict[str, Any]], models: list[Path]
) -> dict[str, Any]:
    """Evaluate self-triggered models with `benchmarks.self_trigger` beside the baselines; write the sweep."""
    from agents.learned import load_metadata
    from benchmarks import self_trigger

    start = time.perf_counter()
    name, bound = compare.parse_disturbance(args.disturbance)
    task = "reach" if "Reach" in args.env else "fixed"
    scenario = self_trigger.Scenario(
        robot, task, args.steps, bound, args.horizon, args.tightening, disturbance=name
    )
    specs = [f"learned:{Path(model).resolve()}" for model in models]
    rows, _ = self_trigger.benchmark(scenario, [*args.baselines, *specs], args.test_seeds)
    table = {row["agent"]: row for row in rows}
    keys = (
        "solves_saved_pct",
        "measurements_saved_pct",
        "cost_ratio",
        "ultimate_bound_ratio",
        "violations",
    )
    for entry, spec in zip(trained, specs, strict=True):
        entry.update({k: table[spec][k] for k in keys})
        entry["timesteps_of_model"] = load_metadata(Path(spec.partition(":")[2]))["timesteps"]
    result = {
        "env": args.env,
        "algo": args.algo,
        "disturbance": args.disturbance,
        "test_seeds": args.test_seeds,
        "steps": args.steps,
        "models": trained,
        "baselines": {a: r for a, r in table.items() if not a.startswith("learned:")},
        "eval_wall_time_s": time.perf_counter() - start,
    }
    write_atomic(args.out / "sweep.json", json.dumps(result, indent=2))
    write_atomic(args.out / "self_trigger.md", self_trigger.markdown(rows, f"{args.env}, {args.disturbance}"))
    print("\nlearned self-triggers (means over the test seeds, against every:1):")
    print("| solve penalty | solves saved | measurements saved | cost ratio | UB ratio | violations |")
    print("|---|---|---|---|---|---|")
    for t in trained:
        print(
            f"| {t['solve_penalty']:g} | {t['solves_saved_pct']:.1f} % | {t['measurements_saved_pct']:.1f} % "
            f"| {t['cost_ratio']:.4f} | {t['ultimate_bound_ratio']:.2f} | {t['violations']} |"
        )
    print(f"wrote {args.out / 'sweep.json'}, self_trigger.md")
    return result


def trained_agent_spec(run: str | Path, options: str) -> str:
    """The agent spec that names a model `etmpc train` wrote: `learned:RUN@OPTIONS`, RUN its run folder.

    The one name of a trained model that `etmpc train` prints and `etmpc bench --agent` and `etmpc compare
    --agents` accept (the run folder's `best/` model, else its `final/` one).
    """
    return f"learned:{Path(run)}@{options}"


def train_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """Train one model of the sweep (in a worker process: its NMPCs are built there)."""
    from agents.learned import TrainConfig, TriggerFeatures, train

    name, bound = compare.parse_disturbance(cell["disturbance"])
    tightening = {"tightening": cell["tightening"]} if cell.get("tightening") else {}
    env_kwargs = {
        "disturbance": name,
        "disturbance_bound": bound,
        "solve_penalty": cell["solve_penalty"],
        "mpc_settings": MPCSettings(horizon=cell["horizon"], **tightening),
    }
    self_triggered = is_self_triggered(cell["env"])
    if self_triggered:  # holds run open loop; the episode counts plant steps, not decisions
        env_kwargs["measurement_penalty"] = cell["measurement_penalty"]
        env_kwargs["episode_steps"] = cell["steps"]
    else:
        env_kwargs["hold"] = cell["hold"]
        env_kwargs["dual_mode"] = cell["dual_mode"]
    if cell.get("robot"):
        env_kwargs["robot"] = cell["robot"]
    config = TrainConfig(
        env_id=cell["env"],
        env_kwargs=env_kwargs,
        algo=cell["algo"],
        total_timesteps=cell["timesteps"],
        n_envs=cell["n_envs"],
        n_workers=cell.get("n_workers"),
        seed=cell["seed"],
        eval_seed=cell["eval_seed"],
        n_eval_episodes=cell["eval_episodes"],
        n_eval_envs=cell.get("eval_envs"),
        eval_freq=cell["eval_freq"],
        checkpoint_freq=cell["checkpoint_freq"],
        normalize=cell["normalize"],
        features=TriggerFeatures(ratios=cell["ratios"]),
        max_episode_steps=None if self_triggered else cell["steps"],
        progress_bar=cell["progress_bar"],
        verbose=cell["verbose"],
    )
    result = train(config, Path(cell["run"]))
    return {
        "solve_penalty": cell["solve_penalty"],
        "model": str(Path(result.model).resolve()),
        "train_wall_time_s": result.wall_time,
        "timesteps": result.timesteps,
        "best_eval_reward": result.best_mean_reward,
        # where the time went, one column per phase (train_setup_s, train_env_steps_s, ...)
        **{f"train_{phase}_s": seconds for phase, seconds in result.timing.as_dict().items()},
    }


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
        "the model)",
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
        help="the NMPC's tightening (default: the NMPC's, 'lipschitz'; 'feedback' on a self-triggered id)",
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
    for spec in args.baselines:
        if self_triggered:
            from benchmarks import self_trigger

            self_trigger.check_agent(spec)
        else:
            agent_spec(spec, args.horizon)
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
    for flag, value in (
        ("--timesteps", args.timesteps),
        ("--n-envs", args.n_envs),
        ("--steps", args.steps),
        ("--horizon", args.horizon),
        ("--eval-freq", args.eval_freq),
        ("--eval-episodes", args.eval_episodes),
    ):
        if value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")
    if args.checkpoint_freq < 0:
        raise ValueError(f"--checkpoint-freq must be >= 0 (0: none), got {args.checkpoint_freq}")
    seeds = (("--seed", [args.seed]), ("--eval-seed", [args.eval_seed]), ("--test-seeds", args.test_seeds))
    for flag, values in seeds:
        if min(values) < 0:
            raise ValueError(f"{flag} must be >= 0, got {min(values)}")
    if args.eval_envs is not None and not 1 <= args.eval_envs <= args.eval_episodes:
        parser.error(
            f"--eval-envs must be in [1, --eval-episodes = {args.eval_episodes}], got {args.eval_envs}"
        )
    if args.n_workers is not None and not 1 <= args.n_workers <= args.n_envs:
        parser.error(f"--n-workers must be in [1, --n-envs = {args.n_envs}], got {args.n_workers}")
    args.out.mkdir(parents=True, exist_ok=True)
    cells = [
        {
            "env": args.env,
            "robot": robot_kwarg,
            "algo": args.algo,
            "disturbance": args.disturbance,
            "solve_penalty": penalty,
            "horizon": args.horizon,
            "hold": args.hold,
            "dual_mode": args.dual_mode,
            "tightening": args.tightening,
            "measurement_penalty": args.measurement_penalty,
            "timesteps": args.timesteps,
            "n_envs": args.n_envs,
            "n_workers": args.n_workers,
            "seed": args.seed,
            "eval_seed": args.eval_seed,
            "eval_episodes": args.eval_episodes,
            "eval_envs": args.eval_envs,
            "eval_freq": args.eval_freq,
            "checkpoint_freq": args.checkpoint_freq,
            "normalize": not args.no_normalize,
            "ratios": not args.no_ratios,
            "steps": args.steps,
            "progress_bar": not args.no_progress_bar and len(penalties) == 1,
            "verbose": args.verbose,
            "run": str((args.out / f"{args.algo}_p{penalty:g}").resolve()),
        }
        for penalty in penalties
    ]
    # One worker per model, each with its own training workers: keep within the CPU count.
    cpus = os.cpu_count() or 1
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

    from agents.learned import load_metadata

    if self_triggered:
        return evaluate_self_triggered(args, robot, trained, models)
    start = time.perf_counter()
    specs = [f"{Path(model).resolve()}@{options}" for model in models]
    evaluation = evaluate(
        specs, robot, args.disturbance, args.baselines, args.test_seeds, args.steps, args.horizon, args.out
    )
    table = {row["agent"]: row for row in evaluation["table"]}
    for entry, spec in zip(trained, specs, strict=True):
        row = table[f"learned:{spec}"]
        keys = ("solves", "solves_saved_pct", "cost", "cost_ratio", "ultimate_bound", "violations")
        entry.update({k: row[k] for k in keys})
        entry["timesteps_of_model"] = load_metadata(Path(spec.rpartition("@")[0]))["timesteps"]
    baselines = {
        a: {k: v for k, v in r.items() if k not in ("robot", "disturbance")}
        for a, r in table.items()
        if not a.startswith("learned:")
    }
    result = {
        "env": args.env,
        "algo": args.algo,
        "disturbance": args.disturbance,
        "test_seeds": args.test_seeds,
        "steps": args.steps,
        "models": trained,
        "baselines": baselines,
        "eval_wall_time_s": time.perf_counter() - start,
    }
    write_atomic(args.out / "sweep.json", json.dumps(result, indent=2))
    with atomic_output(args.out / "sweep.csv") as partial, open(partial, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(trained[0]))
        writer.writeheader()
        writer.writerows(trained)
    print("\nlearned front (means over the test seeds):")
    print("| solve penalty | solves | saved vs periodic | cost ratio | train wall time |")
    print("|---|---|---|---|---|")
    for t in trained:
        print(
            f"| {t['solve_penalty']:g} | {t['solves']:.1f} | {t['solves_saved_pct']:.1f} % "
            f"| {t['cost_ratio']:.5f} | {t['train_wall_time_s']:.0f} s |"
        )
    print(f"wrote {args.out / 'sweep.json'}, sweep.csv, compare.csv, compare.md, pareto.png")
    return result


if __name__ == "__main__":
    main()
