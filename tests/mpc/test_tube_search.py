"""The tube search's knobs: the metric's exponent, the input region's shape, the per-joint relief."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.mpc.ancillary import AncillaryFeedback
from etmpc_gym.mpc.tube import fit_bound, fit_terms
from etmpc_gym.mpc.tube_search import ACCELERATIONS, METRIC_EXPONENTS, METRICS, TubeChoice, TubeRegionData
from etmpc_gym.mpc.tube_stage import RELIEF_FACTOR, RELIEF_STEPS, _relieve, _retreat

NQ = 3


def _data(**overrides) -> TubeRegionData:
    """A 3-joint region's data with a coupled mass matrix and a lifting middle joint."""
    M = np.array([[2.0, 0.4, 0.1], [0.4, 1.0, 0.2], [0.1, 0.2, 0.05]])
    fields = dict(
        x_min=np.r_[np.full(NQ, -3.0), np.full(NQ, -2.0)],
        x_max=np.r_[np.full(NQ, 3.0), np.full(NQ, 2.0)],
        u_min=np.full(NQ, -50.0),
        u_max=np.full(NQ, 50.0),
        x_goal=np.zeros(2 * NQ),
        u_goal=np.array([0.0, -4.0, 0.5]),
        x_start=np.r_[0.2, -0.5, 0.0, np.zeros(NQ)],
        u_start=np.array([0.0, -20.0, 0.6]),
        mass_matrix=M,
        horizon_time=1.0,
    )
    fields.update(overrides)
    return TubeRegionData(**fields)


def _choice(**overrides) -> TubeChoice:
    fields = dict(metric="inertia", omega=11.0, position_margin=0.5, velocity_fraction=0.25, acceleration=5.0)
    fields.update(overrides)
    return TubeChoice(**fields)


def test_the_span_box_spans_both_gravity_torques_widened_by_the_budget() -> None:
    data = _data()
    budget = 5.0 / np.diag(np.linalg.inv(data.mass_matrix))
    fraction, centre = data.input_box(_choice(input_shape="span"))
    half = fraction * (data.u_max - data.u_min) / 2
    lo, hi = centre - half, centre + half
    np.testing.assert_allclose(lo, np.minimum(data.u_start, data.u_goal) - budget)
    np.testing.assert_allclose(hi, np.maximum(data.u_start, data.u_goal) + budget)
    # The goal-centred box is three times the lifting joint's gravity change wide: the span is narrower.
    goal_fraction, goal_centre = data.input_box(_choice())
    np.testing.assert_array_equal(goal_centre, data.u_goal)
    assert fraction[1] < goal_fraction[1]
    np.testing.assert_array_equal(goal_fraction, data.input_fraction_for(_choice()))


def test_an_explicit_fraction_or_infinite_budget_keeps_the_goal_centred_box() -> None:
    fixed = _data(input_fraction=np.full(NQ, 0.3))
    for shape in ("goal", "span"):
        fraction, centre = fixed.input_box(_choice(input_shape=shape))
        np.testing.assert_array_equal(fraction, np.full(NQ, 0.3))
        np.testing.assert_array_equal(centre, fixed.u_goal)
    fraction, _ = _data().input_box(_choice(acceleration=math.inf, input_shape="span"))
    np.testing.assert_array_equal(fraction, np.ones(NQ))


def test_the_input_scale_multiplies_one_joints_budget_only() -> None:
    data = _data()
    base = _choice(input_shape="span")
    scaled = base.scaled("input", 2, 2.0, NQ)
    assert scaled.input_scale == (1.0, 1.0, 2.0) and scaled.velocity_scale is None
    f0, f1 = data.input_box(base)[0], data.input_box(scaled)[0]
    width = data.u_max - data.u_min
    np.testing.assert_array_equal(f0[:2], f1[:2])
    budget = 5.0 / np.diag(np.linalg.inv(data.mass_matrix))[2]
    assert f1[2] * width[2] / 2 - f0[2] * width[2] / 2 == pytest.approx(budget)
    assert scaled.scaled("input", 2, 0.5, NQ).input_scale == (1.0, 1.0, 1.0)
    assert "input_scale=(1, 1, 2)" in scaled.describe()


def test_the_velocity_scale_widens_one_joint_up_to_the_velocity_box() -> None:
    data = _data()
    base = _choice()
    lo0, hi0 = data.state_region(base)
    lo1, hi1 = data.state_region(base.scaled("velocity", 0, 2.0, NQ))
    np.testing.assert_array_equal(lo1[:NQ], lo0[:NQ])
    assert hi1[NQ] == pytest.approx(2 * hi0[NQ]) and hi1[NQ + 1 :].tolist() == hi0[NQ + 1 :].tolist()
    _, top = data.state_region(base.scaled("velocity", 0, 100.0, NQ))
    assert top[NQ] == data.x_max[NQ]


