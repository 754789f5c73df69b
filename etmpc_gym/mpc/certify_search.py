"""The branch and bound of `etmpc_gym.mpc.certify_rate`, its checkpoint file and its worker processes.

`branch_and_bound` closes, disproves or halves cells of the unit box (the design region, scaled) until
none is open, a cell centre exceeds a target or the budget ends (`certify_rate`'s docstring). `Checkpoint`
keeps its state in an `.npz` file between runs; `Evaluator` shares each batch of cells over forked worker
processes. `RateCertificate` is the result.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from etmpc_gym.mpc.certify_cell import CellEnclosure
from etmpc_gym.mpc.tube_geometry import bisect_cells

__all__ = ["Checkpoint", "Evaluator", "RateCertificate", "branch_and_bound"]


@dataclass(frozen=True, eq=False)
class RateCertificate:
    """The outcome of `certify_rate`.

    Attributes:
        certified: Every cell closed below both targets.
        upper: The proven bound of the rate over the region (the largest closed cell's bound; `inf`
            when not certified).
        lower_found: The largest rate evaluated at a cell's centre (every value is attained: a lower
            bound of the supremum).
        spread_upper: The proven bound of each joint's input spread (`inf` when not certified).
        spread_lower_found: The largest spread evaluated at a cell's centre, per joint.
        cells: Closed cells (they tile the region).
        evaluated: Cells evaluated.
        seconds: Time taken.
        target: The rate the branch and bound tried to prove.
        spread_target: The spreads it tried to prove.
        tube_radius: The `P`-norm radius of the tube the rate is proven on.
        reason: Why it failed (`""` when certified).
        cell_lo: Closed cells' lower corners in the region's unit coordinates `(cells, d)` (`z`, then
            `v`), or `None`.
        cell_hi: Their upper corners.
    """

    certified: bool
    upper: float
    lower_found: float
    spread_upper: np.ndarray
    spread_lower_found: np.ndarray
    cells: int
    evaluated: int
    seconds: float
    target: float
    spread_target: np.ndarray
    tube_radius: float
    reason: str = ""
    cell_lo: np.ndarray | None = None
    cell_hi: np.ndarray | None = None

    @property
    def gap(self) -> float:
        """`upper - lower_found`: how far the proven bound may lie above the true supremum."""
        return self.upper - self.lower_found


class Checkpoint:
    """The branch and bound's state in an `.npz` file, tagged with the certificate's content key."""

    _FIELDS = (
        "weights",
        "active_lo",
        "active_hi",
        "closed_lo",
        "closed_hi",
        "upper",
        "spread_upper",
        "lower_found",
        "spread_found",
        "evaluated",
        "seconds",
    )

    def __init__(self, path: Path, key: str, interval: float) -> None:
        self.path, self.key, self.interval = path, key, interval
        self.written = time.perf_counter()

    def load(self) -> dict[str, Any] | None:
        """The stored state, or `None` without a file."""
        if not self.path.exists():
            return None
        with np.load(self.path, allow_pickle=False) as data:
            if str(data["key"]) != self.key:
                raise ValueError(
                    f"checkpoint {self.path} holds the state of another certificate (another map, design, "
                    "target, tube, order or split): remove it or give another file"
                )
            return {name: data[name] for name in self._FIELDS}

    def due(self) -> bool:
        """Whether `interval` seconds have passed since the last write."""
        return time.perf_counter() - self.written >= self.interval

    def save(self, state: dict[str, Any]) -> None:
        """Write `state` (atomically: a temporary file, then renamed over the checkpoint)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        partial = self.path.with_name(self.path.name + ".partial.npz")
        np.savez(partial, key=np.array(self.key), **{name: np.asarray(state[name]) for name in self._FIELDS})
        os.replace(partial, self.path)
        self.written = time.perf_counter()

    def remove(self) -> None:
        """Remove the file (the certificate closed or was disproved)."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


class Evaluator:
    """`enclosure(lo, hi)`, the cells shared out over `workers` forked processes when `workers > 1`."""

    def __init__(self, enclosure: CellEnclosure, workers: int) -> None:
        self.enclosure, self.workers, self.pool = enclosure, workers, None

    def __enter__(self) -> Evaluator:
        if self.workers > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            global _WORKER_ENCLOSURE
            _WORKER_ENCLOSURE = self.enclosure  # inherited by the forked workers
            self.pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("fork"))
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)

    def __call__(self, lo: np.ndarray, hi: np.ndarray):
        """The enclosure's four arrays on the cells `lo .. hi` (one row per cell), in their order."""
        if self.pool is None or lo.shape[0] < 2 * self.workers:
            return self.enclosure(lo, hi)
        parts = np.array_split(np.arange(lo.shape[0]), self.workers)
        results = list(self.pool.map(_evaluate_in_worker, [lo[p] for p in parts], [hi[p] for p in parts]))
        return tuple(np.concatenate([r[k] for r in results]) for k in range(4))


_WORKER_ENCLOSURE: CellEnclosure | None = None


def _evaluate_in_worker(lo: np.ndarray, hi: np.ndarray):
    assert _WORKER_ENCLOSURE is not None
    return _WORKER_ENCLOSURE(lo, hi)


