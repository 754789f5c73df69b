"""The plan bookkeeping of the trigger environments (`etmpc_gym.trigger.following`)."""

from __future__ import annotations

import math
import types

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.trigger.following import PlanFollowing, phi_screen


def _terminal(rng: np.random.Generator, nx: int, alpha: float) -> types.SimpleNamespace:
    A = rng.normal(size=(nx, nx))
    P = A @ A.T + 0.05 * np.eye(nx)  # symmetric positive definite, condition numbers up to ~1e3
    return types.SimpleNamespace(P=P, alpha=alpha, x_goal=rng.normal(size=nx))


class _Follower(PlanFollowing):
    def __init__(self, terminal: types.SimpleNamespace) -> None:
        self.mpc = types.SimpleNamespace(terminal=terminal)


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    nx=st.sampled_from([2, 4, 12, 14]),
    alpha=st.floats(1e-3, 1e3),
    scale=st.floats(1e-3, 1e2),
)
def test_the_distance_screen_keeps_the_decision(seed: int, nx: int, alpha: float, scale: float) -> None:
    """Screened or not, `in_terminal_set` is `V(x) <= alpha` wherever round-off cannot decide it."""
    rng = np.random.default_rng(seed)
    terminal = _terminal(rng, nx, alpha)
    follower = _Follower(terminal)
    for _ in range(20):
        x = terminal.x_goal + scale * rng.normal(size=nx) / math.sqrt(nx)
        dx = x - terminal.x_goal
        value = float(dx @ terminal.P @ dx)
        if abs(value - alpha) <= 1e-9 * alpha:
            continue
        assert follower.in_terminal_set(x) == (value <= alpha)
        assert follower.in_terminal_set(x, x.tolist()) == (value <= alpha)


def test_the_screen_radii_bracket_the_ellipsoid_and_follow_a_new_goal() -> None:
    rng = np.random.default_rng(0)
    terminal = _terminal(rng, 4, 2.0)
    goal, outside, inside = phi_screen(terminal)
    eigenvalues = np.linalg.eigvalsh(terminal.P)
    assert goal == terminal.x_goal.tolist()
    assert inside < math.sqrt(2.0 / eigenvalues[-1]) < math.sqrt(2.0 / eigenvalues[0]) < outside
    follower = _Follower(terminal)
    assert follower.in_terminal_set(terminal.x_goal)
    moved = types.SimpleNamespace(P=terminal.P, alpha=2.0, x_goal=terminal.x_goal + 10.0)
    follower.mpc.terminal = moved  # a parametric NMPC replaces its terminal ingredients on a new goal
    assert not follower.in_terminal_set(terminal.x_goal)
    assert follower.in_terminal_set(moved.x_goal)


def test_non_finite_states_are_never_inside() -> None:
    follower = _Follower(_terminal(np.random.default_rng(1), 4, 1.0))
    for bad in (math.nan, math.inf, -math.inf):
        x = follower.mpc.terminal.x_goal.copy()
        x[2] = bad
        assert not follower.in_terminal_set(x)
