"""A versioned benchmark of triggering policies: `etmpc bench`.

The benchmark is a frozen task set (`BENCH_V1`, name `etmpc-bench-v1`, the default; `BENCH_V0` stays
defined; `BENCH_V2`, `etmpc-bench-v2`, runs the self-designing feedback tube on three arms): trigger
environments x disturbances x seeds x episode length x NMPC settings, every parameter fixed, printed with
every run and hashed into `TaskSet.content_hash`. Changing any parameter changes the hash, and a test pins
the hash of every version: a change must come with a new version, never a silent edit, so that two results
files with the same name and hash were measured under the same protocol.

    etmpc bench --agent mytriggers:make_agent --out results/bench       # your trigger (a factory)
    etmpc bench --agent threshold:0.02 cost:2,0.1@feedback+dual         # built-in agent specs
    etmpc bench --out results/bench                                     # the scoreboard of the built-ins
    etmpc bench --compare results/a/bench.json results/b/bench.json     # differences, paired over seeds
    etmpc bench --list                                                  # the task set and its hash
    etmpc bench --task-set etmpc-bench-v0 --out results/bench-v0        # an earlier version
    etmpc bench --task-set etmpc-bench-v2 --agent self:tube every:2     # self-triggered agents, v2

An agent is either a built-in spec (`agents.specs`) or `package.module:factory`, a callable that takes the
trigger environment and returns an object with SB3's `predict(obs) -> (action, state)` (0 hold, 1
recompute), e.g. a stable-baselines3 model. The factory's module is imported from the current folder or
`PYTHONPATH`; it is resolved, called on a default environment and checked for `predict` before any cell
runs. A factory (or a spec) that cannot run on a task raises `ValueError` when built there: the task is
then *not applicable* (n/a) for that agent, with the reason in the results. Self-triggered specs
(`self:...`, `every:K`) run on the task's self-triggered twin (`...SelfTrigger-v0`), where a hold of `k`
steps takes no measurement: their measurements saved are a column beside the solves saved.

Every (task, agent) pair is one cell of the sweep engine (`benchmarks.sweep`: process pool or Ray, keyed
and resumable), running all seeds; periodic NMPC (`periodic:1`) is the baseline of every task and runs in
its own cells, so a rerun with another agent in the same `--out` folder reuses the baseline.

The score (`SCORE_DOC`, `docs/benchmark.md`): per episode, against periodic NMPC on the same seed, the
solves saved in percent, counted only when the control quality is that of periodic NMPC; an episode that
does not match it scores 100 points less. Results: `bench.json` (schema `RESULTS_SCHEMA`) and `bench.md`.

Modules: `tasks` (task sets, their hash, the one `make_env`), `versions` (the published sets), `scenarios`
(the unversioned scenario set `etmpc compare` runs), `agent` (specs and factories), `cells` (a cell: one
agent on one task), `episodes` (one scored episode, self-triggered or not), `scoring`, `statistics` (IQM,
stratified bootstrap, probability of improvement, Holm), `learned` and `learned_scores` (the learned
baselines' training cells, and their rows over training seeds), `results` (the results file and its
validator), `results_markdown` (its Markdown), `comparison` (the paired comparison of two results files) and
`run` (the runner and `main`).
"""

from __future__ import annotations

from benchmarks.bench.agent import (
    BUILTIN_AGENTS,
    BenchAgent,
    check_agent,
    check_predict,
    parse_bench_agent,
    resolve_factory,
)
from benchmarks.bench.cells import cells_of, run_cell
from benchmarks.bench.results import (
    RESULTS_SCHEMA,
    compare_markdown,
    compare_results,
    load_results,
    markdown,
    merge_results,
    pair_agents,
    results_document,
    sign_flip_p,
    validate_results,
)
from benchmarks.bench.run import bench, main, run_agents, score_results
from benchmarks.bench.scoring import QualityTolerance, bootstrap_ci, score_episode, scorecard
from benchmarks.bench.tasks import BASELINE, SCORE_DOC, BenchTask, TaskSet, make_env, self_trigger_id
from benchmarks.bench.tasks import _mpc_fields as _mpc_fields  # re-exported for the tests
from benchmarks.bench.versions import (
    BENCH_QUICK,
    BENCH_V0,
    BENCH_V0_QUICK,
    BENCH_V1,
    BENCH_V2,
    BENCH_V2_QUICK,
    DEFAULT_TASK_SET,
    QUICK_OF,
    TASK_SETS,
    subset,
)

_cells = cells_of  # the tests' name

__all__ = [
    "BASELINE",
    "BENCH_QUICK",
    "BENCH_V0",
    "BENCH_V0_QUICK",
    "BENCH_V1",
    "BENCH_V2",
    "BENCH_V2_QUICK",
    "BUILTIN_AGENTS",
    "DEFAULT_TASK_SET",
    "QUICK_OF",
    "RESULTS_SCHEMA",
    "SCORE_DOC",
    "TASK_SETS",
    "BenchAgent",
    "BenchTask",
    "QualityTolerance",
    "TaskSet",
    "bench",
    "bootstrap_ci",
    "cells_of",
    "check_agent",
    "check_predict",
    "compare_markdown",
    "compare_results",
    "load_results",
    "main",
    "make_env",
    "markdown",
    "merge_results",
    "pair_agents",
    "parse_bench_agent",
    "resolve_factory",
    "results_document",
    "run_agents",
    "run_cell",
    "score_episode",
    "score_results",
    "scorecard",
    "self_trigger_id",
    "sign_flip_p",
    "subset",
    "validate_results",
]
