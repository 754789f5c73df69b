"""Third-order Taylor models and the certificate built on them (order 3, batches over processes)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.mpc.certify_cell import CellEnclosure
from etmpc_gym.mpc.certify_rate import cached_certificate, certify_rate
from etmpc_gym.mpc.certify_taylor import TaylorFunction, form_bounds
from etmpc_gym.mpc.certify_taylor3 import TaylorFunction3, form3_bounds
from etmpc_gym.mpc.symbolic import rk4_step
from etmpc_gym.mpc.tube_feedback import design_ancillary
from etmpc_gym.mpc.tube_geometry import sqrtm_pair
from etmpc_gym.mpc.tube_rates import RateModel

DT = 0.05


@pytest.fixture(scope="module")
def pendulum():
    """A damped pendulum's falsified tube design and its order-3 certificate."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], u - 9.81 * ca.sin(x[0]) - 0.05 * x[1] ** 3)])
    F = rk4_step(f, DT)
    anc = design_ancillary(
        F, 1, DT, np.array([-1.5, -4.0]), np.array([1.5, 4.0]), -np.array([10.0]), np.array([10.0]),
        np.array([1]), omega=6.0, zeta=1.0, input_fraction=1.0, tube_radius=None, gamma=0.01, samples=200,
    )  # fmt: skip
    return F, anc, certify_rate(F, anc, order=3, max_seconds=120)


def _expressions() -> ca.Function:
    x = ca.SX.sym("x", 3)
    expr = ca.vertcat(
        ca.sin(x[0]) * x[1] - ca.cos(x[1]) ** 2 + x[2] * x[2],
        x[0] * x[1] / (2 + x[1] ** 2) + ca.sqrt(1 + x[0] ** 2),
        ca.exp(x[1] / 4) * ca.log(3 + x[2]) - 1 / (4 + x[0]),
        ca.fmax(x[0], x[1]) - ca.fmin(x[1], x[2]) + ca.fabs(x[0] - x[2]),
        x[0] * x[1] * x[2] + ca.sin(x[0]) * x[1] ** 2 - 3 * ca.cos(x[0] + x[2]) * x[1],
    )
    return ca.Function("f", [x], [expr])


@settings(max_examples=60, deadline=None)
@given(
    centre=st.lists(st.floats(-2, 2), min_size=3, max_size=3),
    half=st.lists(st.floats(0, 0.8), min_size=3, max_size=3),
    cubic=st.integers(0, 3),
    points=st.lists(st.lists(st.floats(-1, 1), min_size=3, max_size=3), min_size=1, max_size=8),
)
def test_third_order_models_enclose_every_value(centre: list, half: list, cubic: int, points: list) -> None:
    fun = _expressions()
    c, h = np.array([centre]), np.array([half])
    lo, hi = form3_bounds(TaylorFunction3(fun, cubic)([c], [h])[0])
    for p in points:
        value = np.array(fun(c[0] + np.array(p) * h[0])).ravel()
        assert np.all(lo[0] <= value) and np.all(value <= hi[0])


def test_a_cubic_polynomial_has_no_remainder_beyond_rounding() -> None:
    x = ca.SX.sym("x", 2)
    fun = ca.Function("f", [x], [x[0] * x[0] * x[1] - 2 * x[1] ** 3 + 3 * x[0] * x[1] + x[0] - 1])
    centre, half = np.array([[0.3, -0.7]]), np.array([[0.5, 2.0]])
    c, a, Q, C, r = TaylorFunction3(fun)([centre], [half])[0]
    assert r[0, 0] < 1e-9
    # The cubic part in the cell's coordinates: h0^2 h1 eps0^2 eps1 - 2 h1^3 eps1^3.
    sym = C[0, 0]
    assert sym[0, 0, 1] + sym[0, 1, 0] + sym[1, 0, 0] == pytest.approx(0.5**2 * 2.0, rel=1e-12)
    assert sym[1, 1, 1] == pytest.approx(-2 * 2.0**3, rel=1e-12)
    # With no cubic symbols the same polynomial's cubic terms go to the remainder.
    assert TaylorFunction3(fun, 0)([centre], [half])[0][4][0, 0] > 1.0


def test_cubic_terms_make_the_enclosure_tighter_than_second_order() -> None:
    """`(1 + x0 x1 x2)(1 - x0 x1 x2)`: order 2 bounds both cubic factors apart; order 3 cancels them."""
    x = ca.SX.sym("x", 3)
    g = x[0] * x[1] * x[2]
    fun = ca.Function("f", [x], [(1 + g) * (1 - ca.sin(x[0]) * x[1] * x[2])])
    centre, half = np.array([[0.0, 0.0, 0.0]]), np.array([[0.3, 0.3, 0.3]])
    lo2, hi2 = form_bounds(TaylorFunction(fun)([centre], [half])[0])
    lo3, hi3 = form3_bounds(TaylorFunction3(fun)([centre], [half])[0])
    assert lo2[0, 0] <= lo3[0, 0] and hi3[0, 0] <= hi2[0, 0]
    assert hi3[0, 0] - lo3[0, 0] < 0.2 * (hi2[0, 0] - lo2[0, 0])


