"""Tests for the estimate of the constants from the model (`etmpc_gym.mpc.estimation`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from two_link_problem import constants, setup

from etmpc_gym.mpc.estimation import estimate_constants


@pytest.mark.parametrize("region", ["box", "terminal"])
def test_constants_finite_positive(region):
    k = constants(region)
    _, cost, _, _, _, td, tc = setup()
    for name in ("L_f", "L_fd", "L_c", "L_F", "L_V", "L_E", "alpha_cost", "lambda_min_Q", "lambda_min_QR"):
        value = getattr(k, name)
        assert math.isfinite(value) and value > 0, name
    assert k.L_fd >= 1
    assert pytest.approx(2 * math.sqrt(td.alpha * np.linalg.eigvalsh(td.P).max())) == k.L_V
    assert pytest.approx(2 * math.sqrt(tc.alpha * np.linalg.eigvalsh(tc.P).max())) == k.L_E
    assert k.alpha_cost == pytest.approx(np.linalg.eigvalsh(cost.Q).min())
    assert k.lambda_min_QR <= k.lambda_min_Q
    assert k.L_c == k.L_F
    assert k.omega == 2.0
    assert k.region == region and "Estimates" in k.method


def test_box_is_more_conservative_than_terminal():
    assert constants("box").L_fd > constants("terminal").L_fd
    assert constants("box").L_f > constants("terminal").L_f


def test_box_cost_lipschitz_is_the_vertex_maximum():
    robot, cost, *_ = setup()
    corners = np.array(np.meshgrid(*zip(robot.x_min, robot.x_max, strict=True))).reshape(robot.nx, -1).T
    expected = np.linalg.norm((corners - cost.x_goal) @ (2 * cost.Q).T, axis=1).max()
    assert constants("box").L_c == pytest.approx(expected)


def test_samples_region():
    robot, cost, _, _, ocp, td, _ = setup()
    rng = np.random.default_rng(5)
    states = cost.x_goal + 0.05 * rng.standard_normal((50, robot.nx))
    inputs = cost.u_goal + rng.standard_normal((50, robot.nu))
    k = estimate_constants(ocp, td, region="samples", states=states, inputs=inputs)
    assert k.samples == 50 and math.isnan(k.L_E)
    assert 1 <= k.L_fd < constants("terminal").L_fd * 1.5
    with pytest.raises(ValueError, match="states"):
        estimate_constants(ocp, td, region="samples")
    with pytest.raises(ValueError, match="inputs"):
        estimate_constants(ocp, td, region="samples", states=states, inputs=inputs[:3])


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_L_fd_bounds_difference_quotients_on_the_box(seed):
    robot, _, _, F, *_ = setup()
    k = constants("box")
    rng = np.random.default_rng(seed)
    n = 200
    x1 = rng.uniform(robot.x_min, robot.x_max, (n, robot.nx))
    # pairs at all scales: far apart and close together
    x2 = x1 + rng.standard_normal((n, robot.nx)) * np.logspace(-4, 0, n)[:, None]
    x2 = np.clip(x2, robot.x_min, robot.x_max)
    u = rng.uniform(robot.u_min, robot.u_max, (n, robot.nu))
    Fm = F.map(n)
    diff = np.array(Fm(x1.T, u.T) - Fm(x2.T, u.T)).T
    ratio = np.linalg.norm(diff, axis=1) / np.linalg.norm(x1 - x2, axis=1)
    assert np.all(ratio <= k.L_fd)


def test_L_fd_bounds_difference_quotients_on_phi():
    _, cost, _, F, _, td, _ = setup()
    k = constants("terminal")
    rng = np.random.default_rng(8)
    n = 500
    w, v = np.linalg.eigh(td.P)
    root = (v / np.sqrt(w)) @ v.T * math.sqrt(td.alpha)

    def inside(m):
        g = rng.standard_normal((m, td.nx))
        g *= (rng.uniform(size=m) ** (1 / td.nx) / np.linalg.norm(g, axis=1))[:, None]
        return td.x_goal + g @ root.T

    x1, x2, xu = inside(n), inside(n), inside(n)
    u = td.h(xu)
    Fm = F.map(n)
    diff = np.array(Fm(x1.T, u.T) - Fm(x2.T, u.T)).T
    ratio = np.linalg.norm(diff, axis=1) / np.linalg.norm(x1 - x2, axis=1)
    assert np.all(ratio <= k.L_fd)
    # The pairs lie in Phi about the cost's goal, and the estimate is no vacuous bound: the largest
    # sampled quotient (1.18 here) reaches more than half of it (1.52).
    np.testing.assert_array_equal(td.x_goal, cost.x_goal)
    assert np.all(td.V(x1) <= td.alpha * (1 + 1e-9))
    assert ratio.max() > 0.5 * k.L_fd


def test_estimate_validation():
    _, _, _, _, ocp, td, tc = setup()
    with pytest.raises(ValueError, match="region"):
        estimate_constants(ocp, td, region="bad")
    with pytest.raises(ValueError, match="safety_factor"):
        estimate_constants(ocp, td, safety_factor=0.5)
    with pytest.raises(ValueError, match="terminal_d"):
        estimate_constants(ocp, tc)
    with pytest.raises(ValueError, match="terminal_c"):
        estimate_constants(ocp, td, td)
    with pytest.raises(ValueError, match="samples"):
        estimate_constants(ocp, td, samples=0)
    with pytest.raises(ValueError, match="only used with region='samples'"):
        estimate_constants(ocp, td, states=np.zeros((2, 4)))
