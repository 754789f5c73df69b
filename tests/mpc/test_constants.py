"""Tests for the constants' formulas and their disk entry (`etmpc_gym.mpc.constants`); the cache itself is
tested in `tests/test_cache.py`."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
from two_link_problem import constants, setup

from etmpc_gym.mpc.constants import Constants, cached_constants, geometric_sum


def simple(**changes) -> Constants:
    base = Constants(
        L_f=2.0,
        L_fd=1.5,
        L_c=3.0,
        L_F=3.0,
        L_V=2.0,
        L_E=1.0,
        alpha_cost=0.1,
        lambda_min_Q=0.1,
        lambda_min_QR=0.01,
        safety_factor=1.1,
        samples=10,
        region="box",
        method="hand-made",
    )
    return replace(base, **changes)


# ---------------------------------------------------------------------------------------------------------
# Formulas
# ---------------------------------------------------------------------------------------------------------


def test_tightening_radii_closed_form():
    k = simple(L_fd=1.5)
    r = k.tightening_radii(0.01, 6)
    assert r.shape == (7,)
    assert r[0] == 0 and r[1] == pytest.approx(0.01)
    assert np.all(np.diff(r) > 0)
    j = np.arange(7)
    assert np.allclose(r, 0.01 * (1.5**j - 1) / 0.5)
    # r_{j+1} = L r_j + gamma_d: one more step of propagated disturbance
    assert np.allclose(r[1:], 1.5 * r[:-1] + 0.01)


def test_tightening_radii_unit_limit_and_contraction():
    assert np.allclose(simple(L_fd=1.0).tightening_radii(0.02, 5), 0.02 * np.arange(6))
    near = simple(L_fd=1 + 1e-12).tightening_radii(0.02, 5)
    assert np.allclose(near, 0.02 * np.arange(6), rtol=1e-9)
    assert np.allclose(simple(L_fd=0.5).tightening_radii(1.0, 3), [0, 1, 1.5, 1.75])
    assert np.all(simple().tightening_radii(0.0, 4) == 0)


def test_overflow_gives_inf():
    k = simple(L_fd=1e10, L_f=1e3)
    assert math.isinf(k.tightening_radii(1.0, 100)[-1])
    assert math.isinf(k.L_Z(0, 100))
    assert k.robust_bound_discrete(setup()[5], 100) == 0.0
    assert math.isinf(k.gamma(10.0, 1.0))
    assert k.robust_bound_continuous(setup()[6], 10.0) == 0.0


def test_L_Z_hand_computed():
    k = simple(L_V=2.0, L_c=3.0, L_fd=1.5)
    # N = 4: m = 3 - j
    assert k.L_Z(0, 4) == pytest.approx(2 * 1.5**3 + 3 * (1 + 1.5 + 2.25))  # 6.75 + 14.25 = 21.0
    assert k.L_Z(0, 4) == pytest.approx(21.0)
    assert k.L_Z(1, 4) == pytest.approx(2 * 2.25 + 3 * 2.5)  # 12.0
    assert k.L_Z(2, 4) == pytest.approx(2 * 1.5 + 3 * 1)  # 6.0
    assert k.L_Z(3, 4) == pytest.approx(2.0)
    assert simple(L_fd=1.0, L_V=2.0, L_c=3.0).L_Z(0, 4) == pytest.approx(2 + 3 * 3)


def test_gamma_mu_hand_computed():
    k = simple(L_f=2.0)
    assert k.gamma(0.0, 0.1) == 0.0
    assert k.gamma(0.5, 0.1) == pytest.approx(0.05 * (math.e - 1))
    assert k.mu(0.5, 0.1) == pytest.approx(0.05 * ((math.e - 1) / 2 - 0.5))
    s = np.array([0.0, 1e-6, 0.1, 1.0])
    assert k.gamma(s, 0.1).shape == (4,)
    assert np.all(k.mu(s, 0.1) >= 0)


def test_no_disturbance_gives_zero_bounds_without_warnings_even_where_exp_overflows():
    k = simple(L_f=1e4)  # exp(L_f s) overflows for s > 0.071
    s = np.array([0.0, 0.05, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no 0 * inf on the way
        assert k.gamma(1.0, 0.0) == 0.0 and k.mu(1.0, 0.0) == 0.0
        np.testing.assert_array_equal(k.gamma(s, 0.0), 0.0)
        np.testing.assert_array_equal(k.mu(s, 0.0), 0.0)
    assert math.isinf(k.gamma(1.0, 0.1)) and math.isinf(k.mu(1.0, 0.1))


@pytest.mark.parametrize("s", [1e-5, 1e-3, 0.2, 1.5])
def test_mu_is_the_integral_of_gamma(s):
    k = simple(L_f=3.0)
    t = np.linspace(0.0, s, 20001)
    values = k.gamma(t, 0.7)
    integral = float(np.sum((values[1:] + values[:-1]) / 2 * np.diff(t)))
    assert k.mu(s, 0.7) == pytest.approx(integral, rel=1e-6)


def test_geometric_sum():
    assert geometric_sum(2.0, 0) == 0.0
    assert geometric_sum(2.0, 5) == pytest.approx(31.0)
    assert geometric_sum(1.0, 7) == 7.0
    with pytest.raises(ValueError, match="L must be > 0"):
        geometric_sum(0.0, 3)


def test_robust_bounds():
    _, _, _, _, _, td, tc = setup()
    k = constants("terminal")
    N, T_p = 20, 1.0
    bd = k.robust_bound_discrete(td, N)
    assert bd == pytest.approx((td.alpha - td.alpha_v) / (td.lipschitz * k.L_fd ** (N - 1)))
    assert bd > 0
    bc = k.robust_bound_continuous(tc, T_p)
    assert bc == pytest.approx((tc.alpha - tc.alpha_v) * k.L_f / (tc.lipschitz * math.expm1(k.L_f * T_p)))
    assert bc > 0
    assert k.robust_bound_discrete(td, 5) > bd
    with pytest.raises(ValueError, match="discrete"):
        k.robust_bound_discrete(tc, N)
    with pytest.raises(ValueError, match="continuous"):
        k.robust_bound_continuous(td, T_p)
    with pytest.raises(ValueError, match="T_p"):
        k.robust_bound_continuous(tc, 0.0)


# ---------------------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"L_f": 0.0}, "L_f"),
        ({"L_fd": math.inf}, "L_fd"),
        ({"L_V": -1.0}, "L_V"),
        ({"L_E": 0.0}, "L_E"),
        ({"safety_factor": 0.9}, "safety_factor"),
        ({"region": "everywhere"}, "region"),
        ({"samples": 0}, "samples"),
        ({"omega": 0.5}, "omega"),
    ],
)
def test_constants_validation(changes, match):
    with pytest.raises(ValueError, match=match):
        simple(**changes)


def test_method_argument_validation():
    k = simple()
    with pytest.raises(ValueError, match="gamma_d"):
        k.tightening_radii(-1.0, 3)
    with pytest.raises(ValueError, match="N must be"):
        k.tightening_radii(0.1, 0)
    with pytest.raises(ValueError, match=r"j must be in \[0, N-1\]"):
        k.L_Z(4, 4)
    with pytest.raises(ValueError, match="s must be"):
        k.gamma(-1.0, 0.1)
    with pytest.raises(ValueError, match="gamma_sup"):
        k.mu(1.0, -0.1)


# ---------------------------------------------------------------------------------------------------------
# Cache
# ---------------------------------------------------------------------------------------------------------


def test_cache_compute_must_return_constants(tmp_path, monkeypatch):
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    with pytest.raises(ValueError, match="compute must return Constants"):
        cached_constants({"a": 1}, lambda: 3.0)
