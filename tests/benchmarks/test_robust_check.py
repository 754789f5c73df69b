"""`benchmarks/robust_check.py`: the design report and the Monte Carlo chunks through the sweep."""

from __future__ import annotations

import pytest

from benchmarks.robust_check import DESIGNS, KINDS, design_report, main, monte_carlo


def test_designs_cover_their_disturbance() -> None:
    report = design_report("two_link")
    assert report["gamma"] == DESIGNS["two_link"][0]
    assert report["robust_bound"] >= report["gamma"] >= 0.01
    assert 0 < report["rho_sampled"] < report["rho"] < 1


def test_monte_carlo_counts_every_episode_and_resumes(tmp_path) -> None:
    kw = {"gamma": DESIGNS["two_link"][0], "chunk": 2, "backend": "serial"}
    summary = monte_carlo("two_link", 3, 20, 4, tmp_path, **kw)
    assert sorted(summary) == sorted(KINDS)
    for r in summary.values():
        assert r["episodes"] == 3 and r["steps"] == 60 and r["solves"] == 15 and r["held"] == 45
        assert r["x_violations"] == r["u_violations"] == r["failed"] == r["episodes_violating"] == 0
        assert r["worst_u_excess"] <= 1e-6 and r["worst_e"] > 0  # disturbed, inside U
    assert len(list((tmp_path / "cells").glob("*.json"))) == 4  # two chunks per kind
    assert monte_carlo("two_link", 3, 20, 4, tmp_path, **kw) == summary  # the rerun reads the chunks


def test_bad_counts_are_rejected() -> None:
    with pytest.raises(SystemExit):
        main(["--episodes", "0"])
