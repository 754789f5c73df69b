"""The solver-speed benchmark's targets, tables (text, Markdown, CSV rows) and figure."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = [
    "ACADOS_HEADER",
    "ACADOS_QUOTED_MS",
    "HEADER",
    "WARM_TARGETS",
    "acados_lines",
    "acados_rows",
    "plot_warm_medians",
    "render_markdown",
    "render_text",
    "table_rows",
    "targets",
]

#: Warm median targets of `sqp` (seconds, the solver's own time).
WARM_TARGETS = {"two_link": 1e-3, "ur5": 10e-3, "panda": 10e-3}
PANDA_PEAK_TARGET_MB = 2048.0
TWO_LINK_HELD_TARGET_MB = 100.0
SPEEDUP_TARGET = 10.0
COST_TARGET_PCT = 1.0


def _verdict(ok: bool | None) -> str:
    return "not run" if ok is None else ("PASS" if ok else "FAIL")


def targets(cells: list[dict[str, Any]], dompc: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Check the targets against the results; a target whose cell did not run is `None` (not run)."""
    found = {(c["robot"], c["backend"]): c for c in cells if "error" not in c}
    out = []
    for robot, limit in WARM_TARGETS.items():
        cell = found.get((robot, "sqp"))
        entry = {"target": f"{robot} sqp warm median <= {1e3 * limit:g} ms", "ok": None, "value": "-"}
        if cell:
            entry["ok"] = cell["warm_solver_median"] <= limit
            entry["ok_wall"] = cell["warm_wall_median"] <= limit
            entry["value"] = (
                f"solver {_ms(cell['warm_solver_median'])} ms, wall {_ms(cell['warm_wall_median'])} ms "
                f"(wall: {_verdict(entry['ok_wall'])})"
            )
        out.append(entry)
    panda = found.get(("panda", "sqp"))
    entry = {"target": f"panda first solver build peak memory < {PANDA_PEAK_TARGET_MB:g} MB", "ok": None}
    entry["value"] = "-"
    if panda:
        first = panda["first_build"]
        entry["ok"] = first["build_peak_mb"] < PANDA_PEAK_TARGET_MB
        entry["value"] = (
            f"{first['build_peak_mb']:.0f} MB at once (rusage bound: builder {first['peak_self_mb']:.0f} "
            f"+ largest child {first['peak_children_mb']:.0f})"
        )
    out.append(entry)
    two_link = found.get(("two_link", "sqp"))
    entry = {"target": f"built two_link sqp solver holds < {TWO_LINK_HELD_TARGET_MB:g} MB", "ok": None}
    entry["value"] = "-"
    if two_link:
        held = max(two_link["first_build"]["held_mb"], two_link["cached_build"]["held_mb"])
        entry["ok"] = held < TWO_LINK_HELD_TARGET_MB
        entry["value"] = (
            f"{held:.1f} MB (first build {two_link['first_build']['held_mb']:.1f}, "
            f"cached {two_link['cached_build']['held_mb']:.1f})"
        )
    out.append(entry)
    entry = {"target": f"two_link >= {SPEEDUP_TARGET:g}x faster than do-mpc", "ok": None, "value": "-"}
    cost_entry = {"target": f"two_link closed-loop cost within {COST_TARGET_PCT:g} % of do-mpc", "ok": None}
    cost_entry["value"] = "-"
    if two_link and dompc and "error" not in dompc:
        entry["ok"] = dompc["speedup_wall"] >= SPEEDUP_TARGET
        entry["value"] = f"{dompc['speedup_wall']:.1f}x wall ({dompc['speedup_solver']:.1f}x solver)"
        cost_entry["ok"] = abs(dompc["cost_diff_pct"]) <= COST_TARGET_PCT
        cost_entry["value"] = f"{dompc['cost_diff_pct']:+.4f} %"
    out += [entry, cost_entry]
    return out


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.3f}"


HEADER = (
    "robot",
    "backend",
    "build first / cached (s)",
    "construct first / cached (s)",
    "cold solver / wall (ms)",
    "warm median solver / wall (ms)",
    "warm p95 solver / wall (ms)",
    "iterations cold / warm mean / max",
    "closed-loop cost",
    "converged (step)",
    "failures",
    "held / first-build peak (MB)",
)


