"""The scoreboard's statistics against hand-computed values, a reference written here, and `rliable`."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from benchmarks.bench.results import compare_results
from benchmarks.bench.statistics import (
    holm,
    iqm,
    probability_of_improvement,
    score_matrix,
    stratified_bootstrap_ci,
)

MATRICES = arrays(
    float,
    st.tuples(st.integers(1, 9), st.integers(1, 4)),
    elements=st.floats(-100, 100, allow_nan=False, width=32),
)


def _reference_iqm(values: np.ndarray) -> float:
    """The interquartile mean written out: drop floor(n/4) from each end of the sorted scores."""
    ordered = sorted(np.ravel(values).tolist())
    cut = len(ordered) // 4
    middle = ordered[cut : len(ordered) - cut]
    return sum(middle) / len(middle)


def _reference_holm(p: list[float]) -> list[float]:
    """Holm's adjustment from its definition: max over the smaller-or-equal ranks of (m - rank) p."""
    m = len(p)
    order = sorted(range(m), key=lambda i: p[i])
    out = [0.0] * m
    for rank, i in enumerate(order):
        out[i] = min(1.0, max((m - r) * p[order[r]] for r in range(rank + 1)))
    return out


def test_iqm_by_hand() -> None:
    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)  # 3, 4, 5, 6: the outliers trimmed
    assert iqm([[0, 10], [20, 30]]) == pytest.approx(15.0)  # one of four trimmed at each end
    assert iqm([7.0]) == 7.0
    assert iqm([1, 2, 3]) == pytest.approx(2.0)  # floor(3/4) = 0: the mean
    with pytest.raises(ValueError, match="at least one score"):
        iqm([])


@settings(max_examples=60, deadline=None)
@given(MATRICES)
def test_iqm_equals_the_reference_and_rliable(matrix: np.ndarray) -> None:
    assert iqm(matrix) == pytest.approx(_reference_iqm(matrix), abs=1e-9)
    metrics = pytest.importorskip("rliable.metrics")
    assert iqm(matrix) == pytest.approx(float(metrics.aggregate_iqm(matrix)), abs=1e-9)


def test_probability_of_improvement_by_hand() -> None:
    # task 1: x = (3, 1), y = (2, 2): pairs 3>2, 3>2, 1<2, 1<2 -> 0.5; task 2: x = (5, 5), y = (5, 4):
    # 5=5 (half), 5>4, 5=5 (half), 5>4 -> 0.75; averaged over the tasks: 0.625
    x = np.array([[3.0, 5.0], [1.0, 5.0]])
    y = np.array([[2.0, 5.0], [2.0, 4.0]])
    assert probability_of_improvement(x, y) == pytest.approx(0.625)
    assert probability_of_improvement(y, x) == pytest.approx(0.375)
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(x, y[:, :1])


@settings(max_examples=40, deadline=None)
@given(MATRICES, st.integers(1, 6), st.randoms(use_true_random=False))
def test_probability_of_improvement_equals_rliable(x: np.ndarray, runs_y: int, rng) -> None:
    y = np.round(np.array([[rng.uniform(-100, 100) for _ in range(x.shape[1])] for _ in range(runs_y)]))
    value = probability_of_improvement(x, y)
    assert value + probability_of_improvement(y, x) == pytest.approx(1.0)  # ties count half on each side
    metrics = pytest.importorskip("rliable.metrics")
    assert value == pytest.approx(float(metrics.probability_of_improvement(x, y)), abs=1e-9)


def test_holm_by_hand() -> None:
    # sorted 0.01, 0.02, 0.04, 0.5 times 4, 3, 2, 1 = 0.04, 0.06, 0.08, 0.5 (already increasing)
    assert holm([0.04, 0.5, 0.01, 0.02]) == pytest.approx([0.08, 0.5, 0.04, 0.06])
    # the running maximum: sorted 0.03 * 3 = 0.09, then 0.04 * 2 = 0.08 is lifted to 0.09
    assert holm([0.04, 0.03, 0.6]) == pytest.approx([0.09, 0.09, 0.6])
    assert holm([0.9, 0.8]) == [1.0, 1.0]  # capped
    adjusted = holm([0.01, float("nan"), 0.02])
    assert np.isnan(adjusted[1]) and adjusted[0] == pytest.approx(0.02) and adjusted[2] == pytest.approx(0.02)
    with pytest.raises(ValueError, match=r"p-values must be in \[0, 1\]"):
        holm([0.5, 1.5])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=1, max_size=12))
def test_holm_equals_the_reference_and_statsmodels(p: list[float]) -> None:
    adjusted = holm(p)
    assert adjusted == pytest.approx(_reference_holm(p), abs=1e-12)
    assert all(a >= b - 1e-15 for a, b in zip(adjusted, p, strict=True))  # never below the raw p
    multitest = pytest.importorskip("statsmodels.stats.multitest")
    expected = multitest.multipletests(p, method="holm")[1]
    assert adjusted == pytest.approx(expected.tolist(), abs=1e-12)


def _reference_stratified(matrix: np.ndarray, reps: int, seed: int) -> tuple[float, float]:
    """The stratified bootstrap written out: per resample, each task's column drawn with replacement."""
    rng = np.random.default_rng(seed)
    runs, tasks = matrix.shape
    values = []
    for _ in range(reps):
        picks = rng.integers(0, runs, size=(runs, tasks))
        values.append(
            _reference_iqm(np.array([[matrix[picks[i, j], j] for j in range(tasks)] for i in range(runs)]))
        )
    low, high = np.percentile(values, [2.5, 97.5])
    return float(low), float(high)


