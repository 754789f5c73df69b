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
and the torque ids with random torques (`--ids` picks the ids, the goal-conditioned trigger ids among them).
The trigger environments run under their default settings with a
uniform disturbance of bound `--disturbance-bound` (default 0.01: the feedback tube designs on both arms,
so the holds apply its feedback and its hold limit forces solves; 0: nominal). Both run in this one
process, on one core, so the ratio is per core. Also the cost of a hold step per environment (the steps
where no environment solves: a batch of 64 against the single environment) and the memory per
environment of a batch. Writes `vector_throughput.json` and `.md`.

    python -m benchmarks.speed.throughput --vector --steps 4000 --repeats 3 --out results/throughput

Targets (B = 64, 10 % solves): 5x the single environment's steps per second on the 2-link arm, 3x on
UR5; hold steps 10x cheaper per environment.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.checks import output_dir
from benchmarks.speed.env_runner import REFERENCE, Runner, subprocess_json
from benchmarks.speed.vector_throughput import (
    SOLVE_RATES,
    VECTOR_SIZES,
    id_list,
    int_list,
    rate_list,
    vector_main,
)

CASES = [
    ("etmpc_gym/TwoLinkArm-v0", {}),
    ("etmpc_gym/UR5-v0", {}),
    ("etmpc_gym/Panda-v0", {}),
    ("etmpc_gym/Manipulator-v0", {"robot": "z1"}),
]


DTYPES = ("float64", "float32")


def interleaved_rates(
    cases: list[tuple[str, dict]], steps: int, repeats: int, seed: int = 0
) -> dict[str, dict[str, list[float]]]:
    """Steps per second of every case and action dtype, `repeats` rounds, interleaved within a round.

    Returns:
        `{dtype: {env_id: [rate per round]}}`.
    """
    runners = {(d, env_id): Runner(env_id, kwargs, d, seed) for d in DTYPES for env_id, kwargs in cases}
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


def import_cost() -> dict:
    """Wall time of `import etmpc_gym` in a fresh interpreter, and whether torch or ray got imported."""
    code = (
        "import time, sys, json; t = time.perf_counter(); import etmpc_gym; "
        "dt = time.perf_counter() - t; "
        "print(json.dumps({'seconds': dt, 'torch': 'torch' in sys.modules, 'ray': 'ray' in sys.modules}))"
    )
    return subprocess_json(code)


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
    return subprocess_json(code)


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
        type=int_list,
        default=VECTOR_SIZES,
        help="--vector: batch sizes (default 1,8,64,256)",
    )
    parser.add_argument(
        "--solve-rates",
        type=rate_list,
        default=SOLVE_RATES,
        help="--vector: probabilities of asking for a solve (default 0,0.1,0.5,1)",
    )
    parser.add_argument(
        "--solve-threads",
        type=int,
        default=1,
        help="--vector: solve threads of the trigger batches (TriggerVectorEnv's solve_threads; default 1)",
    )
    parser.add_argument(
        "--disturbance-bound",
        type=float,
        default=0.01,
        help="--vector: the trigger environments' uniform disturbance bound (default 0.01, where the default "
        "settings design the feedback tube on both arms; 0: nominal)",
    )
    parser.add_argument(
        "--ids",
        type=id_list,
        default=None,
        help="--vector: the environment ids, comma-separated (default the 2-link arm's and UR5's trigger and "
        "torque ids; any registered id with a native vector twin, e.g. etmpc_gym/TwoLinkArmReachTrigger-v0)",
    )
    parser.add_argument(
        "--whole-episodes",
        action="store_true",
        help="--vector: every measurement covers whole episodes from their reset (a batch of B runs "
        "max(1, round(steps / (200 B))) episodes): the phases of an episode weigh alike for all B",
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


if __name__ == "__main__":
    main()
