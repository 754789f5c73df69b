"""Environment throughput: steps per second through `gym.make`, and the memory of one instance.

Runs every registered torque environment of etmpc_gym and, in the same run, Gymnasium's MuJoCo
`Reacher-v5` (the 2-link arm a user would pick instead) when MuJoCo is installed (`pip install -e
".[compare]"`). The machines this runs on are shared, so absolute rates vary 2-3x between runs: what is
reported is the ratio to Reacher-v5 *within* a round. Every round measures every environment in turn
(interleaved, so that a change of load hits all alike), once with `float64` actions and once with
`float32` actions (what a torch policy emits); the table gives the median rate and, per environment, the
median of the per-round ratios with their range over `--repeats` rounds (default 5). Prints the table and
writes JSON, CSV, Markdown and a bar chart.

    python -m benchmarks.speed.throughput --steps 20000 --repeats 5 --out results/throughput

Targets: `TwoLinkArm-v0` at least 2x Reacher-v5's steps per second; UR5 and Panda at least
0.75x. `import etmpc_gym` under 1 s without torch or ray; one `TwoLinkArm-v0` under 50 MB.

`--vector` measures the native vector environments (`etmpc_gym.vector`, `gym.make_vec(...,
vectorization_mode="vector_entry_point")`) instead: environment steps per second of a batch of `B`
(`--batch-sizes`, default 1, 8, 64, 256) against the single environment, in the same rounds (and
Reacher-v5 when MuJoCo is there), for the trigger ids at solve rates `--solve-rates` (default 0, 0.1, 0.5,
1: every environment asks for a solve with that probability at every step; forced solves come on top)
and the torque ids with random torques. Both run in this one process, on one core, so the ratio is per
core. Also the cost of a hold step per environment (the steps where no environment solves: a batch of
64 against the single environment) and the memory per environment of a batch. Writes
`vector_throughput.json` and `.md`.

    python -m benchmarks.speed.throughput --vector --steps 4000 --repeats 3 --out results/throughput

Targets (B = 64, 10 % solves): 5x the single environment's steps per second on the 2-link arm, 3x on
UR5; hold steps 10x cheaper per environment.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.checks import output_dir

CASES = [
    ("etmpc_gym/TwoLinkArm-v0", {}),
    ("etmpc_gym/UR5-v0", {}),
    ("etmpc_gym/Panda-v0", {}),
    ("etmpc_gym/Manipulator-v0", {"robot": "z1"}),
]
REFERENCE = "Reacher-v5"


DTYPES = ("float64", "float32")


class _Runner:
    """One environment and its actions, stepped for a fixed number of steps per call."""

    def __init__(self, env_id: str, kwargs: dict, dtype: str, seed: int) -> None:
        import gymnasium as gym

        self.env = gym.make(env_id, **kwargs)
        space = self.env.action_space
        # 1000 torques drawn before the clock starts, then cycled: every environment (Reacher-v5
        # included) gets the same treatment, and the cost of sampling stays out of the measurement.
        rng = np.random.default_rng(seed)
        self.actions = rng.uniform(space.low, space.high, size=(1000, *space.shape)).astype(dtype)
        self.seed = seed

    def rate(self, steps: int) -> float:
        env, actions = self.env, self.actions
        env.reset(seed=self.seed)
        start = time.perf_counter()
        for i in range(steps):
            _, _, terminated, truncated, _ = env.step(actions[i % 1000])
            if terminated or truncated:
                env.reset()
        return steps / (time.perf_counter() - start)


def interleaved_rates(
    cases: list[tuple[str, dict]], steps: int, repeats: int, seed: int = 0
) -> dict[str, dict[str, list[float]]]:
    """Steps per second of every case and action dtype, `repeats` rounds, interleaved within a round.

    Returns:
        `{dtype: {env_id: [rate per round]}}`.
    """
    runners = {(d, env_id): _Runner(env_id, kwargs, d, seed) for d in DTYPES for env_id, kwargs in cases}
    rates: dict[str, dict[str, list[float]]] = {d: {env_id: [] for env_id, _ in cases} for d in DTYPES}
    for _ in range(repeats):
        for (dtype, env_id), runner in runners.items():
            rates[dtype][env_id].append(runner.rate(steps))
    for runner in runners.values():
        runner.env.close()
    return rates


def summarize_rates(rates: dict[str, dict[str, list[float]]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per dtype and environment: the median rate, and the median and range of the ratios to Reacher-v5.

    The ratios are taken per round (same round, same load), so the spread of the machine's speed between
    rounds cancels; without Reacher-v5 in `rates` there are none.
    """
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for dtype, rows in rates.items():
        reference = np.array(rows[REFERENCE]) if REFERENCE in rows else None
        out[dtype] = {}
        for env_id, values in rows.items():
            row: dict[str, Any] = {"rate": float(np.median(values)), "rates": values}
            if reference is not None:
                ratios = np.array(values) / reference
                row.update(
                    ratio=float(np.median(ratios)), ratio_range=(float(ratios.min()), float(ratios.max()))
                )
            out[dtype][env_id] = row
    return out


