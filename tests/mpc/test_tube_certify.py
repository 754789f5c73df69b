"""The tube certificate: Taylor-model enclosures and the branch and bound of the rate and input spread."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.mpc.certify_rate import certified_ancillary, certify_rate
from etmpc_gym.mpc.certify_taylor import TaylorFunction, form_bounds
from etmpc_gym.mpc.symbolic import rk4_step
from etmpc_gym.mpc.tube_feedback import design_ancillary
from etmpc_gym.mpc.tube_geometry import sqrtm_pair
from etmpc_gym.mpc.tube_rates import RateModel

DT = 0.05


def _pendulum() -> ca.Function:
    """A damped pendulum's RK4 map (nonlinear in the angle and, cubically, in the speed)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], u - 9.81 * ca.sin(x[0]) - 0.05 * x[1] ** 3)])
    return rk4_step(f, DT)


@pytest.fixture(scope="module")
def pendulum():
    """The pendulum's falsified tube design and its certificate (the design's own rate)."""
    F = _pendulum()
    anc = design_ancillary(
        F, 1, DT, np.array([-1.5, -4.0]), np.array([1.5, 4.0]), -np.array([10.0]), np.array([10.0]),
        np.array([1]), omega=6.0, zeta=1.0, input_fraction=1.0, tube_radius=None, gamma=0.01, samples=200,
    )  # fmt: skip
    return F, anc, certify_rate(F, anc, max_seconds=120)


# ---- Taylor models ----


def _expressions() -> ca.Function:
    x = ca.SX.sym("x", 3)
    expr = ca.vertcat(
        ca.sin(x[0]) * x[1] - ca.cos(x[1]) ** 2 + x[2] * x[2],
        x[0] * x[1] / (2 + x[1] ** 2) + ca.sqrt(1 + x[0] ** 2),
        ca.exp(x[1] / 4) * ca.log(3 + x[2]) - 1 / (4 + x[0]),
        ca.fmax(x[0], x[1]) - ca.fmin(x[1], x[2]) + ca.fabs(x[0] - x[2]),
    )
    return ca.Function("f", [x], [expr])


@settings(max_examples=60, deadline=None)
@given(
    centre=st.lists(st.floats(-2, 2), min_size=3, max_size=3),
    half=st.lists(st.floats(0, 0.8), min_size=3, max_size=3),
    points=st.lists(st.lists(st.floats(-1, 1), min_size=3, max_size=3), min_size=1, max_size=8),
)
def test_taylor_models_enclose_every_value(centre: list, half: list, points: list) -> None:
    fun = _expressions()
    c, h = np.array([centre]), np.array([half])
    lo, hi = form_bounds(TaylorFunction(fun)([c], [h])[0])
    for p in points:
        value = np.array(fun(c[0] + np.array(p) * h[0])).ravel()
        assert np.all(lo[0] <= value) and np.all(value <= hi[0])


def test_a_quadratic_polynomial_has_no_remainder_beyond_rounding() -> None:
    x = ca.SX.sym("x", 2)
    fun = ca.Function("f", [x], [3 * x[0] * x[1] - x[0] ** 2 + 2 * x[1] + 1])
    c, a, Q, r = TaylorFunction(fun)([np.array([[0.3, -0.7]])], [np.array([[0.5, 2.0]])])[0]
    assert r[0, 0] < 1e-9
    # In the cell's coordinates x = c + h eps: the coefficients of eps are exact.
    np.testing.assert_allclose(a[0, 0], [0.5 * (3 * -0.7 - 2 * 0.3), 2.0 * (3 * 0.3 + 2)], rtol=1e-12)
    np.testing.assert_allclose(Q[0, 0] + Q[0, 0].T, [[-0.5, 3.0], [3.0, 0.0]], rtol=1e-12)


def test_a_range_through_a_singularity_gives_an_infinite_remainder() -> None:
    x = ca.SX.sym("x", 1)
    fun = ca.Function("f", [x], [1 / x, ca.sqrt(x)])
    (_, _, _, r_inv), (_, _, _, r_sqrt) = TaylorFunction(fun)([np.array([[0.1]])], [np.array([[0.5]])])
    assert np.isinf(r_inv[0, 0]) and np.isinf(r_sqrt[0, 0])


