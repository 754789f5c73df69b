"""Environment throughput: steps per second through `gym.make`, and the memory of one instance.

Runs every registered etmpc_gym environment and, in the same run, Gymnasium's MuJoCo `Reacher-v5` (the
2-link arm a user would pick instead) when MuJoCo is installed (`pip install -e ".[compare]"`). Prints a
table and writes JSON.

    python -m benchmarks.env_throughput --steps 20000 --out results/throughput

Targets: `TwoLinkArm-v0` at least 1.5x Reacher-v5's steps per second; UR5 and Panda at least
0.75x. `import etmpc_gym` under 1 s without torch or ray; one `TwoLinkArm-v0` under 50 MB.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.checks import output_dir

CASES = [
    ("etmpc_gym/TwoLinkArm-v0", {}),
    ("etmpc_gym/UR5-v0", {}),
    ("etmpc_gym/Panda-v0", {}),
    ("etmpc_gym/Manipulator-v0", {"robot": "z1"}),
]
REFERENCE = "Reacher-v5"


def steps_per_second(env_id: str, kwargs: dict, steps: int, seed: int = 0) -> float:
    """Median over 3 repeats of the steps per second of `gym.make(env_id)`.

    The actions are 1000 torques drawn uniformly from the action space with a seeded generator before
    the clock starts, then cycled: every environment (Reacher-v5 included) gets the same treatment, and
    the cost of sampling stays out of the measurement.
    """
    import gymnasium as gym

    env = gym.make(env_id, **kwargs)
    space = env.action_space
    actions = np.random.default_rng(seed).uniform(space.low, space.high, size=(1000, *space.shape))
    rates = []
    for _ in range(3):
        env.reset(seed=seed)
        start = time.perf_counter()
        for i in range(steps):
            _, _, terminated, truncated, _ = env.step(actions[i % 1000])
            if terminated or truncated:
                env.reset()
        rates.append(steps / (time.perf_counter() - start))
    env.close()
    return float(np.median(rates))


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
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=20000, help="steps per repeat (default 20000)")
    parser.add_argument("--out", type=Path, default=Path("results/throughput"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the actions and the resets")
    parser.add_argument("--quick", action="store_true", help="1000 steps per repeat (a smoke test)")
    args = parser.parse_args(argv)
    output_dir(args.out)  # before any work
    if args.quick:
        args.steps = 1000
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")

    import etmpc_gym  # noqa: F401  (registers the ids)

    rows = {}
    try:
        import mujoco  # noqa: F401

        rows[REFERENCE] = steps_per_second(REFERENCE, {}, args.steps, args.seed)
    except Exception as err:  # MuJoCo or its Gymnasium extras missing: report, do not fail
        print(f"{REFERENCE}: skipped ({type(err).__name__}: {err}); install the 'compare' extra")
    for env_id, kwargs in CASES:
        rows[env_id] = steps_per_second(env_id, kwargs, args.steps, args.seed)

    reference = rows.get(REFERENCE)
    print(f"{'environment':32s} {'steps/s':>10s} {'x Reacher-v5':>13s}")
    for env_id, rate in rows.items():
        ratio = f"{rate / reference:13.2f}" if reference else f"{'-':>13s}"
        print(f"{env_id:32s} {rate:10.0f} {ratio}")
    imports = import_cost()
    memory = instance_memory()
    print(f"import etmpc_gym: {imports['seconds']:.3f} s (torch: {imports['torch']}, ray: {imports['ray']})")
    print(
        f"TwoLinkArm-v0 memory: first instance {memory['first']:.1f} MB (loads Pinocchio), "
        f"each further instance {memory['instance']:.2f} MB"
    )

    results = {
        "steps": args.steps,
        "steps_per_second": rows,
        "ratio_to_reacher": {k: v / reference for k, v in rows.items()} if reference else None,
        "import": imports,
        "memory_mb": memory,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env_throughput.json").write_text(json.dumps(results, indent=2))
    write_tables(rows, reference, args.out)
    print(
        f"wrote {args.out / 'env_throughput.json'}, env_throughput.csv, env_throughput.md, env_throughput.png"
    )
    return results


def write_tables(rows: dict[str, float], reference: float | None, out: Path) -> None:
    """`env_throughput.csv`, `.md` and a bar chart `.png` of the steps per second."""
    with open(out / "env_throughput.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["environment", "steps_per_second", "ratio_to_reacher_v5"])
        for env_id, rate in rows.items():
            writer.writerow([env_id, f"{rate:.1f}", f"{rate / reference:.3f}" if reference else ""])
    lines = ["| environment | steps/s | x Reacher-v5 |", "|---|---|---|"]
    lines += [
        f"| {env_id} | {rate:.0f} | {f'{rate / reference:.2f}' if reference else '-'} |"
        for env_id, rate in rows.items()
    ]
    (out / "env_throughput.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the figure needs the 'plots' extra; the tables do not
        return
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    names = [env_id.split("/")[-1] for env_id in rows]
    ax.barh(names, list(rows.values()), color=["grey" if n == REFERENCE else "tab:blue" for n in names])
    ax.set_xlabel("steps per second (through gym.make)")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(out / "env_throughput.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