def branch_and_bound(
    evaluate: Any,
    d: int,
    nu: int,
    target: float,
    spread_t: np.ndarray,
    radius: float,
    max_cells: int,
    max_seconds: float,
    batch: int,
    order: int,
    start: float,
    weights: np.ndarray | None,
    store: Checkpoint | None = None,
) -> RateCertificate:
    """The loop of `certify_rate` (its docstring) on the cells' enclosure `evaluate`."""
    state = None if store is None else store.load()
    if state is not None:
        weights = state["weights"]
    elif weights is None:
        # Weights of the split: each coordinate's own excess on the root cell, to the power 1 / (order + 1).
        probe_lo, probe_hi = np.full((d, d), 0.5), np.full((d, d), 0.5)
        for k in range(d):
            probe_lo[k, k], probe_hi[k, k] = 0.375, 0.625
        g_probe, _, g_centre, _ = evaluate(probe_lo, probe_hi)
        excess = np.where(np.isfinite(g_probe), np.maximum(g_probe - g_centre, 1e-12), 1e6)
        weights = excess ** (1.0 / (order + 1))
    weights = weights / weights.max()

    active_lo, active_hi = np.zeros((1, d)), np.ones((1, d))
    closed_lo, closed_hi = [], []
    upper, spread_upper = 0.0, np.zeros(nu)
    lower_found, spread_found = 0.0, np.zeros(nu)
    evaluated, before, evaluated_before = 0, 0.0, 0
    if state is not None:
        active_lo, active_hi = state["active_lo"], state["active_hi"]
        closed_lo, closed_hi = [state["closed_lo"]], [state["closed_hi"]]
        upper, spread_upper = float(state["upper"]), state["spread_upper"]
        lower_found, spread_found = float(state["lower_found"]), state["spread_found"]
        evaluated = evaluated_before = int(state["evaluated"])
        before = float(state["seconds"])

    def snapshot() -> dict[str, Any]:
        return {
            "weights": weights,
            "active_lo": active_lo,
            "active_hi": active_hi,
            "closed_lo": np.concatenate(closed_lo) if closed_lo else np.zeros((0, d)),
            "closed_hi": np.concatenate(closed_hi) if closed_hi else np.zeros((0, d)),
            "upper": upper,
            "spread_upper": spread_upper,
            "lower_found": lower_found,
            "spread_found": spread_found,
            "evaluated": evaluated,
            "seconds": before + time.perf_counter() - start,
        }

    def outcome(certified: bool, reason: str) -> RateCertificate:
        if store is not None:
            if reason.startswith("budget"):
                store.save(snapshot())
            else:
                store.remove()
        cells = int(sum(x.shape[0] for x in closed_lo))
        return RateCertificate(
            certified=certified,
            upper=upper if certified else math.inf,
            lower_found=lower_found,
            spread_upper=spread_upper if certified else np.full(nu, math.inf),
            spread_lower_found=spread_found,
            cells=cells if certified else 0,
            evaluated=evaluated,
            seconds=before + time.perf_counter() - start,
            target=target,
            spread_target=spread_t,
            tube_radius=radius,
            reason=reason,
            cell_lo=np.concatenate(closed_lo) if certified and closed_lo else None,
            cell_hi=np.concatenate(closed_hi) if certified and closed_hi else None,
        )

    while active_lo.shape[0]:
        if evaluated - evaluated_before >= max_cells or time.perf_counter() - start > max_seconds:
            covered = float(
                sum(np.prod(hi - lo, axis=1).sum() for lo, hi in zip(closed_lo, closed_hi, strict=True))
            )
            closed = int(sum(x.shape[0] for x in closed_lo))
            return outcome(
                False,
                f"budget exhausted after {evaluated} cells: {closed} closed, covering "
                f"{100 * covered:.3g} % of the region, {active_lo.shape[0]} open",
            )
        # Depth first (the newest cells): the queue stays short.
        cl, ch = active_lo[-batch:], active_hi[-batch:]
        active_lo, active_hi = active_lo[:-batch], active_hi[:-batch]
        evaluated += cl.shape[0]
        g_up, s_up, g_mid, s_mid = evaluate(cl, ch)
        lower_found = max(lower_found, float(np.max(g_mid)))
        spread_found = np.maximum(spread_found, np.max(s_mid, axis=0))
        if lower_found > target or np.any(spread_found > spread_t):
            return outcome(
                False,
                f"a cell centre exceeds the target (rate {lower_found:.6g} vs {target:.6g}, spread "
                f"{np.round(spread_found, 6)} vs {np.round(spread_t, 6)})",
            )
        done = (g_up <= target) & np.all(s_up <= spread_t, axis=1)
        if np.any(done):
            closed_lo.append(cl[done])
            closed_hi.append(ch[done])
            upper = max(upper, float(np.max(g_up[done])))
            spread_upper = np.maximum(spread_upper, np.max(s_up[done], axis=0))
        open_lo, open_hi = cl[~done], ch[~done]
        if open_lo.shape[0] == 0:
            continue
        halves_lo, halves_hi = bisect_cells(open_lo, open_hi, weights)
        active_lo = np.concatenate([active_lo, halves_lo])
        active_hi = np.concatenate([active_hi, halves_hi])
        if store is not None and store.due():
            store.save(snapshot())
    return outcome(True, "")
