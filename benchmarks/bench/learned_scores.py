"""The board row of a learned algorithm over its training seeds: IQM, stratified bootstrap, improvement.

`etmpc bench --learned ALGO --training-seeds T` scores T models per algorithm, each an agent of its own
(`learned:OUT/models/ALGO/seedI@feedback+dual`). `fold_learned` replaces their T scorecards in the results
document by one card per algorithm, named `learned_name(algo, T)`, that keeps every per-seed card in its
`learned.runs` and every episode (tagged with its `training_seed`) in its tasks.

The statistics follow Agarwal et al. (2021) and `rliable`, with one *run* per training seed:

- the score matrix `M` has one row per training seed and one column per task; `M[i, j]` is model `i`'s
  mean episode score over the task's environment seeds (a task the model is n/a on counts 0);
- the board's score is `M`'s mean (the mean over every episode of every model), its IQM `iqm(M)`, both
  with a percentile interval from the stratified bootstrap of `M` (2000 resamples, training seeds drawn
  with replacement within each task): what another training seed would give, not only another episode;
- the probability of improvement over the best built-in agent `B` (the highest board score among the
  built-in specs of the document) is `probability_of_improvement(M, b)`, `b` the one row of `B`'s task
  means (a built-in agent has no training seed: it is one run on the same environment seeds), with the
  same bootstrap's interval;
- for comparison with the built-in rows, whose IQM is over their `(environment seed, task)` episodes,
  `learned.episode_iqm` is the IQM of every `(training seed, environment seed, task)` episode, with the
  bootstrap stratified by task over `(training seed, environment seed)` pairs (narrower: it treats the
  episodes of one model as independent).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from benchmarks.bench.statistics import iqm, probability_of_improvement, score_matrix, stratified_bootstrap_ci

__all__ = [
    "best_builtin",
    "fold_learned",
    "learned_name",
    "learned_statistics",
    "training_matrix",
]

_BOOTSTRAP = 2000  # resamples, as the built-in rows'
#: Per-task metrics of the folded card: the mean over the models' task means, with the bootstrap interval.
_TASK_METRICS = ("score", "solves_saved_pct", "cost_ratio", "bound_ratio", "solve_ms", "check_ms")
_TASK_NAN_METRICS = ("measurements_saved_pct", "trigger_fraction")
_OVERALL_MEANS = ("solves_saved_pct", "cost_ratio", "bound_ratio", "solve_ms", "check_ms")
_OVERALL_SUMS = ("violations", "failures", "quality_ok", "episodes")


def learned_name(algo: str, training_seeds: int) -> str:
    """The board name of `algo`'s row over `training_seeds` models, e.g. `learned:ppo (5 training seeds)`."""
    return f"learned:{algo} ({training_seeds} training seed{'s' if training_seeds != 1 else ''})"


def training_matrix(
    cards: Sequence[dict[str, Any]], tasks: Sequence[str], seeds: Sequence[int]
) -> np.ndarray:
    """`M`: per model (row) and task (column), its mean episode score over `seeds` (n/a counts 0)."""
    return np.stack([score_matrix(card, tasks, seeds).mean(axis=0) for card in cards])


def _is_builtin(name: str, card: dict[str, Any]) -> bool:
    """A built-in spec's row: not a user factory, not a learned model, not a folded learned row."""
    from agents.specs import AGENT_KINDS

    kind = name.partition(":")[0].partition("@")[0]
    return "learned" not in card and kind in AGENT_KINDS and kind != "learned"


def best_builtin(doc: dict[str, Any], exclude: Sequence[str] = ()) -> str | None:
    """The built-in agent of `doc` with the highest board score (ties: the first name), or `None`."""
    names = [
        name
        for name, card in doc["agents"].items()
        if name not in exclude and _is_builtin(name, card) and math.isfinite(card["overall"]["score"]["mean"])
    ]
    return max(sorted(names), key=lambda n: doc["agents"][n]["overall"]["score"]["mean"], default=None)


def _interval(matrix: np.ndarray, statistic: Any) -> list[float]:
    return list(stratified_bootstrap_ci(matrix, statistic, _BOOTSTRAP))


def learned_statistics(
    matrix: np.ndarray, episodes: np.ndarray, baseline: np.ndarray | None = None
) -> dict[str, Any]:
    """The statistics of one algorithm's models (the module's docstring says which).

    Args:
        matrix: `M`, `(training seeds, tasks)`.
        episodes: Every episode's score, `(training seeds x environment seeds, tasks)`.
        baseline: The best built-in agent's task means, `(1, tasks)`, or `None`.

    Returns:
        `score` (mean, ci95), `iqm` (value, ci95), `episode_iqm` (value, ci95) and, with a baseline,
        `probability_of_improvement` (value, ci95).
    """
    out: dict[str, Any] = {
        "score": {"mean": float(matrix.mean()), "ci95": _interval(matrix, lambda m: float(m.mean()))},
        "iqm": {"value": iqm(matrix), "ci95": _interval(matrix, iqm)},
        "episode_iqm": {"value": iqm(episodes), "ci95": _interval(episodes, iqm)},
    }
    if baseline is not None:
        out["probability_of_improvement"] = {
            "value": probability_of_improvement(matrix, baseline),
            "ci95": _interval(matrix, lambda m: probability_of_improvement(m, baseline)),
        }
    return out


