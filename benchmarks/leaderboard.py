"""`etmpc leaderboard`: a self-contained `index.html` from `etmpc bench`'s results file.

One offline page (no CDN, no network: the script, the style and the figures are inline): the board (one
row per agent, sortable by every column; ranked by score), every agent's score per task, the Pareto
figures (solves saved against the cost ratio, overall and per task, as inline SVG; the agents that no
other agent beats on both are joined by the front), and the task set: its name, hash, seeds, steps, tasks,
the NMPC's settings and how an episode is scored. The results file itself is embedded as JSON
(`<script type="application/json" id="results">`), so the page carries its own data.

    etmpc leaderboard results/bench/bench.json --out results/bench/site
"""

from __future__ import annotations

import argparse
import html
import json
import math
from pathlib import Path
from typing import Any

__all__ = ["leaderboard_html", "main", "pareto_front", "pareto_svg", "write_leaderboard"]

#: The board's columns: (header, how the value is read off the agent's `overall` card, format).
_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("score", "score", "{:.1f}"),
    ("95 % CI", "ci", ""),
    ("solves saved %", "solves_saved_pct", "{:.1f}"),
    ("cost ratio", "cost_ratio", "{:.4f}"),
    ("ultimate-bound ratio", "bound_ratio", "{:.2f}"),
    ("episodes at periodic quality", "quality", ""),
    ("violations", "violations", "{:d}"),
    ("failures", "failures", "{:d}"),
    ("solve ms", "solve_ms", "{:.2f}"),
    ("check ms", "check_ms", "{:.3f}"),
    ("tasks run", "applicable", ""),
)