@settings(max_examples=30, deadline=None)
@given(eigen=st.lists(st.floats(0.01, 10.0), min_size=NQ, max_size=NQ), angle=st.floats(0, math.pi))
def test_every_metric_is_a_normalised_power_of_the_mass_matrix(eigen: list, angle: float) -> None:
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    M = R @ np.diag(eigen) @ R.T
    data = _data(mass_matrix=M)
    for metric in METRICS:
        S = data.metric_weight(_choice(metric=metric))
        assert np.trace(S) == pytest.approx(NQ)
        np.testing.assert_allclose(S, S.T, atol=1e-12)
        assert np.linalg.eigvalsh(S).min() > 0
        p = METRIC_EXPONENTS[metric]
        w, V = np.linalg.eigh(M)
        expected = (V * w**p) @ V.T
        np.testing.assert_allclose(S, expected * NQ / np.trace(expected), rtol=1e-9, atol=1e-12)


def test_bad_shapes_and_metrics_are_rejected() -> None:
    data = _data()
    with pytest.raises(ValueError, match="input_shape"):
        data.input_box(_choice(input_shape="wide"))
    with pytest.raises(ValueError, match="metric"):
        data.metric_weight(_choice(metric="energy"))


def _anc(x_lo, x_hi, u_lo, u_hi, spread) -> AncillaryFeedback:
    nx = x_lo.size
    return AncillaryFeedback(
        P=np.eye(nx),
        A_star=np.eye(nx) * 0.5,
        rho=0.9,
        rho_sampled=0.9,
        disturbance_gain=1.0,
        state_spread=np.ones(nx),
        input_spread=np.asarray(spread, float),
        u_lo=u_lo,
        u_hi=u_hi,
        omega=10.0,
        zeta=1.0,
        _gain=None,
        x_lo=x_lo,
        x_hi=x_hi,
    )


def test_the_fit_bound_is_the_smallest_fit_term() -> None:
    anc = _anc(
        np.full(4, -1.0), np.array([1.0, 2.0, 0.5, 1.0]), np.array([-1.0, -3.0]), np.ones(2), [2.0, 1.0]
    )
    state, inputs = fit_terms(anc, np.zeros(4), np.zeros(2), 0.5)
    # limit radius 1 / (1 - 0.9) = 10: a margin m gives 0.5 m / (10 spread).
    np.testing.assert_allclose(state, [0.05, 0.05, 0.025, 0.05])
    np.testing.assert_allclose(inputs, [0.025, 0.05])
    assert fit_bound(anc, np.zeros(4), np.zeros(2), 0.5) == pytest.approx(0.025)
    # A goal on the edge has no margin: no fit at all.
    assert fit_bound(anc, np.r_[1.0, 0, 0, 0], np.zeros(2), 0.5) == 0.0


def test_the_relief_widens_the_binding_joint_while_the_fit_grows() -> None:
    data = _data()
    start = _choice(input_shape="span")
    calls: list[TubeChoice] = []

    def screen(choice: TubeChoice, exact: bool = False) -> float:
        """Joint 1's input binds until its scale reaches 1.5^2; wider, the rate costs more than it wins."""
        calls.append(choice)
        scale = 1.0 if choice.input_scale is None else choice.input_scale[1]
        fit = min(0.01 * scale, 0.0225) - 0.001 * max(scale - 2.25, 0.0)
        inputs = np.array([1.0, 0.01 * scale, 1.0])
        terms[choice] = (np.ones(2 * NQ), inputs)
        return fit

    terms: dict = {}
    ranked = [(screen(start), start)]
    calls.clear()
    out = _relieve(ranked, screen, terms, data, {})
    best = out[0][1]
    assert best.input_scale == pytest.approx((1.0, RELIEF_FACTOR**2, 1.0))
    assert len(calls) == 3 and len(calls) <= RELIEF_STEPS  # two accepted widenings and one rejected
    assert [score for score, _ in out] == sorted((score for score, _ in out), reverse=True)
    # Same input, same result (no randomness), and a pinned budget is never relieved.
    again = _relieve(ranked, screen, dict(terms), data, {})
    assert [c for _, c in again] == [c for _, c in out]
    assert _relieve(ranked, screen, terms, data, {"acceleration": 5.0}) == ranked


def test_a_binding_position_margin_ends_the_relief() -> None:
    data = _data()
    start = _choice()
    terms = {start: (np.r_[0.001, np.ones(2 * NQ - 1)], np.ones(NQ))}

    def screen(choice: TubeChoice, exact: bool = False) -> float:
        raise AssertionError("no candidate should be screened")

    assert _relieve([(0.001, start)], screen, terms, data, {}) == [(0.001, start)]


def test_a_retreat_shrinks_the_first_unpinned_region_knob_and_resets_the_scales() -> None:
    relieved = _choice(acceleration=20.0).scaled("input", 0, 1.5, NQ).scaled("velocity", 1, 1.5, NQ)
    smaller = _retreat(relieved, {})
    assert smaller == _choice(acceleration=10.0)
    assert _retreat(_choice(acceleration=min(ACCELERATIONS)), {}) == _choice(
        acceleration=min(ACCELERATIONS), velocity_fraction=0.12
    )
    assert _retreat(relieved, {"acceleration": 20.0}).velocity_fraction == 0.12
    smallest = _choice(acceleration=min(ACCELERATIONS), velocity_fraction=0.12, position_margin=0.12)
    assert _retreat(smallest, {}) is None
    pinned = {"acceleration": 20.0, "velocity_fraction": 0.25, "position_margin": 0.5}
    assert _retreat(relieved, pinned) is None


