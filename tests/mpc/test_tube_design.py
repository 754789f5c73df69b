"""The self-designed feedback tube: search, falsified fixed-point rate, hold bounds, cache, certificate."""

from __future__ import annotations

import math
import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.design_feedback import tube_data, tube_pinned
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.tube import design_tube
from etmpc_gym.mpc.tube_geometry import Region
from etmpc_gym.mpc.tube_region import metric_matrix, rate_model
from etmpc_gym.robots import load_robot

GAMMA = 0.01
N = 8


@pytest.fixture(scope="module")
def mpc() -> RobustNMPC:
    """The two-link arm's tube with nothing tuned (a small horizon keeps the OCP build short)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        return RobustNMPC(
            load_robot("two_link"), MPCSettings(tightening="feedback", horizon=N), disturbance_bound=GAMMA
        )


def test_designs_without_tuning_and_covers_its_disturbance(mpc: RobustNMPC) -> None:
    anc = mpc.ancillary
    assert anc.certificate == "falsified"
    assert anc.rho_sampled <= anc.rho_found < 1 and anc.rho_found <= anc.rho < 1
    assert anc.rate_gap == pytest.approx(anc.rho - anc.rho_sampled)
    assert np.all(anc.input_spread >= anc.input_spread_sampled)
    assert mpc.robust_bound >= GAMMA
    # The plan is kept in X_R: it holds the goal and the start, inside X.
    robot = mpc.robot
    for x in (robot.x_goal, robot.x_start):
        assert np.all(anc.x_lo <= x) and np.all(x <= anc.x_hi)
    assert np.all(robot.x_min <= anc.x_lo) and np.all(anc.x_hi <= robot.x_max)
    lower, upper = mpc.state_bounds()
    assert np.all(lower[1:] >= anc.x_lo - 1e-12) and np.all(upper[1:] <= anc.x_hi + 1e-12)
    assert set(anc.choice) >= {"metric", "omega", "position_margin", "velocity_fraction", "acceleration"}


def test_the_rate_is_a_fixed_point_of_its_tube(mpc: RobustNMPC) -> None:
    """The rate was checked on the tube of the radius it gives, and no larger rate shows up there."""
    anc = mpc.ancillary
    assert anc.tube_radius == pytest.approx(anc.disturbance_gain * GAMMA / (1 - anc.rho), rel=1e-9)
    region = Region(anc.x_lo, anc.x_hi, anc.u_lo, anc.u_hi, anc.tube_radius)
    again = rate_model(mpc.F).estimate(region, anc.P, anc.A_star, samples=500, seed=7, ascent=False)
    assert again.rho <= anc.rho


def test_the_ascent_only_raises_the_sampled_maxima(mpc: RobustNMPC) -> None:
    anc = mpc.ancillary
    region = Region(anc.x_lo, anc.x_hi, anc.u_lo, anc.u_hi, anc.tube_radius)
    model = rate_model(mpc.F)
    sampled = model.estimate(region, anc.P, anc.A_star, samples=64, seed=3, ascent=False)
    falsified = model.estimate(region, anc.P, anc.A_star, samples=64, seed=3, ascent=True)
    assert sampled.kind == "sampled" and falsified.kind == "falsified"
    assert falsified.rho >= sampled.rho and falsified.rho_sampled == sampled.rho
    assert np.all(falsified.input_spread >= sampled.input_spread)
    assert falsified.rho > sampled.rho  # 64 samples do not find the worst case of a 10-d region


def test_given_knobs_win_over_the_search() -> None:
    s = MPCSettings(tightening="feedback", feedback_input_fraction=(1.0, 0.3), feedback_metric="identity")
    pinned = tube_pinned(s)
    assert pinned == {
        "omega": 15.0,
        "metric": "identity",
        "acceleration": math.inf,
    }
    assert tube_pinned(MPCSettings(feedback_input_fraction=0.3, feedback_omega=8.0))["omega"] == 8.0
    mpc = RobustNMPC(load_robot("two_link"), s, horizon=N, disturbance_bound=GAMMA)
    anc, robot = mpc.ancillary, mpc.robot
    assert anc.omega == 15.0 and anc.metric == "identity"
    np.testing.assert_allclose((anc.u_hi - anc.u_lo) / (robot.u_max - robot.u_min), [1.0, 0.3])


@settings(max_examples=40, deadline=None)
@given(m=st.integers(1, N), gamma=st.floats(0, 0.2))
def test_hold_bounds_shrink_with_the_hold_and_max_hold_is_the_last_covered(
    mpc: RobustNMPC, m: int, gamma: float
) -> None:
    design, anc = mpc.design, mpc.ancillary
    assert design.hold_bound(1) == mpc.robust_bound
    assert design.hold_bound(m) <= design.hold_bound(max(1, m - 1)) + 1e-15
    if m > 1:  # the stated bound: rho^(N-m) r_m of the unit disturbance within the terminal room
        room = mpc.robust_bound_terminal * anc.disturbance_gain * anc.rho ** (N - 1)
        reach = anc.disturbance_gain * (1 - anc.rho**m) / (1 - anc.rho) * anc.rho ** (N - m)
        assert design.hold_bound(m) == pytest.approx(min(room / reach, mpc.robust_bound_fit), rel=1e-9)
    k = design.max_hold(gamma)
    assert 0 <= k <= N
    if k >= 1:
        assert design.hold_bound(k) >= gamma
    if k < N:
        assert design.hold_bound(k + 1) < gamma
    assert mpc.max_hold(gamma) == k


def test_hold_bound_rejects_bad_arguments(mpc: RobustNMPC) -> None:
    for m in (0, N + 1, 1.5, True):
        with pytest.raises(ValueError, match="m must be an integer"):
            mpc.hold_bound(m)
    with pytest.raises(ValueError, match="gamma"):
        mpc.max_hold(-1.0)
    lipschitz = RobustNMPC(load_robot("two_link"), horizon=4)
    with pytest.raises(ValueError, match="feedback-tube design"):
        lipschitz.hold_bound(1)


def test_the_plan_inputs_are_admissible_and_tightened_boxes_are_the_ocps(mpc: RobustNMPC) -> None:
    lower, upper = mpc.design.tightened_inputs()
    assert lower.shape == (N, mpc.robot.nu)
    np.testing.assert_array_equal(mpc._bounds["lbx"][mpc._ocp.u_index], lower)
    np.testing.assert_array_equal(mpc._bounds["ubx"][mpc._ocp.u_index], upper)
    plan = mpc.solve(mpc.robot.x_goal + np.array([0.1, -0.1, 0.0, 0.0]))
    assert plan.success
    assert np.all(plan.u >= lower - 1e-6) and np.all(plan.u <= upper + 1e-6)
    # U_R's tightened boxes lie strictly inside U: an input clipped into U need not be the OCP's.
    assert np.all(lower >= mpc.robot.u_min) and np.all(upper <= mpc.robot.u_max)
    assert np.any(upper < mpc.robot.u_max)


def test_no_contracting_candidate_is_a_clear_error_naming_the_search() -> None:
    s = MPCSettings(
        tightening="feedback",
        feedback_omega=3.0,
        feedback_metric="identity",
        feedback_position_margin=math.inf,
        feedback_velocity_fraction=1.0,
        feedback_acceleration=math.inf,
        constants_samples=200,
    )
    with pytest.raises(ValueError, match="no ancillary feedback contracts.*pinned"):
        RobustNMPC(load_robot("two_link"), s, horizon=4, disturbance_bound=GAMMA)


def test_bad_tube_settings_are_rejected() -> None:
    with pytest.raises(ValueError, match="feedback_metric"):
        MPCSettings(feedback_metric="energy")
    with pytest.raises(ValueError, match="feedback_velocity_fraction"):
        MPCSettings(feedback_velocity_fraction=0.0)
    with pytest.raises(ValueError, match="feedback_acceleration"):
        MPCSettings(feedback_acceleration=-1.0)
    with pytest.raises(ValueError, match="feedback_position_margin"):
        MPCSettings(feedback_position_margin=float("nan"))


def test_the_search_is_cached_under_every_argument(tmp_path, monkeypatch, mpc: RobustNMPC) -> None:

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    data = tube_data(mpc.problem, mpc.settings, mpc.robot)
    common = {
        "zeta": 1.0,
        "pinned": {"metric": "identity", "position_margin": math.inf, "velocity_fraction": 0.5},
        "max_tightening": 0.5,
        "samples": 100,
        "seed": 0,
        "safety_factor": 1.1,
        "cache": True,
    }
    first = design_tube(mpc.F, data, 0.05, np.arange(2, 4), gamma=GAMMA, **common)
    files = sorted((tmp_path / "ancillary").glob("*.json"))
    again = design_tube(mpc.F, data, 0.05, np.arange(2, 4), gamma=GAMMA, **common)
    assert sorted((tmp_path / "ancillary").glob("*.json")) == files and len(files) == 1
    for name in ("rho", "rho_sampled", "rho_found", "tube_radius", "certificate", "metric", "omega"):
        assert getattr(again, name) == getattr(first, name)
    np.testing.assert_array_equal(again.P, first.P)
    np.testing.assert_array_equal(again.x_lo, first.x_lo)
    design_tube(mpc.F, data, 0.05, np.arange(2, 4), gamma=2 * GAMMA, **common)
    assert len(list((tmp_path / "ancillary").glob("*.json"))) == 2  # gamma is part of the key


def test_metric_is_a_lyapunov_solution_for_any_joint_weight() -> None:
    S = np.array([[2.0, 0.3], [0.3, 0.5]])
    P, A = metric_matrix(2, 0.05, 8.0, 1.0, S)
    W = np.kron(np.diag([64.0, 1.0]), S)
    np.testing.assert_allclose(A.T @ P @ A + W, P, rtol=1e-9, atol=1e-9)


# ---- the certificate on a linear map ----


def test_certificate_closes_on_a_linear_map_and_its_cells_cover_the_region() -> None:
    """On `x+ = A x + B u` the closed loop is `A*` plus the unmatched part: constant, and provable."""
    from etmpc_gym.mpc.certify_rate import certify_rate
    from etmpc_gym.mpc.tube_feedback import design_ancillary

    dt = 0.05
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    F = ca.Function("F", [x, u], [ca.vertcat(x[0] + dt * x[1] + dt**2 / 2 * u, x[1] + dt * u)])
    anc = design_ancillary(
        F, 1, dt, -np.ones(2), np.ones(2), -np.ones(1), np.ones(1), np.array([1]),
        omega=6.0, zeta=1.0, input_fraction=1.0, tube_radius=0.01, samples=100,
    )  # fmt: skip
    result = certify_rate(F, anc, max_seconds=60)
    assert result.certified and result.upper <= anc.rho
    volume = np.prod(result.cell_hi - result.cell_lo, axis=1).sum()
    assert volume == pytest.approx(1.0, rel=1e-9)  # the closed cells tile the unit region
    assert np.all(result.spread_upper >= anc.input_spread_sampled * (1 - 1e-9))