def table_rows(cells: list[dict[str, Any]], dompc: dict[str, Any] | None) -> list[list[str]]:
    """One row of strings per cell (and one for do-mpc), in the order of `HEADER`."""
    rows = []
    for c in cells:
        if "error" in c:
            rows.append([c["robot"], c["backend"], f"error: {c['error'][:60]}", *["-"] * (len(HEADER) - 3)])
            continue
        first, cached = c["first_build"], c["cached_build"]
        backend = c["backend"] + ("" if c["backend"] != "sqp" or first["compiled"] else " (not compiled)")
        rows.append(_loop_row(c["robot"], backend, c))
        rows[-1][2] = f"{first['build_time']:.2f} / {cached['build_time']:.2f}"
        rows[-1][3] = f"{first['construct_time']:.2f} / {cached['construct_time']:.2f}"
        rows[-1][-1] = f"{max(first['held_mb'], cached['held_mb']):.1f} / {first['build_peak_mb']:.0f}"
    if dompc and "error" not in dompc:
        rows.append(_loop_row("two_link", f"do-mpc {dompc['version']}", dompc))
        rows[-1][3] = f"{dompc['setup_time']:.2f} (setup)"
    elif dompc:
        rows.append(["two_link", "do-mpc", f"error: {dompc['error'][:60]}", *["-"] * (len(HEADER) - 3)])
    return rows


def _loop_row(robot: str, backend: str, s: dict[str, Any]) -> list[str]:
    return [
        robot,
        backend,
        "-",
        "-",
        f"{_ms(s['cold_solver'])} / {_ms(s['cold_wall'])}",
        f"{_ms(s['warm_solver_median'])} / {_ms(s['warm_wall_median'])}",
        f"{_ms(s['warm_solver_p95'])} / {_ms(s['warm_wall_p95'])}",
        f"{s['cold_iterations']} / {s['warm_iterations_mean']:.2f} / {s['warm_iterations_max']}",
        f"{s['cost']:.6f}",
        f"{'yes' if s['converged'] else 'no'} ({s['steps_to_converge'] or '-'})",
        f"{s['failures']} / {s['steps']}",
        "-",
    ]


def render_text(
    rows: list[list[str]],
    checks: list[dict[str, Any]],
    dompc: dict[str, Any] | None,
    acados: dict[str, Any] | None = None,
) -> str:
    """The table with aligned columns, the comparison with do-mpc, acados' (if given) and the targets."""
    lines = [*_aligned(HEADER, rows), "", *_comparison(dompc)]
    if acados is not None:
        lines += ["", *acados_lines(acados)]
    lines += ["", "targets:"]
    width = max(len(c["target"]) for c in checks)
    lines += [f"  {_verdict(c['ok']):7s} {c['target'].ljust(width)}  {c['value']}" for c in checks]
    return "\n".join(lines)


def render_markdown(
    rows: list[list[str]],
    checks: list[dict[str, Any]],
    dompc: dict[str, Any] | None,
    acados: dict[str, Any] | None = None,
) -> str:
    """The same in Markdown."""
    lines = [*_markdown_table(HEADER, rows), "", *_comparison(dompc)]
    if acados is not None:
        lines += ["", *acados_lines(acados, markdown=True)]
    lines += ["", "| target | result | value |", "|---|---|---|"]
    lines += [f"| {c['target']} | {_verdict(c['ok'])} | {c['value']} |" for c in checks]
    return "\n".join(lines) + "\n"


def _aligned(header: tuple[str, ...], rows: list[list[str]]) -> list[str]:
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    return lines + ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]