def test_taylor_function_refuses_what_it_cannot_enclose() -> None:
    x = ca.MX.sym("x", 1)
    with pytest.raises(ValueError, match="SX function"):
        TaylorFunction(ca.Function("f", [x], [x * 2]))
    y = ca.SX.sym("y", 1)
    with pytest.raises(ValueError, match="no Taylor-model rule"):
        TaylorFunction(ca.Function("g", [y], [ca.sign(y)]))


# ---- the certificate ----


def test_pendulum_rate_and_spread_are_certified(pendulum) -> None:
    _, anc, cert = pendulum
    assert cert.certified and cert.reason == ""
    assert cert.cells > 1 and cert.evaluated >= cert.cells
    assert cert.lower_found <= cert.upper <= cert.target == anc.rho
    assert cert.gap == pytest.approx(cert.upper - cert.lower_found)
    assert np.all(cert.spread_upper >= anc.input_spread_sampled)
    assert np.all(cert.spread_upper <= cert.spread_target)
    # The closed cells tile the unit region: no overlap (volumes add up to 1), all inside it.
    volume = np.prod(cert.cell_hi - cert.cell_lo, axis=1).sum()
    assert volume == pytest.approx(1.0, rel=1e-12)
    assert np.all(cert.cell_lo >= 0) and np.all(cert.cell_hi <= 1)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_random_points_lie_in_a_cell_and_respect_the_bound(pendulum, seed: int) -> None:
    F, anc, cert = pendulum
    rng = np.random.default_rng(seed)
    n = 64
    unit = rng.uniform(size=(n, 3))
    unit[: n // 4] = rng.integers(0, 2, size=(n // 4, 3))  # corners too
    inside = np.all((cert.cell_lo[None] <= unit[:, None]) & (unit[:, None] <= cert.cell_hi[None]), axis=2)
    assert np.all(inside.any(axis=1))
    lo, width = np.r_[anc.x_lo, anc.u_lo], np.r_[anc.x_hi - anc.x_lo, anc.u_hi - anc.u_lo]
    zv = lo + unit * width
    direction = rng.standard_normal((n, 2))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    E = cert.tube_radius * rng.uniform(size=(n, 1)) * direction @ sqrtm_pair(anc.P)[1]
    g, spread = RateModel(F).rates(zv[:, :2], zv[:, 2:], E, anc.P, anc.A_star)
    assert np.all(g <= cert.upper)
    assert np.all(spread <= cert.spread_upper)


def test_a_target_below_a_value_is_disproved(pendulum) -> None:
    F, anc, cert = pendulum
    result = certify_rate(F, anc, target=cert.lower_found * 0.99)
    assert not result.certified and "exceeds the target" in result.reason
    assert result.upper == np.inf and result.cell_lo is None


def test_a_budget_too_small_is_reported(pendulum) -> None:
    F, anc, _ = pendulum
    result = certify_rate(F, anc, max_cells=1)
    assert not result.certified and "budget" in result.reason


def test_invalid_arguments_are_named(pendulum) -> None:
    F, anc, _ = pendulum
    with pytest.raises(ValueError, match="target"):
        certify_rate(F, anc, target=float("nan"))
    with pytest.raises(ValueError, match="spread_target"):
        certify_rate(F, anc, spread_target=np.array([-1.0]))
    with pytest.raises(ValueError, match="tube_radius"):
        certify_rate(F, anc, tube_radius=-1.0)
    with pytest.raises(ValueError, match="max_cells"):
        certify_rate(F, anc, max_cells=0)
    with pytest.raises(ValueError, match="margin_steps"):
        certified_ancillary(F, anc, margin_steps=(1.5,), cache=False)
    with pytest.raises(ValueError, match="gamma"):
        certified_ancillary(F, anc, gamma=-1.0, cache=False)


def test_certified_design_uses_the_proven_bounds_and_is_cached(pendulum, tmp_path, monkeypatch) -> None:
    F, anc, _ = pendulum
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    design, cert = certified_ancillary(F, anc)
    assert design.certificate == "certified" and anc.certificate == "falsified"
    assert design.rho == cert.upper <= anc.rho
    assert np.all(design.input_spread >= anc.input_spread)
    # Its tube is the one the rate was proven on (the design's own fixed point).
    assert design.tube_radius == pytest.approx(anc.tube_radius, rel=1e-9)
    assert list((tmp_path / "certificate").glob("*.json"))
    again, loaded = certified_ancillary(F, anc)
    assert loaded.cell_lo is None and loaded.cells == cert.cells  # from the cache: numbers, no cells
    assert again.rho == design.rho and np.array_equal(again.input_spread, design.input_spread)


def test_the_enclosed_closed_loop_is_the_designs(pendulum) -> None:
    """The well-conditioned gain and closed loop equal the design's gain and `RateModel`'s Jacobian."""
    from etmpc_gym.mpc.certify_cell import closed_loop_function

    F, anc, _ = pendulum
    rng = np.random.default_rng(3)
    z = rng.uniform(anc.x_lo, anc.x_hi, size=(5, 2))
    v = rng.uniform(anc.u_lo, anc.u_hi, size=(5, 1))
    e = 0.01 * rng.standard_normal((5, 2))
    fun = closed_loop_function(F, anc.P, anc.A_star, np.array([[7.0]]))  # any scaling: the same values
    P_half, P_inv_half = sqrtm_pair(anc.P)
    J, K = RateModel(F).jacobians(z, v, e, anc.P, anc.A_star)
    for i in range(5):
        G, KP = (np.array(out).ravel() for out in fun(z[i], v[i], e[i]))
        np.testing.assert_allclose(G.reshape(2, 2).T, P_half @ J[i] @ P_inv_half, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(KP, (K[i] @ P_inv_half).ravel(), rtol=1e-9)
        np.testing.assert_allclose(K[i], anc.gains(z[i], v[i])[0], rtol=1e-9)


def test_without_vertices_the_bounds_are_wider_and_still_hold(pendulum, monkeypatch) -> None:
    """Beyond the vertex limit the affine part enters by the triangle inequality: looser, still a bound."""
    import etmpc_gym.mpc.certify_cell as certify

    F, anc, cert = pendulum
    cells = slice(0, 16)
    with_vertices = certify.CellEnclosure(F, anc, anc.tube_radius)(cert.cell_lo[cells], cert.cell_hi[cells])
    monkeypatch.setattr(certify, "_MAX_VERTEX_DIMENSION", 0)
    triangle = certify.CellEnclosure(F, anc, anc.tube_radius)(cert.cell_lo[cells], cert.cell_hi[cells])
    assert np.all(triangle[0] >= with_vertices[0] * (1 - 1e-12))
    assert np.all(triangle[1] >= with_vertices[1] * (1 - 1e-12))
    assert np.all(with_vertices[0] >= with_vertices[2])  # a bound is above the value at the centre


def test_certify_design_returns_the_certified_design_or_the_same_one(pendulum) -> None:
    from etmpc_gym.mpc.tube_certify import certify_design

    F, anc, _ = pendulum
    assert certify_design(F, anc, cache=False).certificate == "certified"
    # A budget that cannot close it leaves the design as it was.
    assert certify_design(F, anc, cache=False, max_cells=1) is anc


def test_the_worst_case_ascent_stays_under_the_certified_bound(pendulum) -> None:
    """The falsifying search (samples, then a many-start ascent) finds nothing above the proven bound."""
    from etmpc_gym.mpc.tube_geometry import Region

    F, anc, cert = pendulum
    region = Region(anc.x_lo, anc.x_hi, anc.u_lo, anc.u_hi, cert.tube_radius)
    found = RateModel(F).estimate(region, anc.P, anc.A_star, samples=1000, seed=5)
    assert found.kind == "falsified"
    assert cert.lower_found <= cert.upper and found.rho <= cert.upper
    assert np.all(found.input_spread <= cert.spread_upper)
