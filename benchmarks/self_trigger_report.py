"""The self-trigger benchmark's report: dominance over the fixed schedules, the table, the figures.

`benchmarks.self_trigger.benchmark` gives one row per agent (means over seeds against `BASELINE`). Here
the rows become the report: each row's `family` (a fixed schedule, a certified self-trigger, a learned one
or an event-triggered agent), which self-triggers `dominates` each fixed schedule and the best one within
`TARGET` (`frontier_summary`), the learned self-triggers' spread over their training seeds
(`learned_summary`), the Markdown table (`markdown`), and `report_text`, which joins them into the text that
`write_report` writes as `self_trigger.md` beside `self_trigger.json` and the figures (`figures`:
`frontier.png`, measurements saved against the ultimate-bound ratio, and `holds.png`, the hold length
along one episode).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.self_trigger_scenario import BASELINE

__all__ = [
    "TARGET",
    "dominates",
    "family",
    "figures",
    "frontier_summary",
    "learned_summary",
    "markdown",
    "report_text",
    "short_name",
    "write_report",
]

#: The issue's target: at a UB ratio <= 1.6, >= 60 % of the measurements saved at a cost ratio <= 1.01.
TARGET = {"ultimate_bound_ratio": 1.6, "measurements_saved_pct": 60.0, "cost_ratio": 1.01}


def family(text: str, self_triggered: bool) -> str:
    """`fixed` (`every:K`), `self` (a certified self-trigger), `learned` or `event` (measures every step)."""
    kind = text.partition(":")[0]
    if kind == "every":
        return "fixed"
    if kind == "learned":
        return "learned"
    return "self" if self_triggered else "event"


def dominates(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """`a` saves at least `b`'s measurements at no larger UB ratio or cost ratio, one of them strictly."""
    keys = (("measurements_saved_pct", 1), ("ultimate_bound_ratio", -1), ("cost_ratio", -1))
    at_least = all(sign * (a[k] - b[k]) >= 0 for k, sign in keys)
    return at_least and any(sign * (a[k] - b[k]) > 0 for k, sign in keys)


def frontier_summary(rows: list[dict[str, Any]]) -> list[str]:
    """Per scenario: which self-triggers dominate each fixed schedule, and the target's best candidate."""
    lines = []
    for robot, task in sorted({(r["robot"], r["task"]) for r in rows}):
        group = [r for r in rows if r["robot"] == robot and r["task"] == task]
        selfs = [r for r in group if r["family"] == "self"]
        for fixed in (r for r in group if r["family"] == "fixed" and r["agent"] != BASELINE):
            winners = [s["agent"] for s in selfs if dominates(s, fixed)]
            lines.append(f"{robot} {task}: {fixed['agent']} dominated by {', '.join(winners) or 'none'}")
        eligible = [
            r
            for r in selfs
            if r["ultimate_bound_ratio"] <= TARGET["ultimate_bound_ratio"]
            and r["cost_ratio"] <= TARGET["cost_ratio"]
            and r["violations"] == 0
        ]
        if eligible:
            best = max(eligible, key=lambda r: r["measurements_saved_pct"])
            met = best["measurements_saved_pct"] >= TARGET["measurements_saved_pct"] and (
                best["solves_saved_pct"] >= TARGET["measurements_saved_pct"]
            )
            lines.append(
                f"{robot} {task}: target (UB <= 1.6x, cost <= 1.01x, 0 violations, >= 60 % saved): best "
                f"{best['agent']} saves {best['measurements_saved_pct']:.1f} % at UB "
                f"{best['ultimate_bound_ratio']:.2f}x, cost {best['cost_ratio']:.4f}x: "
                f"{'met' if met else 'not met'}"
            )
        else:
            lines.append(f"{robot} {task}: target: no self-trigger within UB <= 1.6x and cost <= 1.01x")
    return lines


def learned_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The learned self-triggers' spread over their training seeds: one row per scenario (mean, min, max)."""
    out = []
    for robot, task in sorted({(r["robot"], r["task"]) for r in rows}):
        learned = [r for r in rows if (r["robot"], r["task"]) == (robot, task) and r["family"] == "learned"]
        if not learned:
            continue
        row: dict[str, Any] = {
            "robot": robot,
            "task": task,
            "agent": f"learned PPO ({len(learned)} training seeds)",
            "family": "learned",
            "seeds": learned[0]["seeds"],
        }
        for key in (
            "solves_saved_pct",
            "measurements_saved_pct",
            "cost_ratio",
            "ultimate_bound_ratio",
        ):
            values = [r[key] for r in learned]
            row[key] = float(np.mean(values))
            row[key + "_range"] = (float(np.min(values)), float(np.max(values)))
        row["ultimate_bound_ratio_max"] = max(r["ultimate_bound_ratio_max"] for r in learned)
        row["violations"] = int(sum(r["violations"] for r in learned))
        out.append(row)
    return out


def short_name(agent: str, width: int = 28) -> str:
    """A plot label: a learned model by its run folder's name (`ppo_two_link_fixed_seed0`), else the spec."""
    if agent.startswith("learned:"):
        path = Path(agent.removeprefix("learned:").partition("@")[0])
        return (path.parent.name if path.name in ("best", "final") else path.name)[:width]
    return agent[:width]