def _markdown_table(header: tuple[str, ...], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


#: acados' warm medians (ms, its own time, N = 20) measured once on another machine, which the speed
#: targets were stated against: SQP_RTI and full SQP (HPIPM) per robot. Shown beside the figures
#: measured in the same run.
ACADOS_QUOTED_MS = {
    "two_link": {"acados_rti": 0.18, "acados_sqp": 0.21},
    "ur5": {"acados_rti": 1.1, "acados_sqp": 1.87},
    "panda": {"acados_rti": 1.6, "acados_sqp": 2.86},
}
ACADOS_HEADER = (
    "robot",
    "loop",
    "variant",
    "warm median wall (ms) [rounds]",
    "p95 wall (ms)",
    "own median / p95 (ms)",
    "quoted, other machine (ms)",
    "vs",
    "x wall [rounds]",
    "x own",
    "iterations (warm mean)",
    "closed-loop cost",
    "cost rel diff",
    "failures",
)


def acados_rows(acados: dict[str, Any]) -> list[list[str]]:
    """One row of strings per robot, loop and variant of the acados comparison (`ACADOS_HEADER`)."""
    out = []
    for r in acados.get("rows", []):
        low, high = r["wall_spread_ms"]
        quoted = ACADOS_QUOTED_MS.get(r["robot"], {}).get(r["variant"])
        compared = "vs" in r
        ratio = "-"
        if compared:
            ratio = f"{r['ratio']:.2f} [{r['ratio_spread'][0]:.2f}, {r['ratio_spread'][1]:.2f}]"
        out.append(
            [
                r["robot"],
                r["loop"],
                r["variant"],
                f"{r['wall_median_ms']:.3f} [{low:.3f}, {high:.3f}]",
                f"{r['wall_p95_ms']:.3f}",
                f"{r['own_median_ms']:.3f} / {r['own_p95_ms']:.3f}",
                "-" if quoted is None else f"{quoted:g}",
                r.get("vs", "-"),
                ratio,
                f"{r['ratio_own']:.2f}" if compared else "-",
                f"{r['iterations_mean']:.2f}",
                f"{r['cost']:.8f}",
                f"{r['cost_rel_diff']:.1e}" if compared else "-",
                f"{r['failures']}",
            ]
        )
    return out


def acados_lines(acados: dict[str, Any], markdown: bool = False) -> list[str]:
    """The acados comparison: what ran, then its table; or why it did not run."""
    if "skipped" in acados or "error" in acados:
        reason = acados.get("skipped") or f"error: {acados['error']}"
        return [f"acados: not run ({reason})"]
    versions, repeats = acados.get("versions", {}), acados["repeats"]
    intro = (
        f"acados (comma-deps-acados {versions.get('acados_package')}, CasADi {versions.get('casadi')}, "
        f"{acados.get('interface', versions.get('interface'))} interface, {acados.get('integrator')} "
        f"dynamics, {acados.get('qp_solver')}, "
        f"HPIPM mode {acados.get('hpipm_mode')}) in the same run, interleaved over {repeats} "
        f"round{'s' if repeats != 1 else ''}, {acados['steps']}-step closed loops; 'x wall' and 'x own' "
        "are per-round ratios to 'vs' (median [min, max]), 'cost rel diff' the closed-loop cost's "
        "relative difference to it:"
    )
    rows = acados_rows(acados)
    table = _markdown_table(ACADOS_HEADER, rows) if markdown else _aligned(ACADOS_HEADER, rows)
    return [intro, "", *table]


def _comparison(dompc: dict[str, Any] | None) -> list[str]:
    if not dompc or "error" in dompc or "speedup_wall" not in dompc:
        return ["do-mpc: not run" + (f" ({dompc['error'][:200]})" if dompc and "error" in dompc else "")]
    return [
        f"two_link sqp vs do-mpc {dompc['version']}: warm median {dompc['speedup_wall']:.1f}x faster (wall), "
        f"{dompc['speedup_solver']:.1f}x (solver's own time); p95 {dompc['speedup_wall_p95']:.1f}x (wall); "
        f"closed-loop cost {dompc['cost_ours']:.6f} against {dompc['cost']:.6f} "
        f"({dompc['cost_diff_pct']:+.4f} %)"
    ]


def plot_warm_medians(cells: list[dict[str, Any]], dompc: dict[str, Any] | None, path: Path) -> None:
    """Bar chart of the warm median solve time (solver's own) per robot and backend, log scale."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the figure needs the 'plots' extra; the tables do not
        return
    bars = [
        (f"{c['robot']} {c['backend']}", 1e3 * c["warm_solver_median"]) for c in cells if "error" not in c
    ]
    if dompc and "warm_solver_median" in dompc:
        bars.append((f"two_link do-mpc {dompc['version']}", 1e3 * dompc["warm_solver_median"]))
    fig, ax = plt.subplots(figsize=(6.4, 0.35 * len(bars) + 1.2))
    ax.barh([b[0] for b in bars], [b[1] for b in bars], color="tab:blue")
    ax.set_xscale("log")
    ax.set_xlabel("warm median solve time (ms, solver's own), N = 20")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
