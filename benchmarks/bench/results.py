"""The results file of `etmpc bench` (schema `RESULTS_SCHEMA`): the document, validator, reading, merging.

Its Markdown is in `benchmarks.bench.results_markdown` and the paired comparison of two files in
`benchmarks.bench.comparison`; both are re-exported here.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from benchmarks.bench.comparison import (
    compare_markdown,
    compare_results,
    compared_agents_markdown,
    pair_agents,
    seed_scores,
    sign_flip_p,
)
from benchmarks.bench.results_markdown import designs_markdown, learned_markdown, markdown
from benchmarks.bench.tasks import TaskSet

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
