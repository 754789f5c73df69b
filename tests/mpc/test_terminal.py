"""Tests for the terminal ingredients (`etmpc_gym.mpc.terminal`)."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import casadi as ca
import numpy as np
import pytest
from two_link_problem import DT, problem

from etmpc_gym.mpc.riccati import solve_dare
from etmpc_gym.mpc.terminal import TerminalIngredients, continuous_terminal, discrete_terminal


def setup():
    return problem()


@cache
def terminal_d(tightening: float = 0.0) -> TerminalIngredients:
    return discrete_terminal(setup()[4], tightening=tightening)


@cache
def terminal_c() -> TerminalIngredients:
    return continuous_terminal(setup()[4])


def linearise(fun, x, u):
    xs, us = ca.SX.sym("x", x.size), ca.SX.sym("u", u.size)
    out = fun(xs, us)
    lin = ca.Function("lin", [xs, us], [ca.jacobian(out, xs), ca.jacobian(out, us)])
    return (np.array(m) for m in lin(x, u))


def phi_samples(terminal, n, seed, shell_fraction=0.5):
    """Fresh samples of {V <= alpha}: some on the boundary, the rest uniform inside."""
    rng = np.random.default_rng(seed)
    g = rng.standard_normal((n, terminal.nx))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    radii = rng.uniform(size=n) ** (1 / terminal.nx)
    radii[: int(shell_fraction * n)] = 1.0
    w, v = np.linalg.eigh(terminal.P)
    p_inv_sqrt = (v / np.sqrt(w)) @ v.T
    return terminal.x_goal + (g * radii[:, None]) @ p_inv_sqrt.T * math.sqrt(terminal.alpha)


# ---------------------------------------------------------------------------------------------------------
# Level sets
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tightening", [0.0, 3.0])
def test_discrete_terminal_conditions_on_fresh_samples(tightening):
    robot, cost, _, F, _ = setup()
    term = terminal_d(tightening)
    assert term.time_model == "discrete"
    assert 0 < term.alpha_v <= term.alpha
    X = phi_samples(term, 4000, seed=12345)
    assert np.all(term.V(X) <= term.alpha * (1 + 1e-9))
    U = term.h(X)
    assert np.all((robot.u_min <= U) & (robot.u_max >= U))
    assert np.all((robot.x_min + tightening <= X) & (robot.x_max - tightening >= X))
    X_next = np.array(F.map(X.shape[0])(X.T, U.T)).T
    stage = np.einsum("ni,ij,nj->n", X - cost.x_goal, cost.Q, X - cost.x_goal)
    stage += np.einsum("ni,ij,nj->n", U - cost.u_goal, cost.R, U - cost.u_goal)
    assert np.all(term.V(X_next) - term.V(X) <= -stage + 1e-12)
    assert np.all(term.V(X_next) <= term.alpha_v)
    assert np.all(term.contains(X_next))


def test_tightening_shrinks_the_level():
    assert terminal_d(3.0).alpha < terminal_d(0.0).alpha  # velocity box 3.15 -> 0.15: the box binds


def test_continuous_terminal_conditions_on_fresh_samples():
    robot, cost, f, _, _ = setup()
    term = terminal_c()
    assert term.time_model == "continuous"
    assert 0 < term.alpha_v <= term.alpha
    X = phi_samples(term, 4000, seed=999)
    U = term.h(X)
    assert np.all((robot.u_min <= U) & (robot.u_max >= U))
    assert np.all((robot.x_min <= X) & (robot.x_max >= X))
    xdot = np.array(f.map(X.shape[0])(X.T, U.T)).T
    dX, dU = X - cost.x_goal, U - cost.u_goal
    stage = np.einsum("ni,ij,nj->n", dX, cost.Q, dX) + np.einsum("ni,ij,nj->n", dU, cost.R, dU)
    assert np.all(2 * np.einsum("ni,ij,nj->n", dX, term.P, xdot) + stage <= 1e-12)
    # one dt of the closed-loop flow (fine RK4 with h evaluated continuously) lands in E_f
    x = X[:200].copy()
    steps = 400
    for _ in range(steps):

        def rhs(z):
            return np.array(f.map(z.shape[0])(z.T, term.h(z).T)).T

        h = DT / steps
        k1 = rhs(x)
        k2 = rhs(x + h / 2 * k1)
        k3 = rhs(x + h / 2 * k2)
        k4 = rhs(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.all(term.V(x) <= term.alpha_v * (1 + 1e-9))


def test_deterministic_given_seed():
    ocp = setup()[4]
    a = discrete_terminal(ocp, seed=4, samples=500)
    b = discrete_terminal(ocp, seed=4, samples=500)
    assert a.alpha == b.alpha and a.alpha_v == b.alpha_v
    assert np.array_equal(a.P, b.P)


def test_cost_scale_scales_riccati():
    _, cost, _, F, ocp = setup()
    scaled = discrete_terminal(ocp, cost_scale=DT, samples=500)
    A, B = linearise(F, cost.x_goal, cost.u_goal)
    P, _ = solve_dare(A, B, DT * cost.Q, DT * cost.R)
    assert np.allclose(scaled.P, 1.5 * P)


def test_decrease_binding_for_loose_boxes():
    """With loose boxes the nonlinear decrease, not a box, limits alpha, and it still holds on Phi."""
    robot, cost, _, F, ocp = setup()
    x_min, x_max, u_min, u_max = 10 * robot.x_min, 10 * robot.x_max, 100 * robot.u_min, 100 * robot.u_max
    loose = replace(ocp, x_min=x_min, x_max=x_max, u_min=u_min, u_max=u_max)
    term = discrete_terminal(loose, samples=1000)
    # level allowed by the boxes alone (support function of the ellipsoid)
    p_inv = np.linalg.inv(term.P)
    room_x = np.minimum(x_max - cost.x_goal, cost.x_goal - x_min)
    room_u = np.minimum(u_max - cost.u_goal, cost.u_goal - u_min)
    linear = min(
        np.min(room_x**2 / np.diag(p_inv)),
        np.min(room_u**2 / np.einsum("ij,jk,ik->i", term.K, p_inv, term.K)),
    )
    assert term.alpha < 0.5 * linear
    X = phi_samples(term, 4000, seed=77)
    U = term.h(X)
    X_next = np.array(F.map(X.shape[0])(X.T, U.T)).T
    dX, dU = X - cost.x_goal, U - cost.u_goal
    stage = np.einsum("ni,ij,nj->n", dX, cost.Q, dX) + np.einsum("ni,ij,nj->n", dU, cost.R, dU)
    assert np.all(term.V(X_next) - term.V(X) <= -stage + 1e-12)
    assert np.all(term.V(X_next) <= term.alpha_v)
    # a larger inflation leaves more room for the nonlinear remainder: a larger set (in state space)
    wider = discrete_terminal(loose, samples=1000, inflation=3.0)
    assert wider.alpha / 3.0 > term.alpha / 1.5


def test_serialisation_round_trip():
    term = terminal_d()
    back = TerminalIngredients.from_dict(term.to_dict())
    assert np.array_equal(back.P, term.P) and back.alpha == term.alpha and back.time_model == term.time_model


def test_lipschitz_of_v():
    term = terminal_d()
    assert term.lipschitz == pytest.approx(2 * math.sqrt(term.alpha * np.linalg.eigvalsh(term.P).max()))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tightening": -1.0}, "tightening"),
        ({"tightening": 10.0}, "x_goal must lie"),
        ({"samples": 1}, "samples"),
        ({"seed": -1}, "seed"),
        ({"cost_scale": 0.0}, "cost_scale"),
        ({"inflation": 1.0}, "inflation"),
        ({"backoff": 0.0}, "backoff"),
        ({"alpha_v_gap": 1.0}, "alpha_v_gap"),
    ],
)
def test_discrete_terminal_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        discrete_terminal(setup()[4], **kwargs)


def test_ingredients_validation():
    term = terminal_d()
    base = term.to_dict()
    for change, match in [
        ({"alpha_v": 2 * term.alpha}, "alpha_v"),
        ({"alpha": -1.0}, "alpha"),
        ({"time_model": "hybrid"}, "time_model"),
        ({"P": -np.eye(4)}, "P must be positive definite"),
        ({"K": np.zeros((3, 4))}, "K must have shape"),
    ]:
        with pytest.raises(ValueError, match=match):
            TerminalIngredients.from_dict({**base, **change})
