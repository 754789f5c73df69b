"""Tests for the robust design (`etmpc_gym.mpc.design`): terminal set, constants, tightening, bound."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from two_link_problem import N_TEST

from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.nmpc import RobustNMPC


def test_constants_are_finite_and_positive(mpc) -> None:
    c = mpc.constants
    for name in ("L_f", "L_fd", "L_c", "L_V", "alpha_cost", "lambda_min_Q"):
        value = getattr(c, name)
        assert math.isfinite(value) and value > 0, name
    assert c.L_fd >= 1
    assert 0 < mpc.terminal.alpha_v <= mpc.terminal.alpha
    assert mpc.robust_bound >= 0
    assert mpc.radii[0] == 0 and np.all(np.diff(mpc.radii) >= 0)


def test_tightening_shrinks_the_state_bounds(two_link) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        tight = RobustNMPC(two_link, horizon=5, disturbance_bound=1e-3)
    assert tight.radii[1] == pytest.approx(1e-3)
    lbx = tight._bounds["lbx"]
    np.testing.assert_allclose(lbx[tight._x_index[1]], two_link.x_min + 1e-3)


def test_excessive_bound_warns_and_caps(two_link) -> None:
    with pytest.warns(GuaranteeWarning, match="robust-feasibility bound|tightening radius"):
        capped = RobustNMPC(two_link, horizon=N_TEST, disturbance_bound=0.5)
    half = float(np.min(two_link.x_max - two_link.x_min) / 2)
    assert capped.radii.max() <= 0.5 * half + 1e-12


def test_the_facade_carries_the_design(mpc) -> None:
    from etmpc_gym.mpc.design import RobustDesign

    design = mpc._design
    assert isinstance(design, RobustDesign)
    assert mpc.terminal is design.terminal and mpc.constants is design.constants
    assert design.terminal_continuous is None and design.ancillary is None  # discrete, Lipschitz radii
    assert design.robust_bound_terminal is None and design.robust_bound_fit is None
    np.testing.assert_array_equal(design.state_radii, np.outer(design.radii, np.ones(4)))
    np.testing.assert_array_equal(design.u_lower, mpc.robot.u_min)
    assert mpc.constants_for("box") is mpc.constants
    terminal = mpc.constants_for("terminal")
    assert terminal.region == "terminal" and terminal.L_fd < mpc.constants.L_fd