def _nanmean(values: Sequence[Any]) -> float | None:
    finite = [v for v in values if isinstance(v, int | float) and math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def _fold_tasks(
    cards: Sequence[dict[str, Any]], seeds_of_training: Sequence[int], tasks: Sequence[str]
) -> dict[str, Any]:
    """Per task: every model's episodes (tagged), and the metrics over the models' task means."""
    folded: dict[str, Any] = {}
    for name in tasks:
        runs = [(seed, card["tasks"][name]) for seed, card in zip(seeds_of_training, cards, strict=True)]
        ok = [(seed, t) for seed, t in runs if t["status"] == "ok"]
        if not ok:
            reason = runs[0][1].get("reason", "n/a for every training seed")
            folded[name] = {"status": "n/a", "reason": reason}
            continue
        # n/a for some models only: they count 0 in the score (as in M), and the task says which
        missing = [seed for seed, t in runs if t["status"] != "ok"]
        summary: dict[str, Any] = {
            "status": "ok",
            "episodes": [{**e, "training_seed": seed} for seed, t in ok for e in t["episodes"]],
        }
        for metric in _TASK_METRICS:
            values = np.array(
                [t[metric]["mean"] if t["status"] == "ok" else 0.0 for _, t in runs]
                if metric == "score"
                else [t[metric]["mean"] for _, t in ok],
                dtype=float,
            )
            interval = _interval(values, lambda m: float(m.mean()))
            summary[metric] = {"mean": float(values.mean()), "ci95": interval}
        for metric in _TASK_NAN_METRICS:
            summary[metric] = {"mean": _nanmean([t[metric]["mean"] for _, t in ok])}
        if "design" in ok[0][1]:
            summary["design"] = ok[0][1]["design"]
        for metric in ("quality_ok", "violations", "failures"):
            summary[metric] = int(sum(t[metric] for _, t in ok))
        if missing:
            summary["not_applicable_for"] = missing
        folded[name] = summary
    return folded


def _strip(card: dict[str, Any]) -> dict[str, Any]:
    """A per-seed card without its episodes (the folded card's tasks hold them, tagged)."""
    tasks = {name: {k: v for k, v in task.items() if k != "episodes"} for name, task in card["tasks"].items()}
    return {"overall": card["overall"], "tasks": tasks}


def fold_learned(
    doc: dict[str, Any], groups: Mapping[str, Sequence[str]], training_seeds: Mapping[str, Sequence[int]]
) -> dict[str, Any]:
    """`doc` with each algorithm's per-seed cards folded into one card named `learned_name(algo, T)`.

    Args:
        doc: A results document holding every spec of `groups` as an agent.
        groups: Per algorithm, its per-seed specs (in training-seed order).
        training_seeds: Per algorithm, the training seeds (`learned.training_seed`) of those specs.

    Returns:
        A new document; the folded card has the board's `overall` (its score, IQM and their intervals
        over training seeds), `tasks` (every episode, with `training_seed`) and `learned` (the algorithm,
        its training seeds, each model's card without episodes under `runs`, `matrix` (`M`), the
        statistics of `learned_statistics` and which built-in agent the improvement is over).

    Raises:
        ValueError: A spec of `groups` that `doc` does not hold.
    """
    parameters = doc["benchmark"]["parameters"]
    tasks = [t["name"] for t in parameters["tasks"]]
    seeds = list(parameters["seeds"])
    specs = [spec for group in groups.values() for spec in group]
    missing = [spec for spec in specs if spec not in doc["agents"]]
    if missing:
        raise ValueError(f"the results hold no row of {', '.join(missing)} to fold")
    best = best_builtin(doc, exclude=specs)
    baseline = None
    if best is not None:
        baseline = score_matrix(doc["agents"][best], tasks, seeds).mean(axis=0)[None, :]
    agents = {name: card for name, card in doc["agents"].items() if name not in specs}
    for algo, group in groups.items():
        cards = [doc["agents"][spec] for spec in group]
        seeds_of_training = [int(s) for s in training_seeds[algo]]
        if len(seeds_of_training) != len(cards):
            raise ValueError(f"{algo}: {len(cards)} models but {len(seeds_of_training)} training seeds")
        matrix = training_matrix(cards, tasks, seeds)
        episodes = np.concatenate([score_matrix(card, tasks, seeds) for card in cards])
        stats = learned_statistics(matrix, episodes, baseline)
        overall: dict[str, Any] = {
            "score": stats["score"],
            "iqm": stats["iqm"],
            "tasks": len(tasks),
            "training_seeds": len(cards),
        }
        for metric in _OVERALL_SUMS:
            overall[metric] = int(sum(card["overall"][metric] for card in cards))
        overall["applicable"] = min(card["overall"]["applicable"] for card in cards)
        for metric in _OVERALL_MEANS:
            overall[metric] = float(np.mean([card["overall"][metric] for card in cards]))
        for metric in _TASK_NAN_METRICS:
            overall[metric] = _nanmean([card["overall"].get(metric) for card in cards])
        learned = {
            "algo": algo,
            "training_seeds": seeds_of_training,
            "specs": list(group),
            "statistic": "rliable: one run per training seed, its task score the mean over the env seeds",
            "matrix": matrix.tolist(),
            "episode_iqm": stats["episode_iqm"],
            "best_builtin": best,
            "runs": [
                {"training_seed": seed, "agent": spec, **_strip(card)}
                for seed, spec, card in zip(seeds_of_training, group, cards, strict=True)
            ],
        }
        if "probability_of_improvement" in stats:
            learned["probability_of_improvement"] = stats["probability_of_improvement"]
        agents[learned_name(algo, len(cards))] = {
            "overall": overall,
            "tasks": _fold_tasks(cards, seeds_of_training, tasks),
            "learned": learned,
        }
    return {**doc, "agents": agents}
