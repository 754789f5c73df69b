"""Batched NMPC solves: CasADi `map` of the compiled solver over lanes, against one solve after another.

A batch of trigger environments (`etmpc_gym.vector.trigger`) solves the environments that recompute in a
step one after another through one shared NMPC. This measures whether one call of the compiled solver
mapped over `k` such solves (`Function.map(k, "serial")`, or `"thread"` to solve them on CasADi's own
threads, outside Python) or a Python thread pool over two solvers is faster per solve, on real warm
solves: the solver's inputs (warm start, bounds, measured state) recorded along a closed loop that solves
at every step under the default settings (the feedback tube at the disturbance bound), replayed in every
variant. Each variant's iterates are checked equal to the sequential ones (bit for bit). Rounds are
interleaved; the table gives the median microseconds per solve and the range.

    python -m benchmarks.speed.batched_solves --env two_link --rounds 3 --repeats 6
"""

from __future__ import annotations

import argparse
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

__all__ = ["main", "measure", "record_inputs"]

IDS = {"two_link": "etmpc_gym/TwoLinkArmTrigger-v0", "ur5": "etmpc_gym/UR5Trigger-v0"}


def record_inputs(env_id: str, solves: int, bound: float) -> tuple[Any, list[dict[str, np.ndarray]]]:
    """The NMPC's solver and its inputs at `solves` warm solves of a closed loop that solves every step."""
    import gymnasium as gym

    import etmpc_gym  # noqa: F401  (registers the ids)

    env = gym.make(env_id, disturbance="uniform", disturbance_bound=bound, report_timing=False).unwrapped
    solver = env.mpc._ocp.solver  # the compiled full-step SQP through its buffers
    names = solver.function.name_in()
    env.reset(seed=0)
    recorded = []
    for _ in range(solves + 2):
        decision = env.begin_step(1)
        env.solve_now(decision)
        recorded.append({name: solver.inputs[name].copy() for name in names})
        x_next, *_ = env.torque_env.step(env.choose_input(decision))
        env.finish_step(decision, x_next, env.torque_env.stage_cost)
    return solver, recorded[2:]  # the first solve is cold


def _sequential(solver: Any, inputs: list[dict[str, np.ndarray]]) -> list[np.ndarray]:
    out = []
    for values in inputs:
        for name, value in values.items():
            np.copyto(solver.inputs[name], value)
        solver()
        out.append(solver.outputs["x"].copy())
    return out


def _mapped(mapped: Any, k: int, inputs: list[dict[str, np.ndarray]], n_out: int) -> list[np.ndarray]:
    out = []
    for start in range(0, len(inputs) - k + 1, k):
        group = inputs[start : start + k]
        for name in group[0]:
            size = len(group[0][name])
            for c, values in enumerate(group):
                mapped.inputs[name][c * size : (c + 1) * size] = values[name]
        mapped()
        x = mapped.outputs["x"]
        out += [x[c * n_out : (c + 1) * n_out].copy() for c in range(k)]
    return out


def _pooled(solvers: list[Any], pool: ThreadPoolExecutor, inputs: list[dict[str, np.ndarray]]) -> list[Any]:
    out: list[Any] = [None] * len(inputs)

    def work(t: int) -> None:
        solver = solvers[t]
        for j in range(t, len(inputs), len(solvers)):
            for name, value in inputs[j].items():
                np.copyto(solver.inputs[name], value)
            solver()
            out[j] = solver.outputs["x"].copy()

    for future in [pool.submit(work, t) for t in range(len(solvers))]:
        future.result()
    return out


def measure(env_id: str, solves: int, rounds: int, repeats: int, bound: float) -> dict[str, Any]:
    """Microseconds per solve of every variant (median and range over `rounds`), and their agreement."""
    from etmpc_gym.mpc.compiled import BufferedFunction

    solver, inputs = record_inputs(env_id, solves, bound)
    fun = solver.function
    n_out = fun.nnz_out(0)
    k = 2
    pool = ThreadPoolExecutor(2)
    second = BufferedFunction(fun)
    variants = {
        "sequential": lambda: _sequential(solver, inputs),
        "map(2, serial)": _bind(_mapped, BufferedFunction(fun.map(k, "serial")), k, inputs, n_out),
        "map(2, thread)": _bind(_mapped, BufferedFunction(fun.map(k, "thread", k)), k, inputs, n_out),
        "thread pool (2 solvers)": lambda: _pooled([solver, second], pool, inputs),
    }
    reference = _sequential(solver, inputs)
    times: dict[str, list[float]] = {name: [] for name in variants}
    agree: dict[str, float] = {}
    for _ in range(rounds):
        for name, run in variants.items():
            start = time.perf_counter()
            for _ in range(repeats):
                got = run()
            elapsed = time.perf_counter() - start
            times[name].append(elapsed / (repeats * len(got)) * 1e6)
            agree[name] = max(float(np.abs(a - b).max()) for a, b in zip(got, reference))
    pool.shutdown()
    return {
        name: {
            "us_per_solve": float(np.median(values)),
            "range": (float(min(values)), float(max(values))),
            "max_diff": agree[name],
        }
        for name, values in times.items()
    }


def _bind(fun: Any, *args: Any) -> Any:
    return lambda: fun(*args)


def main(argv: list[str] | None = None) -> dict:
    """Run the measurement and print its table."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.speed.batched_solves",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", choices=sorted(IDS), action="append", help="arm (repeatable; default both)")
    parser.add_argument("--solves", type=int, default=40, help="recorded warm solves (default 40)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    parser.add_argument("--repeats", type=int, default=3, help="replays of the solves per round (default 3)")
    parser.add_argument("--disturbance-bound", type=float, default=0.01, help="uniform bound (default 0.01)")
    args = parser.parse_args(argv)
    if args.solves < 2 or args.rounds < 1 or args.repeats < 1:
        parser.error("--solves must be >= 2, --rounds and --repeats >= 1")
    from etmpc_gym.errors import GuaranteeWarning

    results = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        for arm in args.env or sorted(IDS):
            results[arm] = measure(IDS[arm], args.solves, args.rounds, args.repeats, args.disturbance_bound)
    print("| arm | variant | us per solve (range) | x sequential | max diff of the iterates |")
    print("|---|---|---|---|---|")
    for arm, rows in results.items():
        base = rows["sequential"]["us_per_solve"]
        for name, row in rows.items():
            lo, hi = row["range"]
            print(
                f"| {arm} | {name} | {row['us_per_solve']:.0f} ({lo:.0f}-{hi:.0f}) | "
                f"{base / row['us_per_solve']:.2f} | {row['max_diff']:.1e} |"
            )
    return results


if __name__ == "__main__":
    main()
