"""Tests for the level-set geometry and search of the terminal design (`etmpc_gym.mpc.levels`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from two_link_problem import problem

from etmpc_gym.mpc.levels import decrease_level, inv_sqrt, linear_level, tightened_boxes, unit_samples


def test_unit_samples_half_on_the_sphere_half_inside() -> None:
    Z = unit_samples(np.random.default_rng(0), 4, 101)
    norms = np.linalg.norm(Z, axis=0)
    assert Z.shape == (4, 101)
    np.testing.assert_allclose(norms[:50], 1.0)
    assert np.all(norms[50:] <= 1.0) and norms[50:].min() < 0.9


def test_inv_sqrt() -> None:
    P = np.array([[4.0, 1.0], [1.0, 3.0]])
    S = inv_sqrt(P)
    np.testing.assert_allclose(S @ P @ S, np.eye(2), atol=1e-14)


def test_linear_level_is_the_support_function() -> None:
    ocp = problem()[4]
    boxes = tightened_boxes(ocp, 0.1)
    P, K = np.diag([1.0, 2.0, 3.0, 4.0]), np.zeros((2, 4))
    level = linear_level(boxes, P, K)
    room = np.minimum(boxes.x_hi - boxes.x_goal, boxes.x_goal - boxes.x_lo)
    assert level == pytest.approx(np.min(room**2 * np.diag(P)))
    np.testing.assert_allclose(boxes.x_lo, ocp.x_min + 0.1)


def test_tightened_boxes_reject_a_goal_outside() -> None:
    ocp = problem()[4]
    with pytest.raises(ValueError, match="x_goal must lie strictly inside"):
        tightened_boxes(ocp, 10.0)
    with pytest.raises(ValueError, match="input_tightening must be finite and >= 0"):
        tightened_boxes(ocp, 0.0, -1.0)


def test_decrease_level_finds_the_largest_passing_level() -> None:
    """A decrease that fails beyond the level 0.25 (radius 0.5 in the unit metric): found to 0.1 %."""

    def decrease(dX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        radius = np.linalg.norm(dX, axis=0)
        return radius - 0.5, np.ones(dX.shape[1])

    rng = np.random.default_rng(1)
    level = decrease_level(decrease, np.eye(3), 10.0, 1.0, unit_samples(rng, 3, 200), rng)
    assert level == pytest.approx(0.25, rel=2e-3) and level <= 0.25
    assert math.isclose(decrease_level(decrease, np.eye(3), 0.1, 0.8, unit_samples(rng, 3, 50), rng), 0.1)