_STYLE = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:1.5rem auto;max-width:76rem;color:#222;
padding:0 1rem}
h1{font-size:1.5rem;margin-bottom:.2rem}h2{font-size:1.15rem;margin-top:2rem}
.meta{color:#555}code{background:#f3f3f3;padding:0 .25em;border-radius:3px}
table{border-collapse:collapse;margin:.6rem 0;font-size:.9rem}
th,td{border-bottom:1px solid #ddd;padding:.3rem .55rem;text-align:right;white-space:nowrap}
th:first-child,td:first-child,td.agent{text-align:left}
table.sortable th{cursor:pointer;user-select:none;background:#f7f7f7}
table.sortable th[aria-sort=ascending]::after{content:' \\25B2'}
table.sortable th[aria-sort=descending]::after{content:' \\25BC'}
td.na{color:#999}.figs{display:flex;flex-wrap:wrap;gap:1rem}
.figs figure{margin:0}figcaption{font-size:.85rem;color:#444;text-align:center}
pre{background:#f7f7f7;padding:.6rem;overflow-x:auto;font-size:.8rem}
"""

_SCRIPT = """
(function () {
  function key(cell) {
    var v = cell.getAttribute('data-value');
    if (v === null || v === '') return null;
    var n = Number(v);
    return isNaN(n) ? v : n;
  }
  function sortBy(table, column, descending) {
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = key(a.cells[column]), y = key(b.cells[column]);
      if (x === null && y === null) return 0;
      if (x === null) return 1;
      if (y === null) return -1;
      var c = (typeof x === 'number' && typeof y === 'number') ? x - y : String(x).localeCompare(String(y));
      return descending ? -c : c;
    });
    rows.forEach(function (row) { body.appendChild(row); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, i) {
      if (i === column) th.setAttribute('aria-sort', descending ? 'descending' : 'ascending');
      else th.removeAttribute('aria-sort');
    });
  }
  Array.prototype.forEach.call(document.querySelectorAll('table.sortable'), function (table) {
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, i) {
      th.addEventListener('click', function () {
        sortBy(table, i, th.getAttribute('aria-sort') === 'ascending');
      });
    });
  });
  window.etmpcSort = sortBy;
})();
"""


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _num(value: Any) -> str:
    """A number as the `data-value` the page sorts by (repr: the JSON's own digits)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return ""
    return repr(value)


def _ci(stat: dict[str, Any]) -> str:
    lo, hi = stat.get("ci95", (math.nan, math.nan))
    return f"[{lo:.1f}, {hi:.1f}]"


def _board_cells(overall: dict[str, Any]) -> list[tuple[str, str]]:
    """`(data-value, text)` of every board column for one agent."""
    cells = []
    for _, field, fmt in _COLUMNS:
        if field == "score":
            value = overall["score"]["mean"]
            cells.append((_num(value), fmt.format(value)))
        elif field == "ci":
            cells.append((_num(overall["score"]["ci95"][0]), _ci(overall["score"])))
        elif field == "quality":
            share = overall["quality_ok"] / overall["episodes"] if overall.get("episodes") else math.nan
            cells.append((_num(share), f"{overall['quality_ok']} / {overall['episodes']}"))
        elif field == "applicable":
            cells.append((_num(overall["applicable"]), f"{overall['applicable']} / {overall['tasks']}"))
        else:
            value = overall.get(field)
            text = fmt.format(value) if isinstance(value, int | float) and math.isfinite(value) else "n/a"
            cells.append((_num(value), text))
    return cells


def _ranked(doc: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    return sorted(doc["agents"].items(), key=lambda kv: (-kv[1]["overall"]["score"]["mean"], kv[0]))


def _board(doc: dict[str, Any]) -> str:
    head = "".join(f"<th>{_esc(h)}</th>" for h in ("rank", "agent", *(c[0] for c in _COLUMNS)))
    rows = []
    for rank, (name, card) in enumerate(_ranked(doc), 1):
        cells = "".join(
            f'<td data-value="{_esc(v)}">{_esc(t)}</td>' for v, t in _board_cells(card["overall"])
        )
        rows.append(
            f'<tr data-agent="{_esc(name)}"><td data-value="{rank}">{rank}</td>'
            f'<td class="agent" data-value="{_esc(name)}"><code>{_esc(name)}</code></td>{cells}</tr>'
        )
    return (
        f'<table id="board" class="sortable"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(rows)}</tbody></table>"
    )


def _tasks_table(doc: dict[str, Any]) -> str:
    names = [t["name"] for t in doc["benchmark"]["parameters"]["tasks"]]
    head = "<th>agent</th>" + "".join(f"<th>{_esc(n)}</th>" for n in names)
    rows = []
    for name, card in _ranked(doc):
        cells = [f'<td class="agent" data-value="{_esc(name)}"><code>{_esc(name)}</code></td>']
        for task in names:
            t = card["tasks"].get(task, {"status": "n/a", "reason": "not run"})
            if t.get("status") != "ok":
                reason = _esc(t.get("reason", t.get("status", "")))
                cells.append(f'<td class="na" data-value="" title="{reason}">n/a</td>')
                continue
            score = t["score"]["mean"]
            detail = (
                f"{t['solves_saved_pct']['mean']:.0f} % saved, cost {t['cost_ratio']['mean']:.3f}, "
                f"bound {t['bound_ratio']['mean']:.2f}"
            )
            cells.append(
                f'<td data-value="{_num(score)}" title="{_esc(detail)}">{score:.1f} {_esc(_ci(t["score"]))}'
                f"<br><small>{_esc(detail)}</small></td>"
            )
        rows.append(f'<tr data-agent="{_esc(name)}">{"".join(cells)}</tr>')
    return (
        f'<table id="tasks" class="sortable"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(rows)}</tbody></table>"
    )


def pareto_front(points: dict[str, tuple[float, float]]) -> list[str]:
    """The agents no other agent beats on both axes (more solves saved, a lower cost ratio), by saving."""
    front = []
    for name, (saved, cost) in points.items():
        beaten = any(
            (s >= saved and c <= cost) and (s > saved or c < cost)
            for other, (s, c) in points.items()
            if other != name
        )
        if not beaten:
            front.append(name)
    return sorted(front, key=lambda n: points[n][0])


def pareto_svg(
    points: dict[str, tuple[float, float]], title: str, width: int = 360, height: int = 260
) -> str:
    """An inline SVG of solves saved (x, %) against the cost ratio (y), with the Pareto front."""
    finite = {n: p for n, p in points.items() if all(math.isfinite(v) for v in p)}
    left, right, top, bottom = 52, width - 12, 26, height - 38
    costs = [c for _, c in finite.values()] or [1.0]
    lo, hi = min(min(costs), 1.0), max(max(costs), 1.0)
    if hi - lo < 0.02:  # ratios within 2 % of each other: a 2 % window, so that the ticks stay apart
        lo, hi = (lo + hi) / 2 - 0.01, (lo + hi) / 2 + 0.01
    pad = (hi - lo) * 0.12
    lo, hi = lo - pad, hi + pad

    def x_of(saved: float) -> float:
        return left + (right - left) * max(0.0, min(saved, 100.0)) / 100.0

    def y_of(cost: float) -> float:
        return bottom - (bottom - top) * (cost - lo) / (hi - lo)

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" role="img" aria-label="{_esc(title)}">',
        f'<rect x="0" y="0" width="{width}" height="{height}" fill="#fff"/>',
        f'<text x="{width / 2:.1f}" y="16" text-anchor="middle" font-size="12">{_esc(title)}</text>',
        f'<line x1="{left}" y1="{bottom}" x2="{right}" y2="{bottom}" stroke="#888"/>',
        f'<line x1="{left}" y1="{top}" x2="{left}" y2="{bottom}" stroke="#888"/>',
        f'<line x1="{left}" y1="{y_of(1.0):.1f}" x2="{right}" y2="{y_of(1.0):.1f}" stroke="#ccc" '
        'stroke-dasharray="4 3"/>',
    ]
    for saved in (0, 25, 50, 75, 100):
        x = x_of(saved)
        parts.append(
            f'<text x="{x:.1f}" y="{bottom + 14}" text-anchor="middle" font-size="10">{saved}</text>'
        )
    for cost in (lo + pad, (lo + hi) / 2, hi - pad):
        parts.append(
            f'<text x="{left - 4}" y="{y_of(cost) + 3:.1f}" text-anchor="end" font-size="10">'
            f"{cost:.3f}</text>"
        )
    parts.append(
        f'<text x="{(left + right) / 2:.1f}" y="{height - 6}" text-anchor="middle" font-size="11">'
        "solves saved vs periodic (%)</text>"
    )
    parts.append(
        f'<text x="12" y="{(top + bottom) / 2:.1f}" text-anchor="middle" font-size="11" '
        f'transform="rotate(-90 12 {(top + bottom) / 2:.1f})">cost ratio</text>'
    )
    front = pareto_front(finite)
    if len(front) > 1:
        path = " ".join(f"{x_of(finite[n][0]):.1f},{y_of(finite[n][1]):.1f}" for n in front)
        parts.append(f'<polyline points="{path}" fill="none" stroke="#d62728" stroke-width="1.5"/>')
    for name, (saved, cost) in sorted(finite.items()):
        color = "#d62728" if name in front else "#1f77b4"
        parts.append(
            f'<circle class="agent-point" data-agent="{_esc(name)}" cx="{x_of(saved):.1f}" '
            f'cy="{y_of(cost):.1f}" r="4" fill="{color}"><title>{_esc(name)}: {saved:.1f} % saved, '
            f"cost ratio {cost:.4f}</title></circle>"
            f'<text x="{x_of(saved) + (6 if saved < 60 else -6):.1f}" y="{y_of(cost) - 6:.1f}" '
            f'text-anchor="{"start" if saved < 60 else "end"}" font-size="9" fill="#444">'
            f"{_esc(name if len(name) <= 24 else name[:23] + '…')}</text>"
        )
    parts.append("</svg>")
    return "".join(parts)


def _figures(doc: dict[str, Any]) -> str:
    figures = []
    overall = {n: (c["overall"]["solves_saved_pct"], c["overall"]["cost_ratio"]) for n, c in _ranked(doc)}
    figures.append(("overall (mean over the tasks each agent runs)", overall))
    for task in doc["benchmark"]["parameters"]["tasks"]:
        points = {}
        for name, card in _ranked(doc):
            t = card["tasks"].get(task["name"], {})
            if t.get("status") == "ok":
                points[name] = (t["solves_saved_pct"]["mean"], t["cost_ratio"]["mean"])
        figures.append((task["name"], points))
    return "".join(
        f"<figure>{pareto_svg(points, title)}<figcaption>{_esc(title)}</figcaption></figure>"
        for title, points in figures
    )


def _parameters(doc: dict[str, Any]) -> str:
    bench = doc["benchmark"]
    p = bench["parameters"]
    rows = []
    for task in p["tasks"]:
        options = ", ".join(f"{k}={v}" for k, v in sorted(task.get("options", {}).items())) or "-"
        rows.append(
            f"<tr><td>{_esc(task['name'])}</td><td><code>{_esc(task['env_id'])}</code></td>"
            f"<td>{_esc(options)}</td><td>{_esc(task['disturbance'])}</td>"
            f'<td data-value="{_num(task["disturbance_bound"])}">{_esc(task["disturbance_bound"])}</td></tr>'
        )
    facts = [
        ("name", bench["name"]),
        ("hash", bench["hash"]),
        ("seeds", ", ".join(str(s) for s in p.get("seeds", []))),
        ("steps per episode", p.get("steps")),
        ("baseline", p.get("baseline")),
        ("cost tolerance", p.get("cost_tolerance")),
        ("ultimate-bound tolerance", p.get("bound_tolerance")),
        ("package version", doc.get("package_version")),
        ("created", doc.get("created")),
    ]
    fact_rows = "".join(f"<tr><td>{_esc(k)}</td><td>{_esc(v)}</td></tr>" for k, v in facts)
    mpc = json.dumps(p.get("mpc", {}), indent=1, sort_keys=True)
    return (
        f'<table id="facts"><tbody>{fact_rows}</tbody></table>'
        '<table id="task-set"><thead><tr><th>task</th><th>environment</th><th>options</th>'
        f"<th>disturbance</th><th>bound</th></tr></thead><tbody>{''.join(rows)}</tbody></table>"
        f"<details><summary>the NMPC's settings</summary><pre>{_esc(mpc)}</pre></details>"
        f"<details open><summary>the score</summary><pre>{_esc(p.get('score', ''))}</pre></details>"
    )


def leaderboard_html(doc: dict[str, Any]) -> str:
    """The page for one results document (`benchmarks.bench.results.RESULTS_SCHEMA`).

    Raises:
        ValueError: `doc` is not a valid results document (the message names the field).
    """
    from benchmarks.bench.results import validate_results

    validate_results(doc, "results")
    bench = doc["benchmark"]
    title = f"{bench['name']} leaderboard"
    data = json.dumps(doc, sort_keys=True).replace("</", "<\\/")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_esc(title)}</title><style>{_STYLE}</style></head>
<body>
<h1>{_esc(title)}</h1>
<p class="meta">Task set <code>{_esc(bench["name"])}</code>,
hash <code id="hash">{_esc(bench["hash"])}</code>;
{len(doc["agents"])} agents, {len(bench["parameters"]["tasks"])} tasks, {len(bench["parameters"]["seeds"])}
seeds. An episode scores the solves it saves against periodic NMPC (in %) if it keeps periodic quality, else
100 points less; click a column to sort.</p>
<h2>Board</h2>
{_board(doc)}
<h2>Per task</h2>
<p class="meta">Score [95 % CI] per task; n/a where the agent does not run (counted 0 in its score).</p>
{_tasks_table(doc)}
<h2>Pareto figures</h2>
<p class="meta">Solves saved against the cost ratio to periodic NMPC; red: the agents no other beats on
both.</p>
<div class="figs">{_figures(doc)}</div>
<h2>Task set</h2>
{_parameters(doc)}
<script type="application/json" id="results">{data}</script>
<script>{_SCRIPT}</script>
</body></html>
"""


def write_leaderboard(results: str | Path | dict[str, Any], out: str | Path) -> Path:
    """Write `out/index.html` from a results file (or document); return its path.

    Raises:
        ValueError: Not a results document.
        FileNotFoundError: No such results file.
    """
    if isinstance(results, dict):
        doc = results
    else:
        path = Path(results)
        if not path.is_file():
            raise FileNotFoundError(f"no results file {path}: run `etmpc bench --out DIR` first")
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not JSON: {err}") from err
    page = leaderboard_html(doc)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "index.html"
    target.write_text(page, encoding="utf-8")
    return target


def main(argv: list[str] | None = None) -> Path:
    """The `etmpc leaderboard` command."""
    parser = argparse.ArgumentParser(
        prog="etmpc leaderboard", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", help="the results file of etmpc bench (bench.json)")
    parser.add_argument("--out", help="output folder (default: the results file's folder)")
    args = parser.parse_args(argv)
    out = Path(args.out) if args.out else Path(args.results).parent
    path = write_leaderboard(args.results, out)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":  # pragma: no cover
    main()
