"""Sweeps of independent cells: local process pool or Ray, keyed and resumable, written atomically.

A *cell* is a dict of JSON-like parameters; `run_sweep(cells, function, out)` calls `function(cell)` for
each one (in worker processes, so anything heavy such as the NMPC solver is built inside the worker and
never pickled) and stores its result as `out/cells/<key>.json`, where `<key>` is a hash of the cell's
parameters. Each file is written to a temporary name and renamed, so an interrupted sweep loses only the
cells in flight; a rerun skips every cell whose file says `"status": "ok"`.

No cell takes another down with it. A cell that raises (`SystemExit` included) or returns something that
is not JSON (numbers, strings, lists, dicts; numpy scalars and arrays are converted) is recorded with
`"status": "error"` and its traceback. On the process backend every cell runs in its own spawned worker
process (at most `workers` at once), so a worker that dies (SIGKILL, SIGSEGV, `os._exit`) costs only its
own cell, recorded as an error that names the signal or the exit code, while the cells beside it finish
and new workers take the next cells. On Ray a dead worker's task is retried (`retries` times, Ray's
`max_retries`) and the cell is recorded as an error after the last retry. The next rerun retries every
failed cell.

Backends: `"process"` (default: spawned worker processes), `"ray"` (joins the cluster at `address`, or
starts a local Ray with `workers` CPUs; `pip install -e ".[distributed]"`) and `"serial"` (in this
process, for debugging: a cell that kills its process kills the sweep).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from multiprocessing import get_context
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

__all__ = [
    "EXECUTORS",
    "RAY_RETRIES",
    "atomic_output",
    "cell_key",
    "load_results",
    "model_recorded",
    "run_sweep",
    "run_trainings",
    "write_atomic",
]

#: Where a sweep's cells run (the `--backend` option of the sweeping commands): a local process pool, Ray,
#: or in this process one after the other. Not the NMPC's backends (`etmpc_gym.mpc.settings.BACKENDS`).
EXECUTORS = ("process", "ray", "serial")
#: Ray's retries of a task whose worker died, before the cell is recorded as an error.
RAY_RETRIES = 2


def cell_key(cell: dict[str, Any]) -> str:
    """A stable key of a cell's parameters (sha256 of their canonical JSON, 16 hex digits)."""
    text = json.dumps(cell, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@contextlib.contextmanager
def atomic_output(path: Path | str) -> Iterator[Path]:
    """A temporary path beside `path` to write to; renamed to `path` when the block ends without error.

    A reader sees the old file or the whole new one, never a part: a failed write (a full disk, a folder
    made read-only, an exception in the block) removes the temporary file and raises, leaving `path` as it
    was. Write figures with `format=` (the temporary name's suffix is `.tmp`).

    Raises:
        OSError: The file could not be written (`path` is unchanged).
    """
    path = Path(path)
    partial = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield partial
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def write_atomic(path: Path | str, data: str | bytes) -> None:
    """Write `data` to `path` through a temporary file beside it and a rename (`atomic_output`).

    Raises:
        OSError: The file could not be written (`path` is unchanged).
    """
    with atomic_output(path) as partial:
        if isinstance(data, bytes):
            partial.write_bytes(data)
        else:
            partial.write_text(data)


def _write_atomic(path: Path, payload: dict[str, Any]) -> None:
    write_atomic(path, json.dumps(payload, indent=1))


def _plain(value: Any) -> Any:
    """`json.dumps` hook: numpy scalars and arrays as Python values; anything else is not JSON."""
    if hasattr(value, "tolist") and type(value).__module__ == "numpy":
        return value.tolist()
    raise TypeError(f"a cell's result must be JSON-like, got {type(value).__name__}: {value!r:.80}")


def _error(cell: dict[str, Any], message: str, start: float) -> dict[str, Any]:
    return {"cell": cell, "status": "error", "error": message, "seconds": time.perf_counter() - start}


def _run_cell(function: Callable[[dict[str, Any]], dict[str, Any]], cell: dict[str, Any]) -> dict[str, Any]:
    """Run one cell; never raises: an exception, `SystemExit` or a non-JSON result is an error record.

    The record is returned as plain JSON data (the result is round-tripped through `json`).
    """
    start = time.perf_counter()
    try:
        result = function(cell)
        result = json.loads(json.dumps(result, default=_plain))
    except (Exception, SystemExit):  # a failing cell must not stop the sweep: record it
        return _error(cell, traceback.format_exc(), start)
    return {"cell": cell, "status": "ok", "result": result, "seconds": time.perf_counter() - start}


def _child(conn: Any, function: Callable[[dict[str, Any]], dict[str, Any]], cell: dict[str, Any]) -> None:
    """Worker process of one cell: send its record as JSON text, then exit."""
    conn.send_bytes(json.dumps(_run_cell(function, cell)).encode())
    conn.close()


def _death(exitcode: int | None) -> str:
    """Why a worker ended without a result, from its exit code."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"worker process killed by {name} (exit code {exitcode}) before returning a result"
    return f"worker process exited with code {exitcode} before returning a result"


def _run_processes(
    todo: dict[str, dict[str, Any]],
    function: Callable[[dict[str, Any]], dict[str, Any]],
    workers: int,
    store: Callable[[str, dict[str, Any]], None],
) -> None:
    """One spawned process per cell, at most `workers` at once; a dead worker is an error record."""
    context = get_context("spawn")
    queue = list(todo.items())
    running: dict[str, tuple[Any, Any, float]] = {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                key, cell = queue.pop(0)
                receiver, sender = context.Pipe(duplex=False)
                # Not daemonic: a cell may start processes of its own (a training's environment workers);
                # the `finally` below still stops every cell in flight when the sweep is interrupted.
                process = context.Process(target=_child, args=(sender, function, cell), daemon=False)
                process.start()
                sender.close()  # the child holds the only writer: its death reads as EOF here
                running[key] = (process, receiver, time.perf_counter())
            handles = {conn: key for key, (_, conn, _) in running.items()}
            for conn in wait(list(handles)):
                key = handles[conn]
                process, _, start = running.pop(key)
                try:
                    record = json.loads(conn.recv_bytes())
                except (EOFError, OSError, ValueError):
                    record = None
                conn.close()
                process.join()
                if record is None:
                    record = _error(todo[key], _death(process.exitcode), start)
                store(key, record)
    finally:
        for process, conn, _ in running.values():  # interrupted: stop the cells still in flight
            process.kill()
            process.join()
            conn.close()


def _finished(path: Path, cell: dict[str, Any]) -> bool:
    """Whether `path` holds a complete, finished record of `cell` (anything else is run again).

    A record counts only if it parses, says `"status": "ok"`, has its `result`, and names this very cell
    (its own key), so that a truncated, hand-edited or misplaced file is recomputed, never read as done.
    """
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return (
        isinstance(record, dict)
        and record.get("status") == "ok"
        and "result" in record
        and isinstance(record.get("cell"), dict)
        and cell_key(record["cell"]) == cell_key(cell)
    )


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
        backend: One of `EXECUTORS`.
        workers: Worker processes (default: the CPU count, at most the number of cells).
        address: Ray cluster address (`backend="ray"`); `None` starts a local Ray.
        description: Label of the progress bar.

    Returns:
        One record per cell: `cell`, `status` (`"ok"` or `"error"`), `result` or `error` (a traceback,
        or why the worker died: the signal's name or the exit code), `seconds`.

    Raises:
        ValueError: Unknown backend or a non-positive number of workers.
    """
    if backend not in EXECUTORS:
        raise ValueError(f"backend must be one of {EXECUTORS}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    unique: dict[str, dict[str, Any]] = {}
    for cell in cells:
        unique.setdefault(cell_key(cell), cell)
    folder = Path(out) / "cells"
    folder.mkdir(parents=True, exist_ok=True)
    todo = {key: cell for key, cell in unique.items() if not _finished(folder / f"{key}.json", cell)}
    if len(todo) < len(unique):
        print(
            f"{description}: reusing {len(unique) - len(todo)} of {len(unique)} cells finished in {folder} "
            f"({len(todo)} to run)",
            flush=True,
        )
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
        _run_processes(todo, function, workers, store)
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
        # Retries cover a dead worker (a system failure); a cell's own exception is already a record.
        remote = ray.remote(max_retries=RAY_RETRIES, retry_exceptions=False)(_run_cell)
        pending = {
            remote.remote(function, cell): (key, cell, time.perf_counter()) for key, cell in todo.items()
        }
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                key, cell, start = pending.pop(ref)
                try:
                    record = ray.get(ref)
                except ray.exceptions.RayError as err:  # the worker died on every try
                    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                    record = _error(cell, f"{type(err).__name__} after {RAY_RETRIES} retries: {first}", start)
                store(key, record)
    finally:
        if started_here:
            ray.shutdown()


def load_results(out: Path) -> list[dict[str, Any]]:
    """Every cell record stored under `out/cells/`."""
    folder = Path(out) / "cells"
    return [json.loads(path.read_text()) for path in sorted(folder.glob("*.json"))]


def model_recorded(run: Path, record: str, key: dict[str, Any]) -> bool:
    """Whether the training folder `run` holds a finished model whose record file `record` reads `key`."""
    path = run / record
    if not (path.exists() and (run / "final" / "model.zip").exists()):
        return False
    try:
        return json.loads(path.read_text()) == key
    except ValueError:  # a truncated record: train again
        return False


def run_trainings(
    cells: list[dict[str, Any]],
    function: Callable[[dict[str, Any]], dict[str, Any]],
    out: Path,
    done: Callable[[dict[str, Any]], bool],
    where: Callable[[dict[str, Any]], str],
    **options: Any,
) -> tuple[list[dict[str, Any]], set[str]]:
    """`run_sweep` over training cells, retraining the finished cells whose model is gone.

    Args:
        cells: The training cells.
        function: The worker's training function.
        out: The sweep's folder.
        done: Whether a cell's model is there, as its record says (`model_recorded`).
        where: A cell's name in the error message.
        **options: `run_sweep`'s keyword arguments.

    Returns:
        The records, and the keys of the cells that were pending (trained by this call).

    Raises:
        ValueError: A training that failed (the first one's error, its last line).
    """
    pending = {cell_key(c) for c in cells if not done(c)}
    for key in pending:  # a finished record whose model is gone (or was trained otherwise) is trained again
        (Path(out) / "cells" / f"{key}.json").unlink(missing_ok=True)
    records = run_sweep(cells, function, out, **options)
    failed = [r for r in records if r["status"] != "ok"]
    if failed:
        last = failed[0]["error"].strip().splitlines()[-1]
        first = where(failed[0]["cell"])
        raise ValueError(f"{len(failed)} of {len(records)} trainings failed, the first at {first}: {last}")
    return records, pending
