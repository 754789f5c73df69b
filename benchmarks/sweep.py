"""Sweeps of independent cells: local process pool or Ray, keyed and resumable, written atomically.

A *cell* is a dict of JSON-like parameters; `run_sweep(cells, function, out)` calls `function(cell)` for
each one (in worker processes, so anything heavy such as the NMPC solver is built inside the worker and
never pickled) and stores its result as `out/cells/<key>.json`, where `<key>` is a hash of the cell's
parameters. Each file is written to a temporary name and renamed, so an interrupted sweep loses only the
cells in flight; a rerun skips every cell whose file says `"status": "ok"`. A cell that raises is recorded
with `"status": "error"` and its traceback, and the others go on; the next rerun retries it.

Backends: `"process"` (default: a local `ProcessPoolExecutor` with spawned workers), `"ray"` (joins the
cluster at `address`, or starts a local Ray with `workers` CPUs; `pip install -e ".[distributed]"`) and
`"serial"` (in this process, for debugging).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

__all__ = ["BACKENDS", "cell_key", "load_results", "run_sweep"]

BACKENDS = ("process", "ray", "serial")


def cell_key(cell: dict[str, Any]) -> str:
    """A stable key of a cell's parameters (sha256 of their canonical JSON, 16 hex digits)."""
    text = json.dumps(cell, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _write_atomic(path: Path, payload: dict[str, Any]) -> None:
    partial = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    partial.write_text(json.dumps(payload, indent=1, default=float))
    os.replace(partial, path)


def _run_cell(function: Callable[[dict[str, Any]], dict[str, Any]], cell: dict[str, Any]) -> dict[str, Any]:
    """Run one cell; never raises (an exception becomes an error record)."""
    start = time.perf_counter()
    try:
        result = function(cell)
        return {"cell": cell, "status": "ok", "result": result, "seconds": time.perf_counter() - start}
    except Exception:  # a failing cell must not stop the sweep: record it
        return {
            "cell": cell,
            "status": "error",
            "error": traceback.format_exc(),
            "seconds": time.perf_counter() - start,
        }


def _finished(path: Path) -> bool:
    try:
        return json.loads(path.read_text()).get("status") == "ok"
    except (OSError, ValueError):
        return False


def _progress(total: int, description: str) -> Any:
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=description, unit="cell")
    except ImportError:  # progress bars are optional
        return None


def run_sweep(
    cells: Iterable[dict[str, Any]],
    function: Callable[[dict[str, Any]], dict[str, Any]],
    out: Path,
    *,
    backend: str = "process",
    workers: int | None = None,
    address: str | None = None,
    description: str = "sweep",
) -> list[dict[str, Any]]:
    """Run every unfinished cell and return the records of all cells, in the order given.

    Args:
        cells: The cells (JSON-like dicts; duplicates are run once).
        function: A picklable top-level function `cell -> dict of results`.
        out: The sweep's folder; results go to `out/cells/`.
        backend: One of `BACKENDS`.
        workers: Worker processes (default: the CPU count, at most the number of cells).
        address: Ray cluster address (`backend="ray"`); `None` starts a local Ray.
        description: Label of the progress bar.

    Returns:
        One record per cell: `cell`, `status` (`"ok"` or `"error"`), `result` or `error`, `seconds`.

    Raises:
        ValueError: Unknown backend or a non-positive number of workers.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    unique: dict[str, dict[str, Any]] = {}
    for cell in cells:
        unique.setdefault(cell_key(cell), cell)
    folder = Path(out) / "cells"
    folder.mkdir(parents=True, exist_ok=True)
    todo = {key: cell for key, cell in unique.items() if not _finished(folder / f"{key}.json")}
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    bar = _progress(len(todo), description)

    def store(key: str, record: dict[str, Any]) -> None:
        _write_atomic(folder / f"{key}.json", record)
        if bar is not None:
            bar.update(1)

    if todo and backend == "serial":
        for key, cell in todo.items():
            store(key, _run_cell(function, cell))
    elif todo and backend == "process":
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(_run_cell, function, cell): key for key, cell in todo.items()}
            for future in as_completed(futures):
                store(futures[future], future.result())
    elif todo:
        _run_on_ray(todo, function, workers, address, store)
    if bar is not None:
        bar.close()
    return [json.loads((folder / f"{key}.json").read_text()) for key in unique]


def _run_on_ray(
    todo: dict[str, dict[str, Any]],
    function: Callable[[dict[str, Any]], dict[str, Any]],
    workers: int,
    address: str | None,
    store: Callable[[str, dict[str, Any]], None],
) -> None:
    try:
        import ray
    except ImportError as err:
        raise ImportError("backend='ray' needs Ray: pip install -e '.[distributed]'") from err
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            # A local Ray on the loopback address; its workers see the driver's import path, so cell
            # functions defined beside the caller (scripts, tests) import there too.
            ray.init(
                num_cpus=workers,
                include_dashboard=False,
                log_to_driver=False,
                _node_ip_address="127.0.0.1",
                runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}},
            )
    try:
        remote = ray.remote(_run_cell)
        pending = {remote.remote(function, cell): key for key, cell in todo.items()}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                store(pending.pop(ref), ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


def load_results(out: Path) -> list[dict[str, Any]]:
    """Every cell record stored under `out/cells/`."""
    folder = Path(out) / "cells"
    return [json.loads(path.read_text()) for path in sorted(folder.glob("*.json"))]
