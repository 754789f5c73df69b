from __future__ import annotations

import numpy as np

from benchmarks.paper_example import PaperExample, run, write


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
    paths = write(result, tmp_path)
    for name in ("fig1_distance.png", "fig2_triggers.png", "paper_example.csv", "paper_example.md"):
        assert (tmp_path / name).stat().st_size > 0
    assert len(paths) == 6