def test_a_range_through_a_singularity_gives_an_infinite_remainder() -> None:
    x = ca.SX.sym("x", 1)
    fun = ca.Function("f", [x], [1 / x, ca.sqrt(x), ca.log(x)])
    forms = TaylorFunction3(fun)([np.array([[0.1]])], [np.array([[0.5]])])
    assert all(np.isinf(f[4][0, 0]) for f in forms)


def test_bad_functions_and_cubic_counts_are_refused() -> None:
    x = ca.SX.sym("x", 2)
    fun = ca.Function("f", [x], [x[0] * x[1]])
    with pytest.raises(ValueError, match="cubic"):
        TaylorFunction3(fun, 3)
    with pytest.raises(ValueError, match="cubic"):
        TaylorFunction3(fun, True)
    with pytest.raises(ValueError, match="SX function"):
        TaylorFunction3(fun.expand().wrap())
    xm = ca.SX.sym("x", 1)
    with pytest.raises(ValueError, match="no Taylor-model rule"):
        TaylorFunction3(ca.Function("g", [xm], [ca.tan(xm)]))


# ---- the certificate at order 3 ----


def test_pendulum_is_certified_at_order_three_with_fewer_cells(pendulum) -> None:
    F, anc, cert = pendulum
    assert cert.certified and cert.lower_found <= cert.upper <= cert.target == anc.rho
    second = certify_rate(F, anc, order=2, max_seconds=120)
    assert second.certified and cert.cells < second.cells
    # The closed cells tile the unit region: no overlap (volumes add up to 1), all inside it.
    assert np.prod(cert.cell_hi - cert.cell_lo, axis=1).sum() == pytest.approx(1.0, rel=1e-12)
    assert np.all(cert.cell_lo >= 0) and np.all(cert.cell_hi <= 1)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_every_point_lies_in_a_closed_cell_and_respects_the_bound(pendulum, seed: int) -> None:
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


def test_order_three_bounds_hold_on_random_cells(pendulum) -> None:
    """On cells of every size, the order-3 bound is above every value sampled in the cell."""
    F, anc, cert = pendulum
    enclosure = CellEnclosure(F, anc, cert.tube_radius, order=3)
    rng = np.random.default_rng(11)
    size = rng.uniform(0.01, 0.5, size=(32, 3))
    cell_lo = rng.uniform(size=(32, 3)) * (1 - size)
    g_up, s_up, g_mid, _ = enclosure(cell_lo, cell_lo + size)
    assert np.all(g_up >= g_mid)
    lo, width = np.r_[anc.x_lo, anc.u_lo], np.r_[anc.x_hi - anc.x_lo, anc.u_hi - anc.u_lo]
    for k in range(32):
        unit = cell_lo[k] + rng.uniform(size=(16, 3)) * size[k]
        zv = lo + unit * width
        g, spread = RateModel(F).rates(zv[:, :2], zv[:, 2:], np.zeros((16, 2)), anc.P, anc.A_star)
        assert np.all(g <= g_up[k]) and np.all(spread <= s_up[k])


def test_two_processes_give_the_same_certificate(pendulum) -> None:
    F, anc, cert = pendulum
    shared = certify_rate(F, anc, order=3, workers=2, batch=32, max_seconds=120)
    assert shared.certified and shared.cells == cert.cells and shared.evaluated == cert.evaluated
    assert shared.upper == cert.upper
    np.testing.assert_array_equal(shared.spread_upper, cert.spread_upper)


def test_the_cache_does_not_depend_on_the_processes(pendulum, tmp_path, monkeypatch) -> None:
    F, anc, cert = pendulum
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    first = cached_certificate(F, anc, order=3, workers=2)
    assert first.certified and first.cell_lo is not None
    loaded = cached_certificate(F, anc, order=3)
    assert loaded.cell_lo is None and loaded.upper == first.upper  # from the cache
    # A different order is another certificate.
    assert cached_certificate(F, anc, order=2).cell_lo is not None


def test_invalid_order_and_workers_are_named(pendulum) -> None:
    F, anc, _ = pendulum
    with pytest.raises(ValueError, match="order"):
        certify_rate(F, anc, order=4)
    with pytest.raises(ValueError, match="order"):
        CellEnclosure(F, anc, 0.1, order=True)
    with pytest.raises(ValueError, match="workers"):
        certify_rate(F, anc, workers=0)


# ---- a certificate over several runs ----


