"""Tests for the Riccati and Lyapunov solvers (`etmpc_gym.mpc.riccati`)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from two_link_problem import problem

from etmpc_gym.mpc.riccati import (
    care_residual,
    dare_residual,
    lyap_continuous,
    lyap_discrete,
    solve_care,
    solve_dare,
)


def setup():
    return problem()


def linearise(fun, x, u):
    xs, us = ca.SX.sym("x", x.size), ca.SX.sym("u", u.size)
    out = fun(xs, us)
    lin = ca.Function("lin", [xs, us], [ca.jacobian(out, xs), ca.jacobian(out, us)])
    return (np.array(m) for m in lin(x, u))


def test_dare_solution_and_gain():
    _, cost, _, F, _ = setup()
    A, B = linearise(F, cost.x_goal, cost.u_goal)
    P, K = solve_dare(A, B, cost.Q, cost.R)
    assert dare_residual(A, B, cost.Q, cost.R, P) < 1e-9
    assert np.allclose(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0
    assert np.abs(np.linalg.eigvals(A + B @ K)).max() < 1
    assert np.allclose(K, -np.linalg.solve(cost.R + B.T @ P @ B, B.T @ P @ A))


def test_care_solution_and_gain():
    _, cost, f, _, _ = setup()
    A, B = linearise(f, cost.x_goal, cost.u_goal)
    P, K = solve_care(A, B, cost.Q, cost.R)
    assert care_residual(A, B, cost.Q, cost.R, P) < 1e-9
    assert np.linalg.eigvalsh(P).min() > 0
    assert np.linalg.eigvals(A + B @ K).real.max() < 0
    assert np.allclose(K, -np.linalg.solve(cost.R, B.T @ P))


def test_riccati_matches_scipy():
    linalg = pytest.importorskip("scipy.linalg")
    rng = np.random.default_rng(3)
    A = rng.standard_normal((5, 5))
    B = rng.standard_normal((5, 2))
    Q, R = np.eye(5), np.diag([1.0, 2.0])
    Pd, _ = solve_dare(A, B, Q, R)
    Pc, _ = solve_care(A, B, Q, R)
    assert np.allclose(Pd, linalg.solve_discrete_are(A, B, Q, R), rtol=1e-8)
    assert np.allclose(Pc, linalg.solve_continuous_are(A, B, Q, R), rtol=1e-8)


def test_unstabilisable_pair_rejected():
    A = np.diag([1.5, 0.5])  # the unstable first mode is not actuated
    B = np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match="stabilisable"):
        solve_dare(A, B, np.eye(2), np.eye(1))
    with pytest.raises(ValueError, match="stabilisable"):
        solve_care(np.diag([1.0, -1.0]), B, np.eye(2), np.eye(1))


def test_riccati_bad_data_rejected():
    with pytest.raises(ValueError, match="positive definite"):
        solve_dare(np.eye(2), np.eye(2), -np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="B must have shape"):
        solve_care(np.eye(2), np.eye(3), np.eye(2), np.eye(3))


def test_lyapunov_equations():
    rng = np.random.default_rng(1)
    Ac = 0.3 * rng.standard_normal((4, 4))  # Schur stable and Hurwitz after the shift below
    W = np.eye(4) + 0.1 * np.ones((4, 4))
    X = lyap_discrete(Ac, W)
    np.testing.assert_allclose(X, Ac.T @ X @ Ac + W, atol=1e-12)
    Ac = Ac - 2 * np.eye(4)
    X = lyap_continuous(Ac, W)
    np.testing.assert_allclose(Ac.T @ X + X @ Ac + W, 0, atol=1e-12)
    assert np.allclose(X, X.T) and np.linalg.eigvalsh(X).min() > 0
