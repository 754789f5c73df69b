"""The gravity-relative input band: its gravity, the rate model in net torques, the OCP's rows, an NMPC."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import etmpc_gym.mpc.design_feedback as design_feedback
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.mpc.transcription import transcribe
from etmpc_gym.mpc.tube import input_band
from etmpc_gym.mpc.tube_band import BandedTerminal, InputBand, gravity_function, gravity_spread
from etmpc_gym.mpc.tube_jacobian import RK4Jacobians
from etmpc_gym.mpc.tube_rates import RateModel
from etmpc_gym.mpc.tube_region import metric_matrix
from etmpc_gym.mpc.tube_search import TubeChoice, TubeRegionData
from etmpc_gym.robots import load_robot

#: The 2-link arm's tube pinned but for the band (a design of a few seconds).
BAND = {
    "feedback_omega": 15.0,
    "feedback_metric": "identity",
    "feedback_position_margin": 0.12,
    "feedback_velocity_fraction": 0.25,
    "feedback_acceleration": 80.0,
    "constants_samples": 300,
}


@pytest.fixture(scope="module")
def two_link():
    robot = load_robot("two_link")
    return robot, rk4_step(continuous_dynamics(robot.model), 0.05)


@pytest.mark.parametrize("name", ["two_link", "ur5", "panda"])
def test_the_gravity_function_is_pinocchios(name: str) -> None:
    robot = load_robot(name)
    g, data = gravity_function(robot.model), robot.model.createData()
    rng = np.random.default_rng(3)
    for q in rng.uniform(robot.x_min[: robot.nq], robot.x_max[: robot.nq], (10, robot.nq)):
        expected = pin.computeGeneralizedGravity(robot.model, data, q)
        np.testing.assert_allclose(np.array(g(q)).ravel(), expected, rtol=1e-10, atol=1e-10)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_rate_model_in_net_torques_is_the_plain_one_at_the_plans_input(two_link, seed: int) -> None:
    robot, F = two_link
    gravity = gravity_function(robot.model)
    plain, band = RateModel(F), RateModel(F, gravity=gravity)
    rng = np.random.default_rng(seed)
    Z = rng.uniform(robot.x_min, robot.x_max, (5, 4))
    D = rng.uniform(-5.0, 5.0, (5, 2))
    E = rng.normal(0.0, 1e-3, (5, 4))
    P, A_star = metric_matrix(2, 0.05, 15.0, 1.0, np.eye(2))
    U = D + np.array([np.array(gravity(z[:2])).ravel() for z in Z])
    J0, K0 = plain.jacobians(Z, U, E, P, A_star)
    J1, K1 = band.jacobians(Z, D, E, P, A_star)
    np.testing.assert_allclose(J1, J0, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(K1, K0, rtol=1e-9, atol=1e-9)
    # With the analytical Jacobians too: the plan's and the state's points at the plan's input.
    band.analytic = RK4Jacobians(robot.model, 0.05)
    J2, K2 = band.jacobians(Z, D, E, P, A_star)
    np.testing.assert_allclose(J2, J0, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(K2, K0, rtol=1e-7, atol=1e-7)
    A, B = band.analytic(Z, D)  # at plan points: the input g(z) + d
    A0, B0 = RK4Jacobians(robot.model, 0.05)(Z, U)
    np.testing.assert_array_equal(A, A0)
    np.testing.assert_array_equal(B, B0)


def test_the_gravity_spread_bounds_the_torques_change(two_link) -> None:
    robot, _ = two_link
    P, _ = metric_matrix(2, 0.05, 15.0, 1.0, np.eye(2))
    low, high = np.array([-0.5, 0.2]), np.array([0.3, 1.0])
    spread = gravity_spread(robot.model, low, high, P, samples=256)
    # |g_i(q + dq) - g_i(q)| <= spread_i ||(dq, 0)||_P along segments in the box (mean-value theorem).
    data, rng = robot.model.createData(), np.random.default_rng(0)
    for _ in range(200):
        q0, q1 = rng.uniform(low, high), rng.uniform(low, high)
        change = pin.computeGeneralizedGravity(robot.model, data, q1) - pin.computeGeneralizedGravity(
            robot.model, data, q0
        )
        e = np.r_[q1 - q0, 0.0, 0.0]
        assert np.all(np.abs(change) <= spread * np.sqrt(e @ P @ e) * (1 + 1e-6) + 1e-12)


def test_the_band_half_is_the_budgets_torque() -> None:
    M = np.array([[2.0, 0.3], [0.3, 0.5]])
    data = TubeRegionData(
        x_min=-np.ones(4),
        x_max=np.ones(4),
        u_min=-np.full(2, 50.0),
        u_max=np.full(2, 50.0),
        x_goal=np.zeros(4),
        u_goal=np.zeros(2),
        x_start=np.zeros(4),
        u_start=np.zeros(2),
        mass_matrix=M,
    )
    choice = TubeChoice("identity", 15.0, 0.12, 0.25, 10.0, input_shape="band")
    np.testing.assert_allclose(data.band_half(choice), 10.0 / np.diag(np.linalg.inv(M)))
    # The box of a band design is all of U; a wide budget stops at U's half width.
    np.testing.assert_array_equal(data.input_region(choice)[0], data.u_min)
    wide = TubeChoice("identity", 15.0, 0.12, 0.25, 1e6, input_shape="band")
    np.testing.assert_array_equal(data.band_half(wide), np.full(2, 50.0))
    assert data.band_half(TubeChoice("identity", 15.0, 0.12, 0.25, 10.0)) is None


def test_the_ocp_keeps_its_inputs_in_the_band(two_link) -> None:
    robot, _ = two_link
    mpc = RobustNMPC(robot, MPCSettings(tightening="feedback", horizon=6, **BAND))
    gravity = gravity_function(robot.model)
    band = InputBand(gravity, np.array([3.0, 2.0]), np.zeros((7, 2)))
    terminal = BandedTerminal(
        **{k: getattr(mpc.terminal, k) for k in mpc.terminal.__dataclass_fields__}, input_band=band
    )
    plain = transcribe(
        mpc.problem, mpc.settings, mpc.terminal, mpc.state_radii, mpc.input_radii, mpc.u_lower, mpc.u_upper
    )
    tr = transcribe(
        mpc.problem, mpc.settings, terminal, mpc.state_radii, mpc.input_radii, mpc.u_lower, mpc.u_upper
    )
    n, nx, nu = 6, 4, 2
    assert tr.n_g == plain.n_g + n * nu
    rows = slice(n * nx, n * nx + n * nu)
    np.testing.assert_array_equal(tr.bounds["ubg"][rows], np.tile([3.0, 2.0], n))
    np.testing.assert_array_equal(tr.bounds["lbg"][rows], -np.tile([3.0, 2.0], n))
    assert tr.bounds["ubg"][-1] == plain.bounds["ubg"][-1]  # the terminal level stays the last row
    w = np.random.default_rng(1).uniform(-1.0, 1.0, tr.n_w)
    g = np.array(ca.Function("g", [tr.nlp["x"]], [tr.nlp["g"]])(w)).ravel()
    expected = [w[tr.u_index[k]] - np.array(gravity(w[tr.x_index[k]][:2])).ravel() for k in range(n)]
    np.testing.assert_allclose(g[rows], np.ravel(expected), atol=1e-12)
    # The stage linearisation has the same rows and their Jacobian.
    lin = tr.linearisation(w, [])
    np.testing.assert_allclose(np.array(lin[2]).ravel(), g, atol=1e-12)
    jac = np.array(ca.Function("j", [tr.nlp["x"]], [ca.jacobian(tr.nlp["g"], tr.nlp["x"])])(w))
    np.testing.assert_allclose(np.array(lin[3]), jac, atol=1e-9)
    hpipm = dataclasses.replace(mpc.settings, qp_solver="hpipm")
    with pytest.raises(ValueError, match="qrqp"):
        transcribe(mpc.problem, hpipm, terminal, mpc.state_radii, mpc.input_radii, mpc.u_lower, mpc.u_upper)
    with pytest.raises(ValueError, match="tightening exceeds"):
        InputBand(gravity, np.array([3.0, 2.0]), np.full((7, 2), 2.5)).bounds(n)


@pytest.fixture(scope="module")
def band_mpc(two_link):
    robot, _ = two_link
    pinned = design_feedback.tube_pinned

    def with_band(settings):
        return {**pinned(settings), "input_shape": "band"}

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(design_feedback, "tube_pinned", with_band)
        return RobustNMPC(
            robot, MPCSettings(tightening="feedback", horizon=10, **BAND), disturbance_bound=0.005
        )


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4),
    st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
)
def test_the_bands_tightening_covers_the_feedback_and_the_gravity(
    band_mpc, unit: list, net: list, e: list
) -> None:
    # For a plan point in X_R x the band and a deviation in the P-norm ball, the applied input's net torque
    # moves by at most s_i ||e||_P per joint (s: the design's input spread, feedback plus gravity).
    mpc = band_mpc
    anc, h = mpc.ancillary, input_band(mpc.ancillary)
    g = gravity_function(mpc.robot.model)
    z = anc.x_lo + np.array(unit) * (anc.x_hi - anc.x_lo)
    v = np.array(g(z[:2])).ravel() + np.array(net) * h
    d = np.array(e)
    norm = float(np.sqrt(d @ anc.P @ d))
    if norm == 0:
        return
    d = d / norm * 0.5 * anc.radius_limit(0.005)  # inside the tube
    x = np.clip(z + d, anc.x_lo, anc.x_hi)  # the state stays in X_R (the OCP's tightening)
    d = x - z
    K = anc.gains(z[None], v[None])[0]
    before = v - np.array(g(z[:2])).ravel()
    after = v + K @ d - np.array(g(x[:2])).ravel()
    assert np.all(np.abs(after - before) <= anc.input_spread * np.sqrt(d @ anc.P @ d) + 1e-9)


def test_an_nmpc_with_the_band_plans_inside_it(two_link, band_mpc) -> None:
    robot, _ = two_link
    mpc = band_mpc
    h = input_band(mpc.ancillary)
    assert h is not None and isinstance(mpc.terminal, BandedTerminal)
    choice = mpc.ancillary.choice
    np.testing.assert_allclose(
        mpc.ancillary.input_spread, np.add(choice["feedback_spread"], choice["gravity_spread"])
    )
    assert mpc.robust_bound > 0 and mpc.ancillary.rho < 1
    # The box of a band design is U; the band's tightening is the input radii.
    np.testing.assert_array_equal(mpc.ancillary.u_lo, robot.u_min)
    plan = mpc.solve(np.array([0.1, 0.05, 0.0, 0.0]))
    assert plan.success
    g = gravity_function(robot.model)
    net = plan.u - np.array([np.array(g(x[:2])).ravel() for x in plan.x[:-1]])
    assert np.all(np.abs(net) <= h - mpc.input_radii[:-1] + 1e-6)
    band = mpc.terminal.input_band
    assert band.admits(plan.x, plan.u, 1e-6)
    assert not band.admits(plan.x, plan.u + np.r_[0.0, h[1] + 1.0], 1e-6)
