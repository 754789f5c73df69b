"""`python -m benchmarks.track_sweep`: the tube over a tracking task's sweep, summarised."""

from __future__ import annotations

import pytest

from benchmarks.track_sweep import main, summarize


def test_the_two_link_tracking_design_covers_its_bound_and_its_guard_refuses_nothing() -> None:
    r = summarize("two_link/track/uniform", {}, 1)
    assert r["tightening"] == "feedback" and r["robust_bound"] >= 0.01 and r["max_hold"] > 1
    assert r["draws"] == 1 and r["refused"] == 0
    assert r["invariance"][0] >= 0.01 and r["alpha"][0] > 0


def test_a_bad_option_or_seed_count_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--option", "spread"])
    assert "NAME=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--seeds", "0"])
    assert "--seeds must be >= 1" in capsys.readouterr().err