def test_a_checkpoint_finishes_a_certificate_over_several_calls(pendulum, tmp_path) -> None:
    F, anc, _ = pendulum
    whole = certify_rate(F, anc, order=3, batch=16)
    path = tmp_path / "state.npz"
    first = certify_rate(F, anc, order=3, batch=16, max_cells=40, checkpoint=path)
    assert not first.certified and "budget" in first.reason and path.exists()
    second = certify_rate(F, anc, order=3, batch=16, max_cells=40, checkpoint=path)
    assert not second.certified and second.evaluated > first.evaluated  # the budget is per call
    rest = certify_rate(F, anc, order=3, batch=16, checkpoint=path)
    assert rest.certified and not path.exists()  # removed once closed
    assert rest.upper == whole.upper and rest.cells == whole.cells and rest.evaluated == whole.evaluated
    assert rest.seconds >= first.seconds
    # The cells of the resumed certificate tile the region as the whole run's do.
    assert np.prod(rest.cell_hi - rest.cell_lo, axis=1).sum() == pytest.approx(1.0, rel=1e-12)
    order = np.lexsort(rest.cell_lo.T)
    np.testing.assert_array_equal(rest.cell_lo[order], whole.cell_lo[np.lexsort(whole.cell_lo.T)])


def test_a_checkpoint_of_another_certificate_is_refused(pendulum, tmp_path) -> None:
    F, anc, _ = pendulum
    path = tmp_path / "state.npz"
    certify_rate(F, anc, order=3, max_cells=10, batch=8, checkpoint=path)
    with pytest.raises(ValueError, match="another certificate"):
        certify_rate(F, anc, order=3, target=anc.rho * 1.01, checkpoint=path)
    with pytest.raises(ValueError, match="another certificate"):
        certify_rate(F, anc, order=2, checkpoint=path)
    with pytest.raises(ValueError, match="checkpoint_seconds"):
        certify_rate(F, anc, order=3, checkpoint=path, checkpoint_seconds=0.0)
    # A disproved target removes its own checkpoint.
    other = tmp_path / "disproved.npz"
    result = certify_rate(F, anc, order=3, target=0.5, checkpoint=other)
    assert not result.certified and "exceeds" in result.reason and not other.exists()


def test_split_weights_are_checked_and_used(pendulum) -> None:
    F, anc, cert = pendulum
    fixed = certify_rate(F, anc, order=3, split_weights=np.array([1.0, 1.0, 1.0]))
    assert fixed.certified and fixed.upper <= fixed.target
    with pytest.raises(ValueError, match="split_weights"):
        certify_rate(F, anc, order=3, split_weights=np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="split_weights"):
        certify_rate(F, anc, order=3, split_weights=np.array([1.0, 1.0]))


def test_certified_ancillary_keeps_one_checkpoint_per_target(pendulum, tmp_path) -> None:
    from etmpc_gym.mpc.certify_rate import certified_ancillary

    F, anc, _ = pendulum
    path = tmp_path / "run.npz"
    same, failed = certified_ancillary(
        F, anc, margin_steps=(1.0, 0.95), cache=False, order=3, max_cells=4, batch=2, checkpoint=path
    )
    assert same is anc and not failed.certified
    files = sorted(p.name for p in tmp_path.glob("run-target*.npz"))
    assert len(files) == 2 and not path.exists()
    design, cert = certified_ancillary(F, anc, margin_steps=(1.0,), cache=False, order=3, checkpoint=path)
    assert design.certificate == "certified" and cert.certified
    assert len(list(tmp_path.glob("run-target*.npz"))) == 1  # the closed target's file is gone


def test_the_proven_disturbance_covers_the_gamma_certified(pendulum) -> None:
    import dataclasses

    from etmpc_gym.mpc.certify_rate import certified_ancillary, proven_disturbance

    F, anc, _ = pendulum
    gamma = 0.02
    design, cert = certified_ancillary(F, anc, gamma, margin_steps=(0.5,), cache=False, order=3)
    assert cert.certified
    assert proven_disturbance(design) >= gamma * (1 - 1e-12)
    # Its limit tube lies in the tube the rate was proven on.
    assert design.radius_limit(proven_disturbance(design)) <= cert.tube_radius * (1 + 1e-12)
    with pytest.raises(ValueError, match="contract"):
        proven_disturbance(dataclasses.replace(anc, rho=1.0))


def test_the_benchmarks_cover_estimate_counts_the_cells_of_sub_boxes(pendulum) -> None:
    from benchmarks.tube_certificate import estimate_cover

    F, anc, cert = pendulum
    options = {
        "target": cert.target,
        "spread_target": cert.spread_target,
        "radius": cert.tube_radius,
        "order": 3,
        "max_cells": 10_000,
        "max_seconds": 60.0,
    }
    whole = estimate_cover(F, anc, level=0, samples=1, **options)  # the one sub-box is the region
    assert whole["closed"] == 1 and whole["cells"] == cert.cells
    halves = estimate_cover(F, anc, level=1, samples=4, **options)
    assert halves["closed"] == 4 and 8 <= halves["cells"] < np.inf and halves["evaluated"] >= halves["cells"]
    short = estimate_cover(F, anc, level=0, samples=1, **{**options, "max_cells": 1})
    assert short["closed"] == 0 and short["cells"] == np.inf and short["evaluated"] == np.inf
