"""`benchmarks/robust_check.py`: the design report and the Monte Carlo chunks through the sweep."""

from __future__ import annotations

import pytest

from benchmarks.robust_check import GAMMA, KINDS, design_report, main, monte_carlo, settings_for
from etmpc_gym.mpc.settings import MPCSettings


def test_the_check_runs_the_librarys_own_tube() -> None:
    # no hand-tuned fraction per robot: the tube designs itself
    assert settings_for("two_link") == settings_for("ur5") == MPCSettings(tightening="feedback")
    report = design_report("two_link")
    assert report["gamma"] == GAMMA == 0.01
    assert report["robust_bound"] >= report["gamma"]
    assert 0 < report["rho_sampled"] <= report["rho"] < 1 and report["certificate"] in (
        "falsified",
        "certified",
    )


def test_monte_carlo_counts_every_episode_and_resumes(tmp_path) -> None:
    kw = {"gamma": GAMMA, "chunk": 2, "backend": "serial"}  # the design holds 4 steps at 0.01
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
    with pytest.raises(SystemExit):
        main(["--gamma", "nan"])
