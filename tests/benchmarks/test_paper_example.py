from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from benchmarks.paper_example import PaperExample, main, markdown, run, write
from etmpc_gym.errors import GuaranteeWarning


def test_paper_example_end_to_end(tmp_path) -> None:
    config = PaperExample(steps=45)
    result = run(config)
    nominal = np.asarray(result["logs"]["et_nominal"].solved)
    # Nominal: e = 0, so the rule only solves at the start and when the plan (N = 20) runs out.
    assert np.flatnonzero(nominal).tolist() == [0, 20, 40]
    summary = result["summary"]
    assert summary["periodic_nominal"]["solves"] == 45
    assert summary["et_nominal"]["violations"] == 0
    assert summary["et_perturbed"]["ultimate_bound"] < 0.1
    # The self-triggered row beside the event-triggered one: nominal, the tube is empty and the plan runs
    # to its end between measurements; perturbed, it measures less than every step and stays in X.
    assert summary["self_nominal"]["measurements"] == summary["self_nominal"]["solves"] == 3
    assert summary["self_perturbed"]["measurements"] < summary["periodic_perturbed"]["measurements"] == 45
    assert summary["self_perturbed"]["violations"] == 0
    assert summary["self_perturbed"]["ultimate_bound"] < 0.1
    assert "| self perturbed |" in markdown(result) and "| measurements |" in markdown(result)
    paths = write(result, tmp_path)
    for name in ("fig1_distance.png", "fig2_triggers.png", "paper_example.csv", "paper_example.md"):
        assert (tmp_path / name).stat().st_size > 0
    assert len(paths) == 6
    # strict JSON: L_E is NaN in discrete time and must not be written as NaN
    text = (tmp_path / "paper_example.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert "NaN" not in text and data
    # The paper's Lipschitz radii: the bound is far below the disturbance, and the summary says so.
    assert not data["guaranteed"] and data["robust_bound"] < config.disturbance_bound
    assert "guarantee void" in markdown(result)
    # ... and ours beside it: the same perturbed run with the feedback tube, whose bound covers it.
    tube = data["other_tightening"]
    assert tube["tightening"] == "feedback" and tube["guaranteed"] and tube["rho"] < 1
    assert summary["et_perturbed_feedback"]["violations"] == 0
    assert "et perturbed feedback" in markdown(result) and "recursive feasibility guaranteed" in markdown(
        result
    )


def test_feedback_tube_covers_the_example_disturbance() -> None:
    config = PaperExample(steps=25, tightening="feedback")
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)  # no "guarantee void" at the example's bound
        result = run(config)
    assert result["guaranteed"] and result["robust_bound"] >= config.disturbance_bound > 0
    assert 0 < result["rho"] < 1
    assert result["summary"]["et_perturbed"]["violations"] == 0
    assert result["summary"]["periodic_perturbed"]["violations"] == 0
    text = markdown(result)
    assert "feedback tube" in text and "recursive feasibility guaranteed" in text


def test_bad_tightening_is_rejected() -> None:
    with pytest.raises(ValueError, match="tightening must be one of"):
        PaperExample(tightening="tube")
    with pytest.raises(SystemExit):
        main(["--tightening", "tube"])


def test_json_safe() -> None:
    from benchmarks.paper_example import json_safe

    value = {"a": math.nan, "b": [math.inf, -math.inf, np.float64(1.5)], "c": np.array([1, 2])}
    assert json_safe(value) == {"a": None, "b": ["inf", "-inf", 1.5], "c": [1, 2]}


def test_holds_in_the_first_20_steps_count_only_the_steps_run() -> None:
    # A 3-step run solves at its first step and holds at most 2: not "19 of the first 20".
    result = run(PaperExample(steps=3))
    for name in ("et_nominal", "et_perturbed", "et_perturbed_box"):
        solved = result["logs"][name].solved
        assert len(solved) == 3
        assert result["summary"][name]["holds_in_first_20"] == 3 - sum(solved) <= 2


def test_an_explicit_steps_wins_over_quick(tmp_path) -> None:
    result = main(["--quick", "--steps", "3", "--out", str(tmp_path)])
    assert result["config"]["steps"] == 3
    assert len(result["logs"]["et_nominal"].solved) == 3


def test_video_writes_one_gif_per_agent_and_the_comparison(tmp_path) -> None:
    pytest.importorskip("imageio", reason="the viewer extra writes the videos")
    main(["--quick", "--steps", "3", "--video", "--out", str(tmp_path)])
    names = sorted(p.name for p in (tmp_path / "video").iterdir())
    assert names == ["comparison.gif", "et_0.5.gif", "periodic_1.gif"]