def test_stratified_bootstrap_equals_the_reference_and_keeps_every_task() -> None:
    rng = np.random.default_rng(3)
    matrix = np.column_stack([rng.normal(0, 1, 8), rng.normal(50, 10, 8), rng.normal(-20, 3, 8)])
    assert stratified_bootstrap_ci(matrix, reps=300, seed=5) == pytest.approx(
        _reference_stratified(matrix, 300, 5), abs=1e-12
    )
    # every resample keeps every task: the mean of task means is bracketed by each task's extremes
    low, high = stratified_bootstrap_ci(matrix, lambda m: float(m.mean()), reps=400)
    assert matrix.min(axis=0).mean() <= low <= matrix.mean() <= high <= matrix.max(axis=0).mean()
    one = np.array([[1.0, 2.0]])
    assert stratified_bootstrap_ci(one) == (1.5, 1.5)  # a single run: no spread
    constant = np.full((5, 2), 4.0)
    assert stratified_bootstrap_ci(constant) == (4.0, 4.0)
    with pytest.raises(ValueError, match="confidence"):
        stratified_bootstrap_ci(matrix, confidence=1.0)
    with pytest.raises(ValueError, match="reps"):
        stratified_bootstrap_ci(matrix, reps=0)
    with pytest.raises(ValueError, match="non-empty"):
        stratified_bootstrap_ci(np.zeros((0, 2)))


def test_stratified_bootstrap_agrees_with_rliable() -> None:
    library = pytest.importorskip("rliable.library")
    metrics = pytest.importorskip("rliable.metrics")
    rng = np.random.default_rng(11)
    matrix = np.column_stack([rng.normal(10 * j, 5 + j, 12) for j in range(4)])
    ours = stratified_bootstrap_ci(matrix, reps=4000, seed=1)
    _, intervals = library.get_interval_estimates(
        {"agent": matrix}, lambda scores: np.array([metrics.aggregate_iqm(scores)]), reps=4000
    )
    theirs = intervals["agent"][:, 0]
    width = theirs[1] - theirs[0]
    # two independent resamplings of the same distribution: the ends agree to a few % of the width
    assert ours[0] == pytest.approx(theirs[0], abs=0.08 * width)
    assert ours[1] == pytest.approx(theirs[1], abs=0.08 * width)


def _doc(scores_a: dict[str, list[float]], scores_b: dict[str, list[float]]) -> tuple[dict, dict]:
    seeds = list(range(len(next(iter(scores_a.values())))))
    tasks = [{"name": name} for name in scores_a]

    def card(scores: dict[str, list[float]]) -> dict:
        return {
            "overall": {"score": {"mean": float(np.mean(list(scores.values())))}},
            "tasks": {
                name: {
                    "status": "ok",
                    "score": {"mean": float(np.mean(values))},
                    "episodes": [{"seed": s, "score": v} for s, v in zip(seeds, values, strict=True)],
                }
                for name, values in scores.items()
            },
        }

    bench_ = {"name": "t", "hash": "h", "parameters": {"tasks": tasks, "seeds": seeds}}
    return {"benchmark": bench_, "agents": {"x": card(scores_a)}}, {
        "benchmark": bench_,
        "agents": {"x": card(scores_b)},
    }


def test_compare_holm_adjusts_across_the_tasks_of_a_pair() -> None:
    seeds = 8  # the smallest sign-flip p of 8 pairs is 2 / 256
    base = [float(v) for v in range(seeds)]
    a, b = _doc({"t1": base, "t2": base, "t3": base}, {"t1": [v + 10 for v in base], "t2": base, "t3": base})
    rows = {r["task"]: r for r in compare_results(a, b)}
    assert rows["t1"]["p_value"] == pytest.approx(2 / 2**seeds)
    assert rows["t1"]["p_holm"] == pytest.approx(3 * 2 / 2**seeds)  # three tasks compared
    assert rows["t1"]["significant"] and not rows["t2"]["significant"]
    assert rows["t2"]["p_holm"] == 1.0 and "p_holm" in rows["overall"]
    # with 4 seeds the raw p (2/16) cannot pass 0.05 at all, let alone adjusted
    a4, b4 = _doc({"t1": base[:4], "t2": base[:4]}, {"t1": [v + 10 for v in base[:4]], "t2": base[:4]})
    short = {r["task"]: r for r in compare_results(a4, b4)}
    assert short["t1"]["p_holm"] == pytest.approx(0.25) and not short["t1"]["significant"]


def test_score_matrix_counts_na_tasks_as_zero() -> None:
    card = {
        "tasks": {
            "a": {"status": "ok", "episodes": [{"seed": 3, "score": 5.0}, {"seed": 1, "score": -2.0}]},
            "b": {"status": "n/a", "reason": "no"},
        }
    }
    np.testing.assert_array_equal(score_matrix(card, ["a", "b"], [1, 3]), [[-2.0, 0.0], [5.0, 0.0]])


def test_sign_patterns_of_the_holm_family_are_exact() -> None:
    # the exact sign-flip p of d = (1, 1, 1) is 2 / 8 (all + or all -), whatever the magnitudes
    from benchmarks.bench.results import sign_flip_p

    for d in itertools.product((1.0, 2.0), repeat=3):
        assert sign_flip_p(np.array(d)) == pytest.approx(0.25)
