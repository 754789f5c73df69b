"""Statistics of the scoreboard: interquartile mean, stratified bootstrap, probability of improvement, Holm.

The conventions are those of Agarwal et al. (2021), "Deep reinforcement learning at the edge of the
statistical precipice" (the `rliable` library), on a score matrix of shape `(runs, tasks)`: one row per
seed (or per training seed), one column per task.

- `iqm`: the interquartile mean of every score of the matrix (the mean of the middle 50 %, a quarter
  trimmed at each end: robust to a few failed episodes, more efficient than the median).
- `stratified_bootstrap_ci`: a percentile interval of a statistic, resampling the runs with replacement
  *within each task* (tasks are the strata: every resample keeps every task, with as many runs as it had).
- `probability_of_improvement`: `P(X > Y)` averaged over tasks, the Mann-Whitney statistic of each task's
  runs of two agents (ties count half).
- `holm`: Holm's step-down adjustment of a family of p-values (the family-wise error stays at most the
  level for any dependence between the tests).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["holm", "iqm", "probability_of_improvement", "score_matrix", "stratified_bootstrap_ci"]


def _matrix(scores: np.ndarray | Sequence, name: str = "scores") -> np.ndarray:
    array = np.asarray(scores, dtype=float)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.size == 0:
        raise ValueError(f"{name} must be a non-empty (runs, tasks) array, got shape {array.shape}")
    return array


def iqm(scores: np.ndarray | Sequence) -> float:
    """The interquartile mean of all scores: the mean after trimming 25 % at each end (scipy's `trim_mean`).

    With `n` scores, `floor(n / 4)` are cut from each end (so up to 3 scores it is the plain mean).

    Raises:
        ValueError: No scores.
    """
    values = np.sort(np.asarray(scores, dtype=float).ravel())
    if values.size == 0:
        raise ValueError("iqm needs at least one score")
    cut = int(0.25 * values.size)
    return float(values[cut : values.size - cut].mean())


def stratified_bootstrap_ci(
    scores: np.ndarray | Sequence,
    statistic: Callable[[np.ndarray], float] = iqm,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile interval of `statistic` over bootstrap resamples stratified by task.

    Args:
        scores: `(runs, tasks)` (a 1-D array is one task).
        statistic: A function of a `(runs, tasks)` matrix (default `iqm`).
        reps: Resamples.
        confidence: Coverage of the interval, in (0, 1).
        seed: Seed of the resampling (`numpy.random.default_rng`).

    Returns:
        `(low, high)`; both the statistic itself when there is a single run.

    Raises:
        ValueError: An empty matrix, `reps < 1` or `confidence` outside (0, 1).
    """
    matrix = _matrix(scores)
    if not (isinstance(reps, int) and reps >= 1):
        raise ValueError(f"reps must be an integer >= 1, got {reps!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    runs, tasks = matrix.shape
    if runs < 2:
        value = float(statistic(matrix))
        return value, value
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, runs, size=(reps, runs, tasks))  # run indices drawn within each task
    resampled = np.take_along_axis(matrix[None, :, :], picks, axis=1)
    values = np.array([statistic(sample) for sample in resampled])
    tail = 50.0 * (1 - confidence)
    low, high = np.percentile(values, [tail, 100 - tail])
    return float(low), float(high)


def probability_of_improvement(scores_x: np.ndarray | Sequence, scores_y: np.ndarray | Sequence) -> float:
    """`P(X > Y) + P(X = Y) / 2` per task, averaged over tasks (`(runs, tasks)` each, runs may differ).

    Raises:
        ValueError: Empty matrices, or a different number of tasks.
    """
    x, y = _matrix(scores_x, "scores_x"), _matrix(scores_y, "scores_y")
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"scores_x and scores_y must have the same tasks, got {x.shape[1]} and {y.shape[1]}")
    per_task = []
    for j in range(x.shape[1]):
        a, b = x[:, j][:, None], y[:, j][None, :]
        per_task.append(float(np.mean((a > b) + 0.5 * (a == b))))
    return float(np.mean(per_task))


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given (NaN stays NaN and is not counted).

    The `i`-th smallest of the `m` p-values is multiplied by `m - i` (`i` from 0), the running maximum
    taken and capped at 1: rejecting where the adjusted value is below `alpha` controls the family-wise
    error at `alpha`.

    Raises:
        ValueError: A p-value outside [0, 1].
    """
    p = np.asarray(p_values, dtype=float)
    finite = np.flatnonzero(np.isfinite(p))
    if np.any((p[finite] < 0) | (p[finite] > 1)):
        raise ValueError(f"p-values must be in [0, 1], got {p[finite].tolist()}")
    adjusted = np.full(p.shape, math.nan)
    order = finite[np.argsort(p[finite], kind="stable")]
    m, running = len(order), 0.0
    for i, index in enumerate(order):
        running = max(running, min(1.0, (m - i) * p[index]))
        adjusted[index] = running
    return adjusted.tolist()


def score_matrix(card: dict, tasks: Sequence[str], seeds: Sequence[int]) -> np.ndarray:
    """An agent's per-episode scores as a `(seeds, tasks)` matrix; a task it is n/a on counts 0.

    Args:
        card: The agent's scorecard (`scoring.scorecard`).
        tasks: The task names, in column order.
        seeds: The seeds, in row order.
    """
    matrix = np.zeros((len(seeds), len(tasks)))
    row = {seed: i for i, seed in enumerate(seeds)}
    for j, name in enumerate(tasks):
        task = card["tasks"][name]
        if task["status"] == "ok":
            for episode in task["episodes"]:
                matrix[row[episode["seed"]], j] = episode["score"]
    return matrix
