"""Tests for `etmpc leaderboard`: the page's content, its offline-ness, and its behaviour in a browser."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from benchmarks import leaderboard
from benchmarks.cli import main as cli_main

SEEDS = [0, 1]
TASKS = ["two_link/fixed/uniform", "two_link/track/uniform"]


def _stat(mean: float) -> dict:
    return {"mean": mean, "ci95": [mean - 1.25, mean + 0.75]}


def _task(score: float, saved: float, cost: float) -> dict:
    episodes = [
        {
            "seed": s,
            "solves": 10,
            "score": score,
            "solves_saved_pct": saved,
            "cost_ratio": cost,
            "quality_ok": True,
        }
        for s in SEEDS
    ]
    return {
        "status": "ok",
        "episodes": episodes,
        "score": _stat(score),
        "solves_saved_pct": _stat(saved),
        "cost_ratio": _stat(cost),
        "bound_ratio": _stat(0.98),
        "quality_ok": 2,
        "violations": 0,
        "failures": 0,
    }


def _card(score: float, saved: float, cost: float, solve_ms: float, track: bool = True) -> dict:
    tasks = {TASKS[0]: _task(score, saved, cost)}
    tasks[TASKS[1]] = _task(score / 2, saved / 2, cost) if track else {"status": "n/a", "reason": "dual mode"}
    return {
        "overall": {
            "score": _stat(score),
            "applicable": 2 if track else 1,
            "tasks": 2,
            "violations": 0,
            "failures": 1 if score < 0 else 0,
            "quality_ok": 4 if track else 2,
            "episodes": 4 if track else 2,
            "solves_saved_pct": saved,
            "cost_ratio": cost,
            "bound_ratio": 0.98,
            "solve_ms": solve_ms,
            "check_ms": 0.125,
        },
        "tasks": tasks,
    }


def _doc() -> dict:
    tasks = [
        {
            "name": name,
            "env_id": "etmpc_gym/TwoLinkArmTrigger-v0",
            "options": {"task": "track"} if "track" in name else {},
            "disturbance": "uniform",
            "disturbance_bound": 0.01,
            "disturbance_options": {},
        }
        for name in TASKS
    ]
    return {
        "schema": "etmpc-bench-results/1",
        "benchmark": {
            "name": "etmpc-bench-test",
            "hash": "0123456789abcdef",
            "parameters": {
                "name": "etmpc-bench-test",
                "tasks": tasks,
                "seeds": SEEDS,
                "steps": 30,
                "mpc": {"horizon": 20},
                "cost_tolerance": 1.01,
                "bound_tolerance": 1.2,
                "baseline": "periodic:1",
                "score": "score_e = saved_e if quality_ok_e else saved_e - 100 </pre><script>alert(1)</script>",  # noqa: E501
            },
        },
        "package_version": "0.0.test",
        "created": "2026-01-01T00:00:00Z",
        "agents": {
            "periodic:1": _card(0.0, 0.0, 1.0, 4.5),
            "cost:2,0.1@feedback+dual": _card(51.125, 76.7, 1.00001, 7.75, track=False),
            "threshold:0.02": _card(47.75, 89.4, 1.7024, 6.25),
            "<b>odd</b>": _card(-12.5, 30.0, 2.5, 5.0),
        },
    }


def test_page_is_offline_and_self_contained() -> None:
    page = leaderboard.leaderboard_html(_doc())
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page)  # no CDN, no remote anything
    assert "<script src" not in page and "<link" not in page
    assert page.count("<svg") == 1 + len(TASKS)  # overall and per task
    assert "<b>odd</b>" not in page and "&lt;b&gt;odd&lt;/b&gt;" in page  # names are escaped
    assert "<script>alert(1)</script>" not in page  # so is the score's text


def test_embedded_json_is_the_document() -> None:
    doc = _doc()
    page = leaderboard.leaderboard_html(doc)
    data = re.search(r'<script type="application/json" id="results">(.*?)</script>', page, re.S).group(1)
    assert json.loads(data.replace("<\\/", "</")) == doc


def test_board_is_ranked_by_score_with_the_jsons_numbers() -> None:
    page = leaderboard.leaderboard_html(_doc())
    board = page[page.index('id="board"') : page.index('id="tasks"')]
    agents = re.findall(r'<tr data-agent="([^"]+)">', board)
    assert agents == ["cost:2,0.1@feedback+dual", "threshold:0.02", "periodic:1", "&lt;b&gt;odd&lt;/b&gt;"]
    assert '<td data-value="51.125">51.1</td>' in board
    assert '<td data-value="1.7024">1.7024</td>' in board
    assert "1 / 2" in board  # tasks run by the dual-mode agent


def test_invalid_documents_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="schema"):
        leaderboard.leaderboard_html({"schema": "other"})
    bad = _doc()
    del bad["agents"]["periodic:1"]["tasks"][TASKS[0]]
    with pytest.raises(ValueError, match="tasks"):
        leaderboard.leaderboard_html(bad)
    with pytest.raises(FileNotFoundError):
        leaderboard.write_leaderboard(tmp_path / "none.json", tmp_path)


points = st.dictionaries(
    st.text("abcdef", min_size=1, max_size=3),
    st.tuples(st.floats(0, 100), st.floats(0.5, 3)),
    min_size=1,
    max_size=8,
)


@given(points)
def test_pareto_front_is_exactly_the_undominated(points: dict) -> None:
    front = set(leaderboard.pareto_front(points))

    def dominates(p: tuple, q: tuple) -> bool:
        return p[0] >= q[0] and p[1] <= q[1] and p != q

    for name, p in points.items():
        beaten = any(dominates(q, p) for other, q in points.items() if other != name)
        assert (name in front) == (not beaten)


def test_cli_writes_index_html(tmp_path: Path) -> None:
    results = tmp_path / "bench.json"
    results.write_text(json.dumps(_doc()))
    assert cli_main(["leaderboard", str(results), "--out", str(tmp_path / "site")]) == 0
    assert (tmp_path / "site" / "index.html").read_text().startswith("<!DOCTYPE html>")
    assert cli_main(["leaderboard", str(tmp_path / "missing.json")]) == 2


def _browser() -> str | None:
    for candidate in (os.environ.get("ETMPC_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if candidate and shutil.which(candidate):
            return shutil.which(candidate)
    return None


CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def test_page_in_headless_chromium(tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    executable = _browser()
    if executable is None:
        pytest.skip("no Chromium found (apt-get install chromium, or set ETMPC_CHROMIUM)")
    doc = _doc()
    path = leaderboard.write_leaderboard(doc, tmp_path)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            errors: list[str] = []
            requests: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("request", lambda r: requests.append(r.url))
            page.goto(path.as_uri())
            page.wait_for_load_state("load")
            assert errors == []
            assert all(url.startswith("file://") for url in requests), requests

            def column(index: int) -> list[str]:
                return page.eval_on_selector_all(
                    f"#board tbody tr td:nth-child({index})", "cells => cells.map(c => c.textContent)"
                )

            agents = page.eval_on_selector_all("#board tbody tr", "rows => rows.map(r => r.dataset.agent)")
            ranked = sorted(doc["agents"], key=lambda a: -doc["agents"][a]["overall"]["score"]["mean"])
            assert agents == ranked
            # the numbers are those of the JSON
            for name, text in zip(agents, column(3)):
                assert text == f"{doc['agents'][name]['overall']['score']['mean']:.1f}"
            for name, text in zip(agents, column(6)):
                assert text == f"{doc['agents'][name]['overall']['cost_ratio']:.4f}"
            assert page.text_content("#hash") == doc["benchmark"]["hash"]
            # click "solve ms" (column 11): ascending, then descending
            header = "#board thead th:nth-child(11)"
            by_ms = sorted(doc["agents"], key=lambda a: doc["agents"][a]["overall"]["solve_ms"])
            page.click(header)
            assert page.eval_on_selector_all("#board tbody tr", "r => r.map(x => x.dataset.agent)") == by_ms
            assert page.get_attribute(header, "aria-sort") == "ascending"
            page.click(header)
            assert (
                page.eval_on_selector_all("#board tbody tr", "r => r.map(x => x.dataset.agent)")
                == by_ms[::-1]
            )
            # the agent column sorts as text; the per-task table sorts with n/a last
            page.click("#board thead th:nth-child(2)")
            assert page.eval_on_selector_all("#board tbody tr", "r => r.map(x => x.dataset.agent)") == sorted(
                doc["agents"]
            )
            page.click("#tasks thead th:nth-child(3)")
            last = page.eval_on_selector_all("#tasks tbody tr", "r => r.map(x => x.dataset.agent)")[-1]
            assert last == "cost:2,0.1@feedback+dual"
            assert page.locator("svg circle.agent-point").count() == 4 + 4 + 3
            assert errors == []
        finally:
            browser.close()
