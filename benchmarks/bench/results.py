"""The results file of `etmpc bench` (schema `RESULTS_SCHEMA`), its Markdown, and the paired comparison."""

from __future__ import annotations

import itertools
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench.scoring import bootstrap_ci
from benchmarks.bench.statistics import holm
from benchmarks.bench.tasks import BASELINE, TaskSet

__all__ = [
    "RESULTS_SCHEMA",
    "compare_markdown",
    "compare_results",
    "compared_agents_markdown",
    "designs_markdown",
    "learned_markdown",
    "load_results",
    "markdown",
    "merge_results",
    "pair_agents",
    "results_document",
    "seed_scores",
    "sign_flip_p",
    "validate_results",
]

#: The version of the results file's layout (independent of the task set's version).
RESULTS_SCHEMA = "etmpc-bench-results/1"


# -- results file ------------------------------------------------------------------------------------------
def results_document(taskset: TaskSet, cards: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The results as JSON data (schema `RESULTS_SCHEMA`, documented in `docs/benchmark.md`)."""
    import etmpc_gym

    return {
        "schema": RESULTS_SCHEMA,
        "benchmark": {
            "name": taskset.name,
            "hash": taskset.content_hash(),
            "parameters": taskset.parameters(),
        },
        "package_version": etmpc_gym.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "agents": cards,
    }


def validate_results(doc: Any, where: str = "results") -> dict[str, Any]:
    """Check a results document against `RESULTS_SCHEMA`.

    Raises:
        ValueError: Another schema, a missing or mistyped field; the message names it.
    """

    def need(container: Any, key: str, kind: type | tuple[type, ...], path: str) -> Any:
        if not isinstance(container, dict) or key not in container:
            raise ValueError(f"{where}: missing field {path}{key}")
        if not isinstance(container[key], kind):
            raise ValueError(f"{where}: field {path}{key} is not a {getattr(kind, '__name__', kind)}")
        return container[key]

    if not isinstance(doc, dict) or doc.get("schema") != RESULTS_SCHEMA:
        found = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{where}: not an {RESULTS_SCHEMA} document (schema {found!r})")
    bench_ = need(doc, "benchmark", dict, "")
    need(bench_, "name", str, "benchmark.")
    need(bench_, "hash", str, "benchmark.")
    parameters = need(bench_, "parameters", dict, "benchmark.")
    seeds = need(parameters, "seeds", list, "benchmark.parameters.")
    task_names = [t["name"] for t in need(parameters, "tasks", list, "benchmark.parameters.")]
    for agent, card in need(doc, "agents", dict, "").items():
        path = f"agents.{agent}."
        overall = need(card, "overall", dict, path)
        need(need(overall, "score", dict, path + "overall."), "mean", (int, float), path + "overall.score.")
        tasks = need(card, "tasks", dict, path)
        for name in task_names:
            task = need(tasks, name, dict, path + "tasks.")
            status = need(task, "status", str, f"{path}tasks.{name}.")
            if status == "n/a":
                need(task, "reason", str, f"{path}tasks.{name}.")
            elif status == "ok":
                episodes = need(task, "episodes", list, f"{path}tasks.{name}.")
                if "learned" in card:  # a learned row over training seeds: every model, every seed
                    trained = need(card["learned"], "training_seeds", list, path + "learned.")
                    skipped = task.get("not_applicable_for", [])
                    expected = sorted((s, t) for t in trained if t not in skipped for s in seeds)
                    found = sorted((e.get("seed"), e.get("training_seed")) for e in episodes)
                    if found != expected:
                        raise ValueError(
                            f"{where}: {path}tasks.{name}.episodes do not cover the seeds {seeds} of every "
                            f"training seed {trained}"
                        )
                elif sorted(e.get("seed") for e in episodes) != sorted(seeds):
                    raise ValueError(f"{where}: {path}tasks.{name}.episodes do not cover the seeds {seeds}")
            else:
                raise ValueError(f"{where}: {path}tasks.{name}.status must be 'ok' or 'n/a', got {status!r}")
    return doc


def load_results(path: Path | str) -> dict[str, Any]:
    """Read and validate a results file.

    Raises:
        ValueError: The file is missing, not JSON, or not a valid results document.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as err:
        raise ValueError(f"cannot read results file {path} ({err.strerror or err})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"results file {path} is not JSON ({err})") from None
    return validate_results(doc, str(path))


def merge_results(previous: Path | str, doc: dict[str, Any]) -> tuple[dict[str, Any], list[str], str | None]:
    """`doc` with the agents of the results file `previous` that `doc` does not hold (same benchmark only).

    So that benching a second agent into a folder keeps the first agent's row in its `bench.json`. An agent
    `doc` holds replaces its earlier row.

    Returns:
        The merged document, the names of the agents kept from `previous`, and why nothing was kept from
        an existing `previous` (another benchmark, or not a valid results file), else `None`.
    """
    previous = Path(previous)
    if not previous.exists():
        return doc, [], None
    try:
        old = load_results(previous)
    except ValueError as err:
        return doc, [], f"{previous} was replaced: {err}"
    ours, theirs = doc["benchmark"], old["benchmark"]
    if (theirs["name"], theirs["hash"]) != (ours["name"], ours["hash"]):
        return (
            doc,
            [],
            (
                f"{previous} held results of {theirs['name']} (hash {theirs['hash']}), not of {ours['name']} "
                f"(hash {ours['hash']}): replaced"
            ),
        )
    kept = [name for name in old["agents"] if name not in doc["agents"]]
    merged = dict(doc, agents={**{n: old["agents"][n] for n in kept}, **doc["agents"]})
    return merged, kept, None


# -- Markdown ----------------------------------------------------------------------------------------------
def _ci(stat: dict[str, Any], digits: int = 1) -> str:
    low, high = stat["ci95"]
    return f"{stat['mean']:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _iqm(overall: dict[str, Any]) -> str:
    stat = overall.get("iqm")  # results files written before the IQM have none
    if stat is None:
        return "-"
    return _ci({"mean": stat["value"], "ci95": stat["ci95"]})


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def _pct(value: Any) -> str:
    return f"{value:.1f} %" if _finite(value) else "-"


def _fraction(value: Any) -> str:
    return f"{value:.3g}" if _finite(value) else "-"


def designs_markdown(doc: dict[str, Any]) -> str:
    """Per task, the NMPC design the baseline ran: tightening, robust bound, certificate, fallback."""
    card = doc["agents"].get(BASELINE) or next(iter(doc["agents"].values()))
    lines = [
        "| task | tightening | robust bound | certificate | covers the assumed bound | note |",
        "|---|---|---|---|---|---|",
    ]
    for name, task in card["tasks"].items():
        design = task.get("design") if task["status"] == "ok" else None
        if design is None:
            continue
        bound = design.get("robust_bound")
        lines.append(
            f"| {name} | {design['tightening']} | {'-' if bound is None else f'{bound:.3g}'} | "
            f"{design['certificate']} | {'yes' if design['covers'] else 'no'} | "
            f"{design.get('fallback', '')} |"
        )
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


def _interval(stat: dict[str, Any], digits: int = 1) -> str:
    low, high = stat["ci95"]
    return f"{stat['value']:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def learned_markdown(doc: dict[str, Any]) -> str:
    """Per learned row over training seeds: its statistics and one line per training seed (else empty).

    The statistics are those of `benchmarks.bench.learned_scores` (one run per training seed).
    """
    lines: list[str] = []
    for name, card in doc["agents"].items():
        learned = card.get("learned")
        if learned is None:
            continue
        o = card["overall"]
        text = (
            f"`{name}`: {len(learned['training_seeds'])} models, training seeds "
            f"{', '.join(str(s) for s in learned['training_seeds'])}. Across training seeds (one run per "
            f"training seed, its task score the mean over the environment seeds; 95 % stratified bootstrap "
            f"over training seeds within each task): score {_ci(o['score'])}, IQM "
            f"{_interval({'value': o['iqm']['value'], 'ci95': o['iqm']['ci95']})}; IQM of every episode "
            f"{_interval(learned['episode_iqm'])}."
        )
        improvement = learned.get("probability_of_improvement")
        if improvement is not None:
            text += (
                f" Probability of improvement over the best built-in agent `{learned['best_builtin']}`: "
                f"{_interval(improvement, 2)}."
            )
        lines += [
            "",
            text,
            "",
            "| training seed | agent | score [95 % CI] | IQM [95 % CI] | solves saved | cost ratio | "
            "ultimate-bound ratio | episodes at periodic quality | violations | failures | tasks run |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for run in learned["runs"]:
            r = run["overall"]
            lines.append(
                f"| {run['training_seed']} | `{run['agent']}` | {_ci(r['score'])} | {_iqm(r)} | "
                f"{r['solves_saved_pct']:.1f} % | {r['cost_ratio']:.4f} | {r['bound_ratio']:.2f} | "
                f"{r['quality_ok']} / {r['episodes']} | {r['violations']} | {r['failures']} | "
                f"{r['applicable']} / {r['tasks']} |"
            )
    if not lines:
        return ""
    return (
        "\n".join(["Learned baselines over training seeds (the board's row is their aggregate):", *lines])
        + "\n"
    )


def markdown(doc: dict[str, Any]) -> str:
    """The scoreboard (one row per agent) and every agent's scorecard per task."""
    bench_ = doc["benchmark"]
    agents = sorted(doc["agents"].items(), key=lambda kv: -kv[1]["overall"]["score"]["mean"])
    lines = [
        f"Benchmark `{bench_['name']}` (hash `{bench_['hash']}`), "
        f"{len(bench_['parameters']['seeds'])} seeds, {bench_['parameters']['steps']} steps.",
        "",
        "| agent | score [95 % CI] | IQM [95 % CI] | solves saved | measurements saved | cost ratio | "
        "ultimate-bound ratio | episodes at periodic quality | violations | failures | solve ms | check ms | "
        "trigger / saved solve time | tasks run |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, card in agents:
        o = card["overall"]
        lines.append(
            f"| `{name}` | {_ci(o['score'])} | {_iqm(o)} | {o['solves_saved_pct']:.1f} % | "
            f"{_pct(o.get('measurements_saved_pct'))} | {o['cost_ratio']:.4f} | "
            f"{o['bound_ratio']:.2f} | {o['quality_ok']} / {o['episodes']} | {o['violations']} | "
            f"{o['failures']} | {o['solve_ms']:.2f} | {o['check_ms']:.3f} | "
            f"{_fraction(o.get('trigger_fraction'))} | {o['applicable']} / {o['tasks']} |"
        )
    lines += ["", "Per task (score [95 % CI], solves saved, cost ratio, ultimate-bound ratio):", ""]
    names = [t["name"] for t in bench_["parameters"]["tasks"]]
    lines.append("| agent | " + " | ".join(names) + " |")
    lines.append("|---|" + "---|" * len(names))
    for name, card in agents:
        row = []
        for task in names:
            t = card["tasks"][task]
            if t["status"] != "ok":
                row.append("n/a")
                continue
            row.append(
                f"{_ci(t['score'])}; {t['solves_saved_pct']['mean']:.0f} %, "
                f"{t['cost_ratio']['mean']:.3f}, {t['bound_ratio']['mean']:.2f}"
            )
        lines.append(f"| `{name}` | " + " | ".join(row) + " |")
    learned = learned_markdown(doc)
    if learned:
        lines += ["", learned.rstrip("\n")]
    designs = designs_markdown(doc)
    if designs:
        lines += ["", "The NMPC's design per task (periodic NMPC's cells):", "", designs.rstrip("\n")]
    return "\n".join(lines) + "\n"


# -- comparison of two results files -----------------------------------------------------------------------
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
