"""The comparison's report: its rows, aggregates over the seeds, the Markdown table and the Pareto figure.

`benchmarks.compare` runs the scenario set on the benchmark's runner; `comparison_rows` joins each episode's
metrics (the cells' rows) with its score against periodic NMPC (the results document's scorecards), one
row per (robot, disturbance, seed, agent), and the rest of this module turns them into what
`etmpc compare` writes beside the results document.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench.tasks import BASELINE
from benchmarks.checks import parse_disturbance
from benchmarks.sweep import atomic_output

__all__ = ["aggregate", "comparison_rows", "guarantee", "markdown", "pareto"]

#: What a comparison row takes from the episode's score (`benchmarks.bench.scoring.score_episode`).
_SCORED = ("solves_saved_pct", "measurements_saved_pct", "cost_ratio", "bound_ratio", "score", "quality_ok")


def comparison_rows(
    taskset: Any, results: dict[str, dict[str, dict]], doc: dict[str, Any], disturbances: dict[str, str]
) -> list[dict[str, Any]]:
    """One row per (robot, disturbance, seed, agent) of the tasks the baseline ran.

    Args:
        taskset: The scenario set (`benchmarks.bench.scenarios.compare_taskset`).
        results: The cells' results per agent and task (`benchmarks.bench.run.run_agents`).
        doc: Their results document (`benchmarks.bench.run.score_results`).
        disturbances: The disturbance spec of each task name, as given on the command line.
    """
    rows = []
    for task in taskset.tasks:
        for agent, cells in results.items():
            cell, card = cells[task.name], doc["agents"][agent]["tasks"][task.name]
            if cell["status"] != "ok":
                continue
            design = cell.get("design", {})
            scored = {e["seed"]: e for e in card["episodes"]}
            base_steps = {e["seed"]: e["steps"] for e in results[BASELINE][task.name]["episodes"]}
            for episode in cell["episodes"]:
                row = {"robot": task.robot, "disturbance": disturbances[task.name], "seed": episode["seed"]}
                row |= {"agent": agent, "robust_bound": design.get("robust_bound", math.nan)}
                row |= {"certificate": design.get("certificate", "")}
                row |= {k: v for k, v in episode.items() if k != "seed"}
                row |= {k: scored[episode["seed"]][k] for k in _SCORED}
                row["unequal_length"] = episode["steps"] != base_steps[episode["seed"]]
                rows.append(row)
    return rows


def _front_label(spec: str) -> str:
    """Short label of a learned agent on the figure: its directory name (`best`/`final`: the run's)."""
    path = Path(spec.partition(":")[2].partition("@")[0])
    if path.suffix == ".zip":
        path = path.parent
    if path.name in ("best", "final") and path.parent.name:
        path = path.parent
    return path.name or str(path)


def guarantee(row: dict[str, Any]) -> str:
    """The disturbance bound beside the robust-feasibility bound, e.g. `(0.01 <= robust bound 0.038)`."""
    _, gamma = parse_disturbance(row["disturbance"])
    bound = row.get("robust_bound", math.nan)
    bound = math.nan if bound is None else bound
    gamma = gamma or 0.0
    holds = gamma <= bound
    return f"({gamma:g} {'<=' if holds else '>'} robust bound {bound:.2g}{'' if holds else ': no guarantee'})"


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Means over seeds per (robot, disturbance, agent)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in rows:
        groups[(row["robot"], row["disturbance"], row["agent"])].append(row)
    out = []
    for (robot, disturbance, agent), members in groups.items():
        mean = {"robot": robot, "disturbance": disturbance, "agent": agent, "seeds": len(members)}
        for key in members[0]:
            if key not in mean and isinstance(members[0][key], int | float) and key != "seed":
                mean[key] = float(np.mean([m[key] for m in members]))
        out.append(mean)
    return out


def markdown(table: list[dict[str, Any]]) -> str:
    """The comparison table in Markdown."""
    lines = [
        "| robot | disturbance | agent | episode length | solves | saved vs periodic | cost ratio | RMSE | "
        "ultimate bound | violations | max violation | solve ms (mean / p95) | check ms per step | "
        "failures | steps between solves (mean / min) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        cells = [
            r["robot"],
            f"{r['disturbance']} {guarantee(r)}" if "robust_bound" in r else r["disturbance"],
            r["agent"],
            f"{r['steps']:.0f}",
            f"{r['solves']:.1f}",
            # per step when the episode's length differs from periodic's (`summarize`), marked *
            f"{r['solves_saved_pct']:.1f} %{' *' if r.get('unequal_length') else ''}",
            f"{r['cost_ratio']:.4f}{' *' if r.get('unequal_length') else ''}",
            f"{r['rmse']:.3f}",
            f"{r['ultimate_bound']:.2e}",
            f"{r['violations']:.1f}",
            f"{r['max_violation']:.2e}",
            f"{1e3 * r['solve_time_mean']:.2f} / {1e3 * r['solve_time_p95']:.2f}",
            f"{1e3 * r['check_time_mean']:.3f}",
            f"{r['solve_failures']:.1f}",
            f"{r['mean_steps_between_solves']:.2f} / {r['min_steps_between_solves']:.0f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if any(r.get("unequal_length") for r in table):
        lines += ["", "\\* an episode of another length than periodic NMPC's: compared per step."]
    return "\n".join(lines) + "\n"


def pareto(table: list[dict[str, Any]], path: Path) -> None:
    """Solves against the cost ratio to periodic NMPC, one marker per agent, one panel per scenario.

    Learned agents (`learned:PATH`) are drawn as one front, a line through their points sorted by solves,
    each annotated with its model's directory name. Every agent keeps its marker and colour across panels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({(r["robot"], r["disturbance"]) for r in table})
    columns = min(3, len(scenarios))
    rows_ = math.ceil(len(scenarios) / columns)
    fig, axes = plt.subplots(rows_, columns, figsize=(5.0 * columns, 4.0 * rows_), squeeze=False)
    for ax in axes.flat[len(scenarios) :]:
        ax.set_visible(False)
    agents = sorted({r["agent"] for r in table if not r["agent"].startswith("learned:")})
    markers, colours = "osD^v<>ph*XP", plt.get_cmap("tab20").colors
    style = {a: (markers[i % len(markers)], colours[i % len(colours)]) for i, a in enumerate(agents)}
    for ax, (robot, disturbance) in zip(axes.flat, scenarios, strict=False):
        front = sorted(
            (r["solves"], r["cost_ratio"], _front_label(r["agent"]))
            for r in table
            if (r["robot"], r["disturbance"]) == (robot, disturbance) and r["agent"].startswith("learned:")
        )
        if front:
            ax.plot([f[0] for f in front], [f[1] for f in front], "k-x", label="learned", markersize=8)
            for i, (solves, ratio, label) in enumerate(front):  # alternate sides: neighbours do not overlap
                offset = (4, 4) if i % 2 == 0 else (4, -10)
                ax.annotate(label, (solves, ratio), fontsize=6, xytext=offset, textcoords="offset points")
        for i, agent in enumerate(agents):
            for r in table:
                if (r["robot"], r["disturbance"], r["agent"]) == (robot, disturbance, agent):
                    marker, colour = style[agent]
                    # Hollow markers, larger for the earlier agents: agents on the same point stay visible.
                    size = max(13 - 1.5 * i, 4)
                    ax.plot(
                        r["solves"],
                        r["cost_ratio"],
                        marker,
                        color=colour,
                        label=agent,
                        markersize=size,
                        fillstyle="none",
                        markeredgewidth=1.4,
                    )
        ax.set_xlabel("solves per episode")
        ax.set_ylabel("closed-loop cost / periodic NMPC's")
        ax.set_title(f"{robot}, {disturbance}")
        ax.grid(alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(5, len(labels)), fontsize=8)
    legend_inches = 0.3 + 0.22 * math.ceil(len(labels) / 5)
    fig.tight_layout(rect=(0, legend_inches / fig.get_figheight(), 1, 1))
    with atomic_output(path) as partial:
        fig.savefig(partial, dpi=110, format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)