#: The 2-link arm's design before the extended search existed (N = 20, dt = 0.05, disturbance 0.005, every
#: knob searched): the first stage must still give it, to the last digit.
TWO_LINK_FIRST_STAGE = {
    "rho": 0.8851547022681315,
    "rho_sampled": 0.863420049175305,
    "input_spread": [67.39623667451218, 27.428917201709325],
    "robust_bound": 0.04227721928213589,
    "alpha": 0.08656184975241704,
}


def _stages(monkeypatch) -> list[bool]:
    """Record the stages `design_tube` runs (`extended` of each `search_stage`)."""
    import etmpc_gym.mpc.tube as tube

    calls: list[bool] = []
    real = tube.search_stage

    def spy(*args, extended: bool = False, **kwargs):
        calls.append(extended)
        return real(*args, extended=extended, **kwargs)

    monkeypatch.setattr(tube, "search_stage", spy)
    return calls


def test_the_two_link_default_design_is_the_first_stages_unchanged(tmp_path, monkeypatch) -> None:
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.mpc.settings import MPCSettings
    from etmpc_gym.robots import load_robot

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    calls = _stages(monkeypatch)
    mpc = RobustNMPC(load_robot("two_link"), MPCSettings(tightening="feedback"), disturbance_bound=0.005)
    assert calls == [False]  # it covers 0.005: the extended search never runs
    anc, expected = mpc.ancillary, TWO_LINK_FIRST_STAGE
    assert anc.rho == expected["rho"] and anc.rho_sampled == expected["rho_sampled"]
    assert anc.input_spread.tolist() == expected["input_spread"]
    assert mpc.robust_bound == expected["robust_bound"] and mpc.terminal.alpha == expected["alpha"]
    assert set(anc.choice) == {"metric", "omega", "position_margin", "velocity_fraction", "acceleration"} | {
        "input_fraction"
    }


def test_a_bound_the_first_stage_does_not_cover_escalates(tmp_path, monkeypatch) -> None:
    import contextlib
    import warnings

    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.mpc.settings import MPCSettings
    from etmpc_gym.robots import load_robot

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    calls = _stages(monkeypatch)
    pinned = dict(
        feedback_omega=15.0,
        feedback_metric="identity",
        feedback_position_margin=0.12,
        feedback_velocity_fraction=0.25,
        feedback_acceleration=20.0,
        constants_samples=300,
    )
    s = MPCSettings(tightening="feedback", horizon=6, **pinned)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            RobustNMPC(load_robot("two_link"), s, disturbance_bound=0.3)
        except ValueError as err:  # no stage designs at 0.3: the message names both
            assert "the extended search" in str(err)
    assert calls == [False, True]
    # The stages are cached apart: again, neither searches.
    calls.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with contextlib.suppress(ValueError):
            RobustNMPC(load_robot("two_link"), s, disturbance_bound=0.3)
    assert calls == []


#: UR5's design of the 1000-episode adversarial campaign (N = 20, dt = 0.05, disturbance 0.01, every knob
#: searched), as the search gave it before the extended stage existed.
UR5_CAMPAIGN = {
    "rho": 0.9141780585618655,
    "input_spread": [
        41.6083781559828,
        69.45586576753715,
        29.39306248153031,
        8.528479028360563,
        6.136195545498315,
        0.4797174041885336,
    ],
    "robust_bound": 0.01763210057237241,
}


@pytest.mark.slow
def test_the_ur5_campaign_design_is_the_first_stages_unchanged(tmp_path, monkeypatch) -> None:
    from etmpc_gym.cost import QuadraticCost
    from etmpc_gym.mpc.design import constants_cache_key, design_robust
    from etmpc_gym.mpc.problem import OCPProblem
    from etmpc_gym.mpc.settings import MPCSettings
    from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
    from etmpc_gym.robots import load_robot

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    calls = _stages(monkeypatch)
    robot = load_robot("ur5")
    s = MPCSettings(tightening="feedback", disturbance_bound=0.01)
    f = continuous_dynamics(robot.model)
    problem = OCPProblem.for_robot(
        robot, QuadraticCost.for_robot(robot, s.Q, s.R), f, rk4_step(f, s.dt), s.dt
    )
    design = design_robust(problem, s, robot, constants_cache_key(problem, s, robot.model))  # no solver
    assert calls == [False]
    assert design.ancillary.rho == UR5_CAMPAIGN["rho"]
    assert design.ancillary.input_spread.tolist() == UR5_CAMPAIGN["input_spread"]
    assert design.robust_bound == UR5_CAMPAIGN["robust_bound"]
