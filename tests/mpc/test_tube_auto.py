"""`tightening="auto"`, the analytical Jacobians of the rate model, and the remembered failed search."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.mpc.tube_geometry import Region
from etmpc_gym.mpc.tube_jacobian import RK4Jacobians, analytic_jacobians
from etmpc_gym.mpc.tube_rates import RateModel
from etmpc_gym.mpc.tube_region import metric_matrix
from etmpc_gym.robots import load_robot

#: A pinned region and gain on which the 2-link arm's tube designs in a fraction of a second.
SMALL = {
    "feedback_omega": 15.0,
    "feedback_metric": "identity",
    "feedback_position_margin": 0.12,
    "feedback_velocity_fraction": 0.25,
    "feedback_acceleration": 20.0,
    "constants_samples": 300,
}
#: Pinned knobs no feedback contracts on (the whole of X and U, slow gains).
HOPELESS = {
    "feedback_omega": 3.0,
    "feedback_metric": "identity",
    "feedback_position_margin": math.inf,
    "feedback_velocity_fraction": 1.0,
    "feedback_acceleration": math.inf,
    "constants_samples": 200,
}


@pytest.fixture(scope="module")
def two_link_maps():
    robot = load_robot("two_link")
    F = rk4_step(continuous_dynamics(robot.model), 0.05)
    return robot, F


@settings(max_examples=20, deadline=None)
@given(
    st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4),
    st.lists(st.floats(-30.0, 30.0), min_size=2, max_size=2),
)
def test_analytical_jacobians_equal_casadis(two_link_maps, x: list, u: list) -> None:
    import casadi as ca

    robot, F = two_link_maps
    jac = RK4Jacobians(robot.model, 0.05)
    A, B = jac(np.array([x]), np.array([u]))
    z, v = ca.SX.sym("z", 4), ca.SX.sym("v", 2)
    ref = ca.Function("ab", [z, v], [ca.jacobian(F(z, v), z), ca.jacobian(F(z, v), v)])
    A_ref, B_ref = (np.array(m) for m in ref(x, u))
    np.testing.assert_allclose(A[0], A_ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(A_ref).max()))
    np.testing.assert_allclose(B[0], B_ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(B_ref).max()))


def test_analytical_jacobians_are_refused_for_another_map(two_link_maps) -> None:
    robot, F = two_link_maps
    assert analytic_jacobians(F, robot.model, 0.05) is not None
    assert analytic_jacobians(F, robot.model, 0.04) is None  # another step than the map's
    two_substeps = rk4_step(continuous_dynamics(robot.model), 0.05, substeps=2)
    assert analytic_jacobians(two_substeps, robot.model, 0.05) is None
    assert analytic_jacobians(F, load_robot("ur5").model, 0.05) is None  # other dimensions
    assert analytic_jacobians(F, None, 0.05) is None


def test_the_rates_with_analytical_jacobians_are_casadis(two_link_maps) -> None:
    """Values, ascent and input spread agree with the CasADi path (gradients by forward differences)."""
    robot, F = two_link_maps
    P, A_star = metric_matrix(2, 0.05, 15.0, 1.0, np.eye(2))
    x_lo, x_hi = robot.x_min.copy(), robot.x_max.copy()
    x_lo[2:], x_hi[2:] = x_lo[2:] / 4, x_hi[2:] / 4
    region = Region(x_lo, x_hi, robot.u_min / 3, robot.u_max / 3, 0.05)
    plain = RateModel(F).estimate(region, P, A_star, samples=120, seed=4)
    fast = RateModel(F, jacobians=analytic_jacobians(F, robot.model, 0.05)).estimate(
        region, P, A_star, samples=120, seed=4
    )
    assert fast.rho_sampled == pytest.approx(plain.rho_sampled, rel=1e-9)
    assert fast.rho == pytest.approx(plain.rho, rel=1e-6)
    np.testing.assert_allclose(fast.input_spread, plain.input_spread, rtol=1e-6)
    assert fast.rho > fast.rho_sampled  # the ascent still climbs


def test_auto_uses_the_tube_where_it_designs() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        mpc = RobustNMPC(
            load_robot("two_link"), MPCSettings(tightening="auto", horizon=6, **SMALL), disturbance_bound=0.01
        )
    assert mpc.tightening_used == "feedback" and mpc.ancillary is not None
    assert mpc.certificate == mpc.ancillary.certificate == "falsified"
    assert mpc.robust_bound >= 0.01 and mpc._design.fallback is None


def test_auto_falls_back_to_lipschitz_and_says_why() -> None:
    robot = load_robot("two_link")
    with pytest.warns(GuaranteeWarning, match="falls back to the Lipschitz tightening: no feedback tube"):
        mpc = RobustNMPC(robot, MPCSettings(tightening="auto", horizon=4, **HOPELESS), disturbance_bound=0.01)
    assert mpc.tightening_used == "lipschitz" and mpc.certificate == "estimate" and mpc.ancillary is None
    assert "no ancillary feedback contracts" in mpc._design.fallback
    # Above the tube's own bound: the tube exists but does not cover the bound.
    with pytest.warns(GuaranteeWarning, match="falls back.*feedback tube"):
        far = RobustNMPC(robot, MPCSettings(tightening="auto", horizon=6, **SMALL), disturbance_bound=0.5)
    assert far.tightening_used == "lipschitz"
    # Continuous time has no tube.
    with pytest.warns(GuaranteeWarning, match="needs time_model='discrete'"):
        cont = RobustNMPC(
            robot, MPCSettings(tightening="auto", time_model="continuous", horizon=4), disturbance_bound=0.01
        )
    assert cont.tightening_used == "lipschitz"
    # Without a disturbance there is nothing to cover: no tube is designed, and nothing warns.
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        nominal = RobustNMPC(robot, MPCSettings(tightening="auto", horizon=4), disturbance_bound=0.0)
    assert nominal.tightening_used == "lipschitz" and "no disturbance" in nominal._design.fallback


def test_lipschitz_designs_report_their_kind(mpc) -> None:
    assert mpc.tightening_used == "lipschitz" and mpc.certificate == "estimate"
    assert mpc._design.fallback is None
    with pytest.raises(ValueError, match="time_model='discrete'"):
        MPCSettings(tightening="feedback", time_model="continuous")


def test_a_failed_search_is_remembered(tmp_path, monkeypatch) -> None:
    import etmpc_gym.mpc.tube as tube

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    s = MPCSettings(tightening="feedback", horizon=4, disturbance_bound=0.01, **HOPELESS)
    with pytest.raises(ValueError, match="no ancillary feedback contracts") as first:
        RobustNMPC(load_robot("two_link"), s)
    # One entry per search stage: the first search, then the extended one it escalated to.
    assert len(list((tmp_path / "ancillary").glob("*.json"))) == 2
    assert "the extended search" in str(first.value)

    def no_search(*args, **kwargs):
        raise AssertionError("searched again")

    monkeypatch.setattr(tube, "search_stage", no_search)
    with pytest.raises(ValueError) as again:
        RobustNMPC(load_robot("two_link"), s)
    assert str(again.value) == str(first.value)


def test_the_gains_from_analytical_jacobians_are_casadis() -> None:
    # The NMPC uses them on large maps (a 6-DoF arm); on the 2-link arm they are checked against the same
    # CasADi gain function, along a real plan.
    mpc = RobustNMPC(
        load_robot("two_link"), MPCSettings(tightening="feedback", horizon=6, **SMALL), disturbance_bound=0.01
    )
    jacobians = analytic_jacobians(mpc.F, mpc.robot.model, mpc.settings.dt)
    assert jacobians is not None
    plan = mpc.solve(mpc.robot.x_start)
    reference = mpc.ancillary.gains(plan.x, plan.u)
    fast = mpc.ancillary.gains(plan.x, plan.u, jacobians)
    assert fast.shape == reference.shape == (6, 2, 4)
    np.testing.assert_allclose(fast, reference, rtol=1e-9, atol=1e-9 * np.abs(reference).max())
    assert mpc.ancillary.gain_instructions < 50_000  # so the 2-link NMPC keeps CasADi's (bitwise as before)
    np.testing.assert_array_equal(mpc.ancillary_gains(plan.x, plan.u), reference)
