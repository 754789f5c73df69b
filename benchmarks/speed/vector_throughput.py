"""`etmpc throughput --vector`: native vector environments against single ones, their hold cost and memory."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from benchmarks.speed.env_runner import REFERENCE, Runner, subprocess_json

__all__ = [
    "SOLVE_RATES",
    "VECTOR_SIZES",
    "VECTOR_TORQUE_IDS",
    "VECTOR_TRIGGER_IDS",
    "id_list",
    "int_list",
    "rate_list",
    "trigger_arguments",
    "vector_main",
    "vector_markdown",
    "vector_memory",
    "vector_rates",
]

VECTOR_SIZES = (1, 8, 64, 256)
#: The registered ids' time limit (`gym.make_vec` and `gym.make` pass it): an episode's steps.
EPISODE_STEPS = 200
SOLVE_RATES = (0.0, 0.1, 0.5, 1.0)
VECTOR_TRIGGER_IDS = ("etmpc_gym/TwoLinkArmTrigger-v0", "etmpc_gym/UR5Trigger-v0")
VECTOR_TORQUE_IDS = ("etmpc_gym/TwoLinkArm-v0", "etmpc_gym/UR5-v0")


def int_list(text: str) -> tuple[int, ...]:
    """`--batch-sizes`: comma-separated integers >= 1."""
    values = tuple(int(v) for v in text.split(","))
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"batch sizes must be integers >= 1, got {text!r}")
    return values


def id_list(text: str) -> tuple[str, ...]:
    """`--ids`: comma-separated registered ids that have a native vector twin (`vector_entry_point`)."""
    import gymnasium as gym

    import etmpc_gym  # noqa: F401  (registers the ids)

    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise argparse.ArgumentTypeError(f"--ids needs at least one id, got {text!r}")
    for value in values:
        spec = gym.registry.get(value)
        if spec is None or spec.vector_entry_point is None:
            raise argparse.ArgumentTypeError(
                f"{value!r} is not a registered id with a native vector environment"
            )
    return values


def rate_list(text: str) -> tuple[float, ...]:
    """`--solve-rates`: comma-separated probabilities in [0, 1]."""
    values = tuple(float(v) for v in text.split(","))
    if not values or not all(0.0 <= v <= 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"solve rates must be in [0, 1], got {text!r}")
    return values


class _VectorRunner:
    """A batch (`num_envs=B`, a native vector environment) or one environment (`num_envs=None`).

    Its actions: random torques, or recompute with probability `rate` (drawn before the clock starts).
    """

    def __init__(
        self,
        env_id: str,
        num_envs: int | None,
        seed: int,
        solve_threads: int = 1,
        trigger_kwargs: dict[str, Any] | None = None,
    ) -> None:
        import gymnasium as gym

        self.trigger = "Trigger" in env_id
        self.num_envs = num_envs
        kwargs = dict(trigger_kwargs or {}) if self.trigger else {}
        if num_envs is None:
            self.env = gym.make(env_id, **kwargs)
            space = self.env.action_space
        else:
            if self.trigger and solve_threads > 1:
                kwargs["solve_threads"] = solve_threads
            self.env = gym.make_vec(
                env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs
            )
            space = self.env.single_action_space
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.space = space
        self.env.reset(seed=seed)

    def _actions(self, steps: int, rate: float) -> np.ndarray:
        width = () if self.num_envs is None else (self.num_envs,)
        if self.trigger:
            return (self.rng.uniform(size=(steps, *width)) < rate).astype(np.int64)
        return self.rng.uniform(self.space.low, self.space.high, size=(steps, *width, *self.space.shape))

    def rate(self, env_steps: int, rate: float, whole_episodes: bool = False) -> float:
        """Environment steps per second (a batch's step counts `B`).

        `whole_episodes`: the clock covers whole episodes from their reset on (their first, cold solves
        included), at least one, as many as `env_steps` fill: a batch's lanes start their episodes
        together, so a short window would measure only their first steps, where the solves take more
        iterations than on average over an episode. Otherwise `env_steps` steps after the first two.
        """
        env, batch = self.env, self.num_envs or 1
        if whole_episodes:
            length = EPISODE_STEPS
            steps = max(round(env_steps / (batch * length)), 1) * length
            actions = self._actions(steps, rate)
            env.reset(seed=self.seed)
        else:
            steps = max(env_steps // batch, 8)
            actions = self._actions(steps, rate)
            env.reset(seed=self.seed)
            for a in actions[:2]:  # the first solves of the episode, off the clock
                env.step(a)
        start = time.perf_counter()
        if self.num_envs is None:
            for a in actions:
                _, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    env.reset()
        else:
            for a in actions:
                env.step(a)
        return steps * batch / (time.perf_counter() - start)

    def hold_cost(self, steps: int) -> float:
        """Median seconds per environment of the steps in which no environment solves (all asked to hold)."""
        env, batch = self.env, self.num_envs or 1
        action = 0 if self.num_envs is None else np.zeros(batch, dtype=np.int64)
        env.reset(seed=self.seed)
        times = []
        for _ in range(steps):
            start = time.perf_counter()
            _, _, terminated, truncated, info = env.step(action)
            elapsed = time.perf_counter() - start
            if not np.any(info["solved"]):
                times.append(elapsed)
            if self.num_envs is None and (terminated or truncated):
                env.reset()
        return float(np.median(times)) / batch


def vector_rates(
    sizes: tuple[int, ...],
    rates: tuple[float, ...],
    steps: int,
    repeats: int,
    seed: int,
    reference: bool,
    ids: tuple[str, ...] = VECTOR_TRIGGER_IDS + VECTOR_TORQUE_IDS,
    solve_threads: int = 1,
    trigger_kwargs: dict[str, Any] | None = None,
    whole_episodes: bool = False,
) -> dict[str, Any]:
    """Steps per second of every (id, B, solve rate) and of the single environments, interleaved rounds.

    `ids`: the environments (trigger ids get every solve rate and a hold-cost row; torque ids one row per
    batch size, with random torques). `solve_threads`: the trigger batches' (`TriggerVectorEnv`).
    `trigger_kwargs`: arguments of every trigger environment, single and batched (e.g. the disturbance).
    `whole_episodes`: every measurement covers whole episodes (`_VectorRunner.rate`).

    Returns:
        `{"rows": [{env_id, B, solve_rate, rates, single_rates, ratio, ratio_range}], "hold": [...],
        "reference": [Reacher-v5's rates] or None}`.
    """
    triggers = [env_id for env_id in ids if "Trigger" in env_id]
    singles = {env_id: _VectorRunner(env_id, None, seed, 1, trigger_kwargs) for env_id in ids}
    batches = {
        (env_id, b): _VectorRunner(env_id, b, seed, solve_threads, trigger_kwargs)
        for env_id in ids
        for b in sizes
    }
    reacher = Runner(REFERENCE, {}, "float64", seed) if reference else None
    cells = [
        (env_id, b, p) for env_id in ids for b in sizes for p in (rates if "Trigger" in env_id else (0.0,))
    ]
    single_cells = [(env_id, p) for env_id in ids for p in (rates if "Trigger" in env_id else (0.0,))]
    got: dict[Any, list[float]] = {cell: [] for cell in cells}
    got.update({("single", *cell): [] for cell in single_cells})
    reference_rates: list[float] = []
    hold: dict[Any, list[float]] = {}
    for _ in range(repeats):
        for env_id, p in single_cells:  # one round: every cell in turn, the singles among them
            got[("single", env_id, p)].append(singles[env_id].rate(steps, p, whole_episodes))
            for b in sizes:
                got[(env_id, b, p)].append(batches[(env_id, b)].rate(steps, p, whole_episodes))
        if reacher is not None:
            reference_rates.append(reacher.rate(steps))
        for env_id in triggers:
            b = 64 if 64 in sizes else max(sizes)
            hold.setdefault((env_id, b), []).append(batches[(env_id, b)].hold_cost(60))
            hold.setdefault((env_id, None), []).append(singles[env_id].hold_cost(120))
    rows = []
    for env_id, b, p in cells:
        values, single = np.array(got[(env_id, b, p)]), np.array(got[("single", env_id, p)])
        ratios = values / single  # per round: same load
        rows.append(
            {
                "env_id": env_id,
                "B": b,
                "solve_rate": p,
                "rates": values.tolist(),
                "single_rates": single.tolist(),
                "rate": float(np.median(values)),
                "single_rate": float(np.median(single)),
                "ratio": float(np.median(ratios)),
                "ratio_range": (float(ratios.min()), float(ratios.max())),
            }
        )
    holds = []
    for env_id in triggers:
        b = 64 if 64 in sizes else max(sizes)
        batch, single = np.array(hold[(env_id, b)]), np.array(hold[(env_id, None)])
        ratios = single / batch
        holds.append(
            {
                "env_id": env_id,
                "B": b,
                "batch_seconds": float(np.median(batch)),
                "single_seconds": float(np.median(single)),
                "cheaper": float(np.median(ratios)),
                "cheaper_range": (float(ratios.min()), float(ratios.max())),
            }
        )
    for runner in [*singles.values(), *batches.values()]:
        runner.env.close()
    return {"rows": rows, "hold": holds, "reference": reference_rates or None}


def vector_memory(env_id: str, sizes: tuple[int, int], kwargs: dict[str, Any] | None = None) -> dict:
    """Resident memory (MB) per environment of a batch, and of one more single environment.

    The batch's: the growth from a batch of `sizes[0]` to one of `sizes[1]` more, per environment; both
    measured in one fresh interpreter. `kwargs`: the environments' arguments (plain values).
    """
    kwargs = dict(kwargs or {})
    code = f"""
import json, gymnasium as gym, numpy as np, warnings, etmpc_gym
warnings.simplefilter("ignore")

def rss():
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024

def stepped(env, n):
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(n, dtype=np.int64) if n else 0)
    return env