def _subprocess_json(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def import_cost() -> dict:
    """Wall time of `import etmpc_gym` in a fresh interpreter, and whether torch or ray got imported."""
    code = (
        "import time, sys, json; t = time.perf_counter(); import etmpc_gym; "
        "dt = time.perf_counter() - t; "
        "print(json.dumps({'seconds': dt, 'torch': 'torch' in sys.modules, 'ray': 'ray' in sys.modules}))"
    )
    return _subprocess_json(code)


def instance_memory() -> dict:
    """Resident memory growth (MB) of making and stepping TwoLinkArm-v0, in a fresh interpreter.

    `first`: the first instance, which also loads Pinocchio's shared libraries (a one-off per process);
    `instance`: each further instance, averaged over 10.
    """
    code = """
import json, gymnasium as gym, numpy as np, etmpc_gym

def rss():
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024

r0 = rss()
env = gym.make("etmpc_gym/TwoLinkArm-v0")
env.reset(seed=0)
env.step(np.zeros(2))
r1 = rss()
more = [gym.make("etmpc_gym/TwoLinkArm-v0") for _ in range(10)]
for other in more:
    other.reset(seed=0)
    other.step(np.zeros(2))
r2 = rss()
print(json.dumps({"first": r1 - r0, "instance": (r2 - r1) / 10}))
"""
    return _subprocess_json(code)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; return the results."""
    parser = argparse.ArgumentParser(
        prog="etmpc throughput", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=20000, help="steps per repeat (default 20000)")
    parser.add_argument("--out", type=Path, default=Path("results/throughput"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the actions and the resets")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved rounds (default 5)")
    parser.add_argument("--quick", action="store_true", help="1000 steps, 1 round (a smoke test)")
    parser.add_argument(
        "--vector", action="store_true", help="measure the native vector environments (see above)"
    )
    parser.add_argument(
        "--batch-sizes",
        type=_int_list,
        default=VECTOR_SIZES,
        help="--vector: batch sizes (default 1,8,64,256)",
    )
    parser.add_argument(
        "--solve-rates",
        type=_rate_list,
        default=SOLVE_RATES,
        help="--vector: probabilities of asking for a solve (default 0,0.1,0.5,1)",
    )
    args = parser.parse_args(argv)
    output_dir(args.out)  # before any work
    if args.vector:
        return vector_main(args)
    if args.quick:
        args.steps, args.repeats = 1000, 1
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")

    import etmpc_gym  # noqa: F401  (registers the ids)

    cases = list(CASES)
    try:
        import gymnasium as gym
        import mujoco  # noqa: F401

        gym.make(REFERENCE).close()
        cases.insert(0, (REFERENCE, {}))
    except Exception as err:  # MuJoCo or its Gymnasium extras missing: report, do not fail
        print(f"{REFERENCE}: skipped ({type(err).__name__}: {err}); install the 'compare' extra")
    summary = summarize_rates(interleaved_rates(cases, args.steps, args.repeats, args.seed))
    print(markdown(summary, args.repeats))
    imports = import_cost()
    memory = instance_memory()
    print(f"import etmpc_gym: {imports['seconds']:.3f} s (torch: {imports['torch']}, ray: {imports['ray']})")
    print(
        f"TwoLinkArm-v0 memory: first instance {memory['first']:.1f} MB (loads Pinocchio), "
        f"each further instance {memory['instance']:.2f} MB"
    )

    results = {
        "steps": args.steps,
        "repeats": args.repeats,
        "throughput": summary,
        "import": imports,
        "memory_mb": memory,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env_throughput.json").write_text(json.dumps(results, indent=2))
    write_tables(summary, args.repeats, args.out)
    print(
        f"wrote {args.out / 'env_throughput.json'}, env_throughput.csv, env_throughput.md, env_throughput.png"
    )
    return results


def markdown(summary: dict[str, dict[str, dict[str, Any]]], repeats: int) -> str:
    """The table: median steps/s per action dtype, and the median (range) of the ratios to Reacher-v5."""
    head = "| environment | " + " | ".join(f"steps/s ({d}) | x Reacher-v5 ({d})" for d in DTYPES) + " |"
    lines = [head, "|---|" + "---|---|" * len(DTYPES)]
    for env_id in summary[DTYPES[0]]:
        cells = []
        for dtype in DTYPES:
            row = summary[dtype][env_id]
            ratio = "-"
            if "ratio" in row:
                lo, hi = row["ratio_range"]
                ratio = f"{row['ratio']:.2f} ({lo:.2f}-{hi:.2f})" if repeats > 1 else f"{row['ratio']:.2f}"
            cells += [f"{row['rate']:,.0f}".replace(",", " "), ratio]
        lines.append(f"| `{env_id}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_tables(summary: dict[str, dict[str, dict[str, Any]]], repeats: int, out: Path) -> None:
    """`env_throughput.csv`, `.md` and a bar chart `.png` of the median steps per second."""
    with open(out / "env_throughput.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            ["environment", "action_dtype", "steps_per_second", "ratio_to_reacher_v5", "low", "high"]
        )
        for dtype in DTYPES:
            for env_id, row in summary[dtype].items():
                lo, hi = row.get("ratio_range", ("", ""))
                writer.writerow([env_id, dtype, f"{row['rate']:.1f}", row.get("ratio", ""), lo, hi])
    (out / "env_throughput.md").write_text(markdown(summary, repeats) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the figure needs the 'plots' extra; the tables do not
        return
    rows = summary[DTYPES[0]]
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    names = [env_id.split("/")[-1] for env_id in rows]
    rates = [row["rate"] for row in rows.values()]
    ax.barh(names, rates, color=["grey" if n == REFERENCE else "tab:blue" for n in names])
    ax.set_xlabel("steps per second (through gym.make, float64 actions)")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(out / "env_throughput.png", dpi=120)
    plt.close(fig)


# -- the native vector environments ------------------------------------------------------------------------
VECTOR_SIZES = (1, 8, 64, 256)
SOLVE_RATES = (0.0, 0.1, 0.5, 1.0)
VECTOR_TRIGGER_IDS = ("etmpc_gym/TwoLinkArmTrigger-v0", "etmpc_gym/UR5Trigger-v0")
VECTOR_TORQUE_IDS = ("etmpc_gym/TwoLinkArm-v0", "etmpc_gym/UR5-v0")


def _int_list(text: str) -> tuple[int, ...]:
    values = tuple(int(v) for v in text.split(","))
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"batch sizes must be integers >= 1, got {text!r}")
    return values


def _rate_list(text: str) -> tuple[float, ...]:
    values = tuple(float(v) for v in text.split(","))
    if not values or not all(0.0 <= v <= 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"solve rates must be in [0, 1], got {text!r}")
    return values


class _VectorRunner:
    """A batch (`num_envs=B`, a native vector environment) or one environment (`num_envs=None`).

    Its actions: random torques, or recompute with probability `rate` (drawn before the clock starts).
    """

    def __init__(self, env_id: str, num_envs: int | None, seed: int) -> None:
        import gymnasium as gym

        self.trigger = "Trigger" in env_id
        self.num_envs = num_envs
        if num_envs is None:
            self.env = gym.make(env_id)
            space = self.env.action_space
        else:
            self.env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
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

    def rate(self, env_steps: int, rate: float) -> float:
        """Environment steps per second (a batch's step counts `B`)."""
        env, batch = self.env, self.num_envs or 1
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
) -> dict[str, Any]:
    """Steps per second of every (id, B, solve rate) and of the single environments, interleaved rounds.

    `ids`: the environments (trigger ids get every solve rate and a hold-cost row; torque ids one row per
    batch size, with random torques).

    Returns:
        `{"rows": [{env_id, B, solve_rate, rates, single_rates, ratio, ratio_range}], "hold": [...],
        "reference": [Reacher-v5's rates] or None}`.
    """
    triggers = [env_id for env_id in ids if "Trigger" in env_id]
    singles = {env_id: _VectorRunner(env_id, None, seed) for env_id in ids}
    batches = {(env_id, b): _VectorRunner(env_id, b, seed) for env_id in ids for b in sizes}
    reacher = _Runner(REFERENCE, {}, "float64", seed) if reference else None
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
            got[("single", env_id, p)].append(singles[env_id].rate(steps, p))
            for b in sizes:
                got[(env_id, b, p)].append(batches[(env_id, b)].rate(steps, p))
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


def vector_memory(env_id: str, sizes: tuple[int, int]) -> dict:
    """Resident memory (MB) per environment of a batch, and of one more single environment.

    The batch's: the growth from a batch of `sizes[0]` to one of `sizes[1]` more, per environment; both
    measured in one fresh interpreter.
    """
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
    return stepped(gym.make_vec({env_id!r}, num_envs=n, vectorization_mode="vector_entry_point"), n)

small = batch({sizes[0]})
r0 = rss()
big = batch({sizes[1]})
r1 = rss()
one = stepped(gym.make({env_id!r}), 0)
r2 = rss()
two = stepped(gym.make({env_id!r}), 0)
r3 = rss()
print(json.dumps({{"per_env": (r1 - r0) / {sizes[1]}, "single": r3 - r2}}))
"""
    return _subprocess_json(code)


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
    """`--vector`: the native vector environments against the single ones (see the module docstring)."""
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
        results = vector_rates(sizes, rates, args.steps, args.repeats, args.seed, reference)
    big = max(sizes)
    results["memory"] = {env_id: vector_memory(env_id, (1, big)) for env_id in VECTOR_TRIGGER_IDS if big > 1}
    results.update(steps=args.steps, repeats=args.repeats, sizes=sizes, solve_rates=rates)
    table = vector_markdown(results, args.repeats)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "vector_throughput.json").write_text(json.dumps(results, indent=2))
    (args.out / "vector_throughput.md").write_text(table + "\n")
    print(f"wrote {args.out / 'vector_throughput.json'}, vector_throughput.md")
    return results


if __name__ == "__main__":
    main()
