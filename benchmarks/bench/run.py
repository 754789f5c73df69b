"""The run of a task set: its cells on the sweep engine, the scorecards, and `etmpc bench`'s command line.

`run_agents` and `score_results` are the runner every front end shares (`etmpc bench`, and `etmpc compare`
on its scenario set, `benchmarks.bench.scenarios`).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.bench.agent import (
    BUILTIN_AGENTS,
    DEFAULT_AGENTS_OF,
    BenchAgent,
    check_agent,
    parse_bench_agent,
)
from benchmarks.bench.cells import cells_of, probe_cell, probe_task, probes_of, run_cell
from benchmarks.bench.learned import DEFAULT_TRAINING_SEEDS, LEARNED_ALGOS, bench_models, training_seed
from benchmarks.bench.learned_scores import fold_learned
from benchmarks.bench.results import (
    compare_markdown,
    compare_results,
    compared_agents_markdown,
    load_results,
    markdown,
    merge_results,
    results_document,
)
from benchmarks.bench.scoring import scorecard
from benchmarks.bench.tasks import BASELINE, SCORE_DOC, TaskSet
from benchmarks.bench.versions import DEFAULT_TASK_SET, QUICK_OF, TASK_SETS, subset
from benchmarks.checks import backend_available, explicit_options, output_dir, require_rl
from benchmarks.sweep import EXECUTORS, run_sweep, write_atomic

__all__ = ["bench", "design_fallbacks", "main", "run_agents", "run_cell", "score_results"]


# -- the run -----------------------------------------------------------------------------------------------
def design_fallbacks(
    taskset: TaskSet,
    out: Path,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, str]:
    """Why each task's tube design raised, by task name (`cells.probe_cell`; none without `tube_fallback`).

    Raises:
        ValueError: A probe cell failed (crashed), so the design it stands for is unknown.
    """
    probes = probes_of(taskset)
    if not probes:
        return {}
    records = run_sweep(
        probes, probe_cell, out, backend=backend, workers=workers, address=address, description="designs"
    )
    failed = {}
    for record in records:
        name = record["cell"]["task"]["name"]
        if record["status"] != "ok":
            last = record["error"].strip().splitlines()[-1]
            raise ValueError(f"the design probe of {name} failed: {last}")
        if "failed" in record["result"]:
            failed[name] = record["result"]["failed"]
            print(f"{name:26s} no feedback tube ({failed[name]}): {taskset.tube_fallback}, uncertified")
    probes = {task.name: probe_task(task).name for task in taskset.tasks}
    return {task: failed[probe] for task, probe in probes.items() if probe in failed}


def run_agents(
    agents: Sequence[str],
    taskset: TaskSet,
    out: Path,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
) -> tuple[list[BenchAgent], dict[str, dict[str, dict]]]:
    """Run `agents` and the baseline on every task of `taskset` (the sweep's cells, resumable in `out`).

    Every agent is checked before any cell runs (`check_agent`).

    Returns:
        The agents run (the baseline first), and each one's cell result per task name (`run_cell`'s, or
        n/a with the reason when the cell failed).

    Raises:
        ValueError: A bad agent.
    """
    parsed = [parse_bench_agent(text) for text in dict.fromkeys(agents)]
    for agent in parsed:
        check_agent(agent, taskset)
    everyone = [BenchAgent(BASELINE, False), *[a for a in parsed if a.text != BASELINE]]
    fallbacks = design_fallbacks(taskset, out, backend, workers, address)
    records = run_sweep(
        cells_of(taskset, everyone, fallbacks),
        run_cell,
        out,
        backend=backend,
        workers=workers,
        address=address,
        description=taskset.name,
    )
    results: dict[str, dict[str, dict]] = {a.text: {} for a in everyone}
    for record in records:
        cell = record["cell"]
        if record["status"] != "ok":
            last = record["error"].strip().splitlines()[-1]
            print(f"{cell['task']['name']:26s} {cell['agent']}: FAILED ({last})")
            result = {"status": "n/a", "reason": f"the cell failed: {last}"}
        else:
            result = record["result"]
        results[cell["agent"]][cell["task"]["name"]] = result
    return everyone, results


def score_results(taskset: TaskSet, results: dict[str, dict[str, dict]]) -> dict[str, Any]:
    """The results document of `run_agents`' results: every agent's scorecard against the baseline.

    Raises:
        ValueError: A baseline cell that did not run (no score is possible without it).
    """
    baseline = {}
    for task, result in results[BASELINE].items():
        if result["status"] != "ok":
            raise ValueError(f"the baseline {BASELINE} could not run on {task}: {result['reason']}")
        baseline[task] = result["episodes"]
    cards = {agent: scorecard(taskset, baseline, cells) for agent, cells in results.items()}
    return results_document(taskset, cards)


def bench(
    agents: Sequence[str],
    taskset: TaskSet,
    out: Path,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, Any]:
    """Run `agents` (and the baseline) on every task of `taskset`; return the results document.

    Raises:
        ValueError: A bad agent, or a baseline cell that failed (no score is possible without it).
    """
    _, results = run_agents(agents, taskset, out, backend, workers, address)
    return score_results(taskset, results)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark (or compare two results files) and write `bench.json` and `bench.md`."""
    import benchmarks.bench as package  # its docstring is the command's description

    parser = argparse.ArgumentParser(
        prog="etmpc bench", description=package.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--agent",
        "--agents",
        nargs="+",
        action="extend",  # `--agent A --agent B` keeps both
        default=None,
        dest="agents",
        metavar="AGENT",
        help="built-in specs or package.module:factory (default: the built-in scoreboard; v2 adds the "
        "self-triggered every:2, every:3, self:tube,0.5,0.3 and self:cost,0.9,0.12)",
    )
    parser.add_argument(
        "--video", action="store_true", help="also write the paper's episode per agent as GIFs into OUT/video"
    )
    parser.add_argument(
        "--compare",
        nargs=2,
        type=Path,
        metavar=("A.json", "B.json"),
        default=None,
        help="instead of a run: B - A per agent and task, paired over seeds (the same task set only)",
    )
    parser.add_argument("--list", action="store_true", help="print the task set and exit")
    parser.add_argument(
        "--task-set",
        choices=[name for name in TASK_SETS if name in QUICK_OF],
        default=DEFAULT_TASK_SET,
        help=f"the task set (default {DEFAULT_TASK_SET}; earlier versions stay reproducible)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="the task set's quick subset (a smoke test, another hash)"
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="TEXT",
        help="a partial run: the tasks whose name contains one of TEXT (another set name and hash)",
    )
    parser.add_argument(
        "--learned",
        nargs="+",
        choices=LEARNED_ALGOS,
        default=(),
        metavar="ALGO",
        help="also train (or reuse) one model per robot and training seed with each ALGO (ppo, a2c, dqn; "
        "the 'rl' extra) in OUT/models/ALGO/seedI, score each as learned:OUT/models/ALGO/seedI@feedback+dual "
        "and report their aggregate as the row learned:ALGO (T training seeds)",
    )
    parser.add_argument(
        "--training-seeds",
        type=int,
        default=DEFAULT_TRAINING_SEEDS,
        metavar="T",
        help=f"models per learned algorithm and robot, each a cell of the sweep (default "
        f"{DEFAULT_TRAINING_SEEDS})",
    )
    parser.add_argument(
        "--learned-steps", type=int, default=80_000, help="training steps per learned model (default 80000)"
    )
    parser.add_argument(
        "--solve-penalty",
        type=float,
        default=1e-3,
        help="the reward's price of a solve when training the learned models (default 1e-3)",
    )
    parser.add_argument("--backend", choices=EXECUTORS, default="process", help="where the cells run")
    parser.add_argument("--workers", type=int, default=None, help="parallel cells (default: CPU count)")
    parser.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray)")
    parser.add_argument("--seed", type=int, default=0, help="unused: the task set fixes the seeds")
    parser.add_argument(
        "--out", type=Path, default=Path("results/bench"), help="output folder (a rerun resumes its cells)"
    )
    args = parser.parse_args(argv)
    if args.compare is not None:
        beside = [flag for dest, flag in explicit_options(parser, argv).items() if dest != "compare"]
        if beside:
            raise ValueError(
                f"{', '.join(beside)} cannot go with --compare, which compares two results files and runs "
                "nothing: bench each agent into its own --out first, then compare their bench.json"
            )
        a, b = (load_results(path) for path in args.compare)
        rows = compare_results(a, b)
        print(f"benchmark {a['benchmark']['name']} (hash {a['benchmark']['hash']}): B - A, paired over seeds")
        print(compared_agents_markdown(a, b))
        print(compare_markdown(rows))
        return {"differences": rows}
    taskset = QUICK_OF[args.task_set] if args.quick else TASK_SETS[args.task_set]
    if args.only:
        taskset = subset(taskset, args.only)
    if args.list:
        print(taskset.describe())
        print(SCORE_DOC)
        if taskset.statistics is not None:
            print(taskset.statistics)
        return {"benchmark": taskset.parameters()}
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.training_seeds < 1:
        parser.error(f"--training-seeds must be >= 1, got {args.training_seeds}")
    if args.learned_steps < 1:
        parser.error(f"--learned-steps must be >= 1, got {args.learned_steps}")
    if not (args.solve_penalty >= 0 and math.isfinite(args.solve_penalty)):
        parser.error(f"--solve-penalty must be finite and >= 0, got {args.solve_penalty}")
    agents = list(args.agents or DEFAULT_AGENTS_OF.get(args.task_set, BUILTIN_AGENTS))
    for text in agents:  # a bad agent is refused before any model trains
        parse_bench_agent(text)
    output_dir(args.out)
    backend_available(args.backend)
    print(taskset.describe(), flush=True)
    groups: dict[str, list[str]] = {}
    if args.learned:
        require_rl("--learned")
        groups = bench_models(
            taskset,
            args.out,
            args.learned,
            args.learned_steps,
            args.solve_penalty,
            args.training_seeds,
            args.backend,
            args.workers,
            args.address,
        )
        agents += [spec for specs in groups.values() for spec in specs]
    doc = bench(agents, taskset, args.out, args.backend, args.workers, args.address)
    doc, kept, note = merge_results(args.out / "bench.json", doc)
    if groups:  # each algorithm's models become one row (after the merge: the best built-in of the file)
        seeds = {algo: [training_seed(i) for i in range(len(specs))] for algo, specs in groups.items()}
        doc = fold_learned(doc, groups, seeds)
    if note:
        print(note)
    if kept:
        print(f"kept the rows of {', '.join(kept)} from the earlier bench.json in {args.out}")
    write_atomic(args.out / "bench.json", json.dumps(doc, indent=1))
    text = markdown(doc)
    write_atomic(args.out / "bench.md", text)
    from benchmarks.leaderboard import write_leaderboard

    write_leaderboard(doc, args.out)
    if args.video:  # the paper's episode, one video per agent a video can show
        from benchmarks.video import episode_videos, playable

        shown = playable(agents)
        episode_videos(["periodic:1", *(a for a in shown if a != "periodic:1")], args.out / "video")
    print(text)
    print(f"wrote {args.out / 'bench.json'}, bench.md and the leaderboard page index.html")
    return doc