def markdown(rows: list[dict[str, Any]], header: str) -> str:
    """The table of rows."""
    lines = [
        header,
        "",
        "| robot | task | agent | solves saved % | measurements saved % | cost ratio | UB ratio (max) | "
        "viol. | seeds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['robot']} | {r['task']} | {r['agent']} | {r['solves_saved_pct']:.1f} | "
            f"{r['measurements_saved_pct']:.1f} | {r['cost_ratio']:.4f} | "
            f"{r['ultimate_bound_ratio']:.2f} ({r['ultimate_bound_ratio_max']:.2f}) | {r['violations']} | "
            f"{r['seeds']} |"
        )
    return "\n".join(lines) + "\n"


#: Marker and colour of each family in the frontier plot.
_STYLE = {
    "fixed": ("s", "tab:gray"),
    "event": ("^", "tab:orange"),
    "self": ("o", "tab:blue"),
    "learned": ("x", "tab:red"),
}


def figures(rows: list[dict[str, Any]], holds: dict[str, dict[str, list[int]]], out: Path) -> None:
    """`frontier.png` and `holds.png` (skipped without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - optional
        return
    scenarios = sorted({(r["robot"], r["task"]) for r in rows})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4.8), squeeze=False)
    for ax, (robot, task) in zip(axes[0], scenarios, strict=True):
        group = [r for r in rows if (r["robot"], r["task"]) == (robot, task)]
        fixed = sorted((r for r in group if r["family"] == "fixed"), key=lambda r: r["ultimate_bound_ratio"])
        ax.plot(
            [r["ultimate_bound_ratio"] for r in fixed],
            [r["measurements_saved_pct"] for r in fixed],
            color="tab:gray",
            lw=1,
            zorder=1,
        )
        for name, (marker, colour) in _STYLE.items():
            members = [r for r in group if r["family"] == name]
            if not members:
                continue
            ax.scatter(
                [r["ultimate_bound_ratio"] for r in members],
                [r["measurements_saved_pct"] for r in members],
                marker=marker,
                color=colour,
                label={"fixed": "fixed schedule", "event": "event-triggered", "self": "self-triggered"}.get(
                    name, "learned self-trigger"
                ),
                zorder=2,
            )
            for r in members:
                if "ultimate_bound_ratio_range" in r:  # the learned spread: min..max over training seeds
                    (x0, x1), (y0, y1) = r["ultimate_bound_ratio_range"], r["measurements_saved_pct_range"]
                    x, y = r["ultimate_bound_ratio"], r["measurements_saved_pct"]
                    spread = {"xerr": [[x - x0], [x1 - x]], "yerr": [[y - y0], [y1 - y]]}
                    ax.errorbar(x, y, **spread, color=colour, lw=0.8)
                ax.annotate(
                    f"{short_name(r['agent'])} ({r['cost_ratio']:.4f}x)",
                    (r["ultimate_bound_ratio"], r["measurements_saved_pct"]),
                    fontsize=6,
                )
        ax.axvline(TARGET["ultimate_bound_ratio"], color="k", ls=":", lw=0.8)
        ax.axhline(TARGET["measurements_saved_pct"], color="k", ls=":", lw=0.8)
        ax.set_xlabel("ultimate bound / periodic's")
        ax.set_ylabel("measurements saved vs periodic (%)")
        ax.set_title(f"{robot}, {task} (cost ratio in brackets)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "frontier.png", dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(8, 3 * len(scenarios)), squeeze=False)
    for ax, (robot, task) in zip(axes[:, 0], scenarios, strict=True):
        for agent, ks in holds.get(f"{robot}/{task}", {}).items():
            if not agent.startswith("every"):
                t = np.concatenate([[0], np.cumsum(ks)[:-1]])
                ax.step(t, ks, where="post", label=agent[:40])
        ax.set_xlabel("step")
        ax.set_ylabel("hold k")
        ax.set_title(f"{robot}, {task}: hold length at each solve (first seed)")
        if ax.get_lines():
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "holds.png", dpi=120)
    plt.close(fig)


def report_text(rows: list[dict[str, Any]], header: str) -> tuple[str, list[dict[str, Any]]]:
    """The report's text (the table, the learned spread, the frontier) and the learned summary's rows."""
    text = markdown(rows, header)
    summary = learned_summary(rows)
    if summary:
        text += (
            "\n"
            + "\n".join(
                f"{r['robot']} {r['task']}: {r['agent']}: "
                f"measurements saved {r['measurements_saved_pct']:.1f} % "
                f"({r['measurements_saved_pct_range'][0]:.1f}..{r['measurements_saved_pct_range'][1]:.1f}), "
                f"cost ratio {r['cost_ratio']:.4f} "
                f"({r['cost_ratio_range'][0]:.4f}..{r['cost_ratio_range'][1]:.4f}), "
                f"UB ratio {r['ultimate_bound_ratio']:.2f} ({r['ultimate_bound_ratio_range'][0]:.2f}.."
                f"{r['ultimate_bound_ratio_range'][1]:.2f})"
                for r in summary
            )
            + "\n"
        )
    text += "\n" + "\n".join(frontier_summary(rows)) + "\n"
    return text, summary


def write_report(
    text: str,
    rows: list[dict[str, Any]],
    summary: list[dict[str, Any]],
    holds: dict[str, dict[str, list[int]]],
    out: Path,
) -> None:
    """Write `self_trigger.md` (`text`), `self_trigger.json` (rows, learned summary, holds), the figures."""
    (out / "self_trigger.md").write_text(text)
    (out / "self_trigger.json").write_text(
        json.dumps({"rows": rows, "learned": summary, "holds": holds}, indent=2)
    )
    figures(rows + summary, holds, out)