def batch(n):
    return stepped(
        gym.make_vec({env_id!r}, num_envs=n, vectorization_mode="vector_entry_point", **{kwargs!r}), n
    )

small = batch({sizes[0]})
r0 = rss()
big = batch({sizes[1]})
r1 = rss()
one = stepped(gym.make({env_id!r}, **{kwargs!r}), 0)
r2 = rss()
two = stepped(gym.make({env_id!r}, **{kwargs!r}), 0)
r3 = rss()
print(json.dumps({{"per_env": (r1 - r0) / {sizes[1]}, "single": r3 - r2}}))
"""
    return subprocess_json(code)


def trigger_arguments(bound: float) -> dict[str, Any]:
    """The trigger environments' arguments at disturbance bound `bound` (`--disturbance-bound`).

    A uniform disturbance of that bound (none at 0). The NMPC keeps its default settings, which design the
    feedback tube where it covers the bound (both arms at 0.01, the default): the holds then apply the
    tube's feedback and a solve is forced at the tube's hold limit.
    """
    return {"disturbance": "uniform", "disturbance_bound": bound} if bound > 0 else {}


def vector_markdown(results: dict[str, Any], repeats: int) -> str:
    """The tables: steps per second and the ratio to the single environment; the hold cost; the memory."""
    lines = [
        "| environment | B | solve rate | steps/s (batch) | steps/s (single) | x single (range) |",
        "|---|---|---|---|---|---|",
    ]
    for row in results["rows"]:
        lo, hi = row["ratio_range"]
        spread = f" ({lo:.2f}-{hi:.2f})" if repeats > 1 else ""
        name = row["env_id"].split("/")[-1]
        lines.append(
            f"| `{name}` | {row['B']} | {row['solve_rate']:.0%} | {row['rate']:,.0f} | "
            f"{row['single_rate']:,.0f} | {row['ratio']:.2f}{spread} |"
        )
    if results.get("reference"):
        lines.append(f"\nReacher-v5 in the same rounds: {np.median(results['reference']):,.0f} steps/s")
    lines += [
        "",
        "| environment | hold step per env (batch of B) | single | cheaper (range) |",
        "|---|---|---|---|",
    ]
    for row in results["hold"]:
        lo, hi = row["cheaper_range"]
        lines.append(
            f"| `{row['env_id'].split('/')[-1]}` | {row['batch_seconds'] * 1e6:.1f} us (B={row['B']}) | "
            f"{row['single_seconds'] * 1e6:.1f} us | {row['cheaper']:.1f}x ({lo:.1f}-{hi:.1f}) |"
        )
    memory = results.get("memory", {})
    if memory:
        lines += ["", "| environment | MB per env in a batch | MB per single env |", "|---|---|---|"]
        for env_id, row in memory.items():
            lines.append(f"| `{env_id.split('/')[-1]}` | {row['per_env']:.3f} | {row['single']:.2f} |")
    return "\n".join(lines)


def vector_main(args: argparse.Namespace) -> dict:
    """`--vector`: the native vector environments against the single ones (`benchmarks.speed.throughput`)."""
    import warnings

    import etmpc_gym  # noqa: F401  (registers the ids)
    from etmpc_gym.errors import GuaranteeWarning

    sizes, rates = tuple(args.batch_sizes), tuple(args.solve_rates)
    if args.quick:
        args.steps, args.repeats = 200, 1
        sizes, rates = tuple(b for b in sizes if b <= 8) or (1,), (0.0, 0.1)
    if args.steps < 1 or args.repeats < 1:
        raise SystemExit("--steps and --repeats must be >= 1")
    reference = True
    try:
        import gymnasium as gym
        import mujoco  # noqa: F401

        gym.make(REFERENCE).close()
    except Exception as err:  # MuJoCo or its Gymnasium extras missing: report, do not fail
        print(f"{REFERENCE}: skipped ({type(err).__name__}: {err}); install the 'compare' extra")
        reference = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        threads = getattr(args, "solve_threads", 1)
        if threads < 1:
            raise SystemExit("--solve-threads must be >= 1")
        bound = float(getattr(args, "disturbance_bound", 0.0))
        if not bound >= 0.0:
            raise SystemExit("--disturbance-bound must be >= 0")
        trigger_kwargs = trigger_arguments(bound)
        ids = getattr(args, "ids", None) or VECTOR_TRIGGER_IDS + VECTOR_TORQUE_IDS
        results = vector_rates(
            sizes,
            rates,
            args.steps,
            args.repeats,
            args.seed,
            reference,
            ids=tuple(ids),
            solve_threads=threads,
            trigger_kwargs=trigger_kwargs,
            whole_episodes=bool(getattr(args, "whole_episodes", False)),
        )
    big = max(sizes)
    results["memory"] = {
        env_id: vector_memory(env_id, (1, big), trigger_kwargs)
        for env_id in ids
        if "Trigger" in env_id and big > 1
    }
    results.update(
        steps=args.steps,
        repeats=args.repeats,
        sizes=sizes,
        solve_rates=rates,
        solve_threads=threads,
        trigger_kwargs=trigger_kwargs,
        whole_episodes=bool(getattr(args, "whole_episodes", False)),
        ids=list(ids),
    )
    table = vector_markdown(results, args.repeats)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "vector_throughput.json").write_text(json.dumps(results, indent=2))
    (args.out / "vector_throughput.md").write_text(table + "\n")
    print(f"wrote {args.out / 'vector_throughput.json'}, vector_throughput.md")
    return results
