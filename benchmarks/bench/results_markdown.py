"""The Markdown of one `etmpc bench` results document.

The scoreboard, the per-task table, the learned baselines' rows over training seeds and the NMPC's design
per task.
"""

from __future__ import annotations

import math
from typing import Any

from benchmarks.bench.tasks import BASELINE

__all__ = ["designs_markdown", "learned_markdown", "markdown"]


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
