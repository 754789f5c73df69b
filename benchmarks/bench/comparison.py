"""The paired comparison of two `etmpc bench` results files.

Which agents pair, the score differences per task and overall (sign-flip test, Holm across tasks,
bootstrap interval), and their Markdown.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from benchmarks.bench.results_markdown import _ci
from benchmarks.bench.scoring import bootstrap_ci
from benchmarks.bench.statistics import holm
from benchmarks.bench.tasks import BASELINE

__all__ = [
    "compare_markdown",
    "compare_results",
    "compared_agents_markdown",
    "pair_agents",
    "seed_scores",
    "sign_flip_p",
]


def sign_flip_p(differences: np.ndarray, samples: int = 20000, seed: int = 0) -> float:
    """Two-sided p-value of the paired sign-flip (randomisation) test of a zero mean difference.

    Exact (every sign pattern) for up to 16 pairs, else `samples` random patterns. With n pairs the
    smallest possible p is `2 / 2^n` (1/16 for 5 seeds).
    """
    d = np.asarray(differences, dtype=float)
    d = d[np.isfinite(d)]
    if len(d) == 0 or not np.any(d):
        return 1.0
    observed = abs(d.mean())
    if len(d) <= 16:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=len(d))))
    else:
        signs = np.random.default_rng(seed).choice((1.0, -1.0), (samples, len(d)))
    means = np.abs(signs @ d / len(d))
    return float(np.mean(means >= observed - 1e-12))


def pair_agents(a: dict[str, Any], b: dict[str, Any]) -> tuple[list[tuple[str, str]], list[str], list[str]]:
    """Which agents of two results files are compared: `(pairs, only in A, only in B)`.

    An agent in both files is paired with itself. The agents of one file that are not in the other and are
    not the baseline (`periodic:1`, in every file) are paired with every such agent of the other file, so
    that two user triggers benched into two folders compare with each other. What is left over (an agent of
    one file when the other has no unmatched agent) is returned, never dropped silently.
    """
    names_a, names_b = sorted(a["agents"]), sorted(b["agents"])
    common = [n for n in names_a if n in b["agents"]]
    only_a = [n for n in names_a if n not in b["agents"] and n != BASELINE]
    only_b = [n for n in names_b if n not in a["agents"] and n != BASELINE]
    pairs = [(n, n) for n in common] + list(itertools.product(only_a, only_b))
    if only_a and only_b:
        return pairs, [], []
    return pairs, only_a, only_b


def compare_results(a: dict[str, Any], b: dict[str, Any]) -> list[dict[str, Any]]:
    """Score differences B - A per agent pair, per task and overall, paired over seeds.

    Each row has the sign-flip test's `p_value` and, per task, `p_holm`: Holm-adjusted across the tasks the
    pair compares; `significant` uses the adjusted p (the overall row is one test of its own).

    The pairs are those of `pair_agents`: the agents both files hold, and every agent only A holds with
    every agent only B holds (the baseline aside). Per task the pairs are the seeds; overall they are every
    (task, seed) episode both ran (n/a tasks left out).

    Raises:
        ValueError: The files are of different benchmarks (name or hash).
    """
    ba, bb = a["benchmark"], b["benchmark"]
    if (ba["name"], ba["hash"]) != (bb["name"], bb["hash"]):
        raise ValueError(
            f"the results are of different benchmarks ({ba['name']} {ba['hash']} vs {bb['name']} "
            f"{bb['hash']}): only results of the same task set compare"
        )
    pairs = pair_agents(a, b)[0]
    rows = []
    tasks = [t["name"] for t in ba["parameters"]["tasks"]]
    for name_a, name_b in pairs:
        all_d: list[float] = []
        for task in tasks:
            ta, tb = a["agents"][name_a]["tasks"][task], b["agents"][name_b]["tasks"][task]
            if ta["status"] != "ok" or tb["status"] != "ok":
                continue
            sa, sb = seed_scores(ta), seed_scores(tb)
            d = np.array([score - sa[seed] for seed, score in sb.items() if seed in sa])
            all_d.extend(d.tolist())
            rows.append(_difference(name_a, name_b, task, ta["score"]["mean"], tb["score"]["mean"], d))
        oa, ob = a["agents"][name_a]["overall"], b["agents"][name_b]["overall"]
        rows.append(
            _difference(name_a, name_b, "overall", oa["score"]["mean"], ob["score"]["mean"], np.array(all_d))
        )
    _adjust(rows)
    return rows


def seed_scores(task: dict[str, Any]) -> dict[int, float]:
    """A task's score per environment seed; a learned row's is the mean over its training seeds."""
    scores: dict[int, list[float]] = {}
    for episode in task["episodes"]:
        scores.setdefault(episode["seed"], []).append(episode["score"])
    return {seed: float(np.mean(values)) for seed, values in scores.items()}


def _adjust(rows: list[dict[str, Any]]) -> None:
    """Holm-adjust the per-task p-values of each agent pair across the tasks it compares (in place).

    The overall row is its own test and keeps its p-value. A per-task difference is significant when its
    adjusted p is below 0.05 and its interval excludes 0.
    """
    pairs: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        if row["task"] != "overall":
            pairs.setdefault((row["agent_a"], row["agent_b"]), []).append(row)
    for members in pairs.values():
        for row, adjusted in zip(members, holm([r["p_value"] for r in members]), strict=True):
            row["p_holm"] = adjusted
            low, high = row["ci95"]
            row["significant"] = bool(adjusted < 0.05 and (low > 0 or high < 0))
    for row in rows:
        row.setdefault("p_holm", row["p_value"])


def compared_agents_markdown(a: dict[str, Any], b: dict[str, Any]) -> str:
    """The scoreboard rows of the agents `pair_agents` compares, each from its own file, and the leftovers."""
    pairs, only_a, only_b = pair_agents(a, b)
    lines = [
        "| file | agent | score [95 % CI] | solves saved | episodes at periodic quality | tasks run |",
        "|---|---|---|---|---|---|",
    ]
    for label, doc, names in (("A", a, [p[0] for p in pairs]), ("B", b, [p[1] for p in pairs])):
        for name in dict.fromkeys(names):
            o = doc["agents"][name]["overall"]
            lines.append(
                f"| {label} | `{name}` | {_ci(o['score'])} | {o['solves_saved_pct']:.1f} % | "
                f"{o['quality_ok']} / {o['episodes']} | {o['applicable']} / {o['tasks']} |"
            )
    for label, names, other in (("A", only_a, "B"), ("B", only_b, "A")):
        if names:
            lines.append("")
            lines.append(
                f"Not compared (only in {label}, and {other} holds no agent of its own beside the baseline): "
                + ", ".join(f"`{n}`" for n in names)
            )
    return "\n".join(lines) + "\n"


def _difference(name_a: str, name_b: str, task: str, mean_a: float, mean_b: float, d: np.ndarray) -> dict:
    low, high = bootstrap_ci(d) if len(d) else (math.nan, math.nan)
    p = sign_flip_p(d)
    return {
        "agent_a": name_a,
        "agent_b": name_b,
        "task": task,
        "score_a": mean_a,
        "score_b": mean_b,
        "difference": float(d.mean()) if len(d) else math.nan,
        "ci95": [low, high],
        "pairs": len(d),
        "p_value": p,
        "significant": bool(p < 0.05 and (low > 0 or high < 0)),
    }


def compare_markdown(rows: list[dict[str, Any]]) -> str:
    """The differences as a Markdown table."""
    lines = [
        "| agent A | agent B | task | score A | score B | B - A [95 % CI] | pairs | p (sign-flip) | "
        "p (Holm, across tasks) | |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        low, high = r["ci95"]
        lines.append(
            f"| `{r['agent_a']}` | `{r['agent_b']}` | {r['task']} | "
            f"{r['score_a']:.1f} | {r['score_b']:.1f} | "
            f"{r['difference']:+.1f} [{low:+.1f}, {high:+.1f}] | {r['pairs']} | {r['p_value']:.3g} | "
            f"{r.get('p_holm', r['p_value']):.3g} | {'significant' if r['significant'] else ''} |"
        )
    return "\n".join(lines) + "\n"
