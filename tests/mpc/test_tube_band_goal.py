"""The input band's terminal check: its bound on the terminal controller, and `set_goal` redoing it."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import etmpc_gym.mpc.design_feedback as design_feedback
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.terminal import TerminalIngredients
from etmpc_gym.mpc.tube_band import BandedTerminal, InputBand, band_terminal_excess, gravity_function
from etmpc_gym.robots import load_robot
from tests.mpc.test_tube_band import BAND  # the 2-link arm's tube pinned but for the band


@pytest.fixture(scope="module")
def robot():
    return load_robot("two_link")


@settings(max_examples=40, deadline=None)
@given(
    st.floats(0.05, 2.0),
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(0.0, 0.5),
    st.integers(0, 2**31 - 1),
)
def test_the_excess_bounds_the_terminal_controllers_net_torque(
    robot, level: float, q0: float, q1: float, offset: float, seed: int
) -> None:
    # For every state of Phi (positions inside the box the spread is taken over), the terminal controller's
    # net torque |u_g + K e - g(q)| is at most the band's room plus the excess, per joint.
    rng = np.random.default_rng(seed)
    gravity = gravity_function(robot.model)
    half = np.array([6.0, 3.0])
    band = InputBand(gravity, half, np.tile([0.5, 0.2], (4, 1)))
    A = rng.normal(size=(4, 4))
    P = A @ A.T + 4.0 * np.eye(4)
    K = rng.normal(0.0, 3.0, (2, 4))
    x_goal = np.array([q0, q1, 0.0, 0.0])
    u_goal = np.array(gravity(x_goal[:2])).ravel() + np.array([offset, -offset])
    terminal = TerminalIngredients(P, K, x_goal, u_goal, level, level / 2, "discrete")
    reach = np.sqrt(level / np.linalg.eigvalsh(P).min())  # Phi's positions lie within this of the goal
    low, high = x_goal[:2] - reach, x_goal[:2] + reach
    excess = band_terminal_excess(band, robot.model, terminal, low, high, seed=seed % 1000)
    room = half - band.radii[-1]
    data = robot.model.createData()
    L = np.linalg.cholesky(np.linalg.inv(P))
    for z in rng.normal(size=(50, 4)):
        e = L @ (z / np.linalg.norm(z)) * np.sqrt(level) * rng.uniform(0.0, 1.0) ** 0.25
        x = x_goal + e
        net = u_goal + K @ e - pin.computeGeneralizedGravity(robot.model, data, x[:2])
        assert np.all(np.abs(net) <= room + excess + 1e-6 * (1 + np.abs(room + excess)))


def test_an_offset_goal_input_is_counted_at_full() -> None:
    # With the controller's and the gravity's terms about zero (a tiny terminal set), the excess is the
    # goal input's offset from the gravity torque less the room.
    robot = load_robot("two_link")
    gravity = gravity_function(robot.model)
    band = InputBand(gravity, np.array([2.0, 1.0]), np.tile([0.25, 0.25], (3, 1)))
    x_goal = np.array([0.3, -0.2, 0.0, 0.0])
    g = np.array(gravity(x_goal[:2])).ravel()
    terminal = TerminalIngredients(
        np.eye(4), np.zeros((2, 4)), x_goal, g + np.array([1.0, -2.0]), 1e-12, 1e-12, "discrete"
    )
    excess = band_terminal_excess(band, robot.model, terminal, x_goal[:2] - 0.1, x_goal[:2] + 0.1)
    np.testing.assert_allclose(excess, [1.0 - 1.75, 2.0 - 0.75], atol=1e-4)


@pytest.fixture(scope="module")
def parametric_band_mpc(robot):
    pinned = design_feedback.tube_pinned

    def with_band(settings):
        return {**pinned(settings), "input_shape": "band"}

    with pytest.MonkeyPatch.context() as patch, warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        patch.setattr(design_feedback, "tube_pinned", with_band)
        settings_ = MPCSettings(tightening="feedback", horizon=8, parametric=True, **BAND)
        return RobustNMPC(robot, settings_, disturbance_bound=0.005)


def test_set_goal_keeps_the_band_and_rechecks_it(robot, parametric_band_mpc) -> None:
    mpc = parametric_band_mpc
    band = mpc.terminal.input_band
    assert isinstance(mpc.terminal, BandedTerminal) and band is not None
    nq, anc = robot.nq, mpc.ancillary
    # At the design's own goal the check passes (the design checked a stricter split of the same room).
    nominal = band_terminal_excess(band, robot.model, mpc.terminal, anc.x_lo[:nq], anc.x_hi[:nq])
    assert np.all(nominal <= 0)
    goal = mpc.problem.x_goal.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        terminal = mpc.set_goal(goal)
    assert isinstance(terminal, BandedTerminal) and terminal.input_band is band and mpc.terminal is terminal
    assert mpc.solve(goal + np.array([0.02, -0.02, 0.0, 0.0])).success
    assert np.all(band_terminal_excess(band, robot.model, terminal, anc.x_lo[:nq], anc.x_hi[:nq]) <= 0)


def test_set_goal_warns_where_the_terminal_controller_may_leave_the_band(
    robot, parametric_band_mpc, monkeypatch
) -> None:
    # The terminal set grows towards the raised arm (a larger alpha there): a band whose room is 5 N m
    # more than the design's goal needs passes there and fails at a goal near the top of X_R.
    mpc = parametric_band_mpc
    nq, anc, nominal = robot.nq, mpc.ancillary, mpc.terminal
    band = nominal.input_band
    need = band_terminal_excess(band, robot.model, nominal, anc.x_lo[:nq], anc.x_hi[:nq]) + (
        band.half_width - band.radii[-1]
    )
    narrow = InputBand(band.gravity, need + 5.0 + band.radii[-1], band.radii)
    monkeypatch.setattr(mpc, "_nominal_terminal", dataclasses.replace(nominal, input_band=narrow))
    goal = mpc.problem.x_goal.copy()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", GuaranteeWarning)
            assert mpc.set_goal(goal).input_band is narrow
        high = np.array([anc.x_hi[0] - 0.05, 0.0, 0.0, 0.0])
        with warnings.catch_warnings():  # the shrink into the tube's region keeps the band there too
            warnings.simplefilter("error", GuaranteeWarning)
            shrunk = mpc.set_goal(high)
        assert mpc.goal_covered and shrunk.alpha < mpc.goal_design(high, mpc.gravity(high[:nq])).alpha
        # the band's own check, without the shrink: the terminal set of the goal design alone
        monkeypatch.setattr(mpc, "_tube_goal_terminal", lambda terminal: terminal)
        with pytest.warns(
            GuaranteeWarning, match=r"set_goal\(\[1\.64\d*, 0, 0, 0\]\): the terminal controller"
        ):
            terminal = mpc.set_goal(high)
        assert terminal.input_band is narrow and mpc.terminal is terminal  # the goal is still set
        excess = band_terminal_excess(narrow, robot.model, terminal, anc.x_lo[:nq], anc.x_hi[:nq])
        assert np.any(excess > 0)
    finally:
        mpc.set_goal(goal)


def test_set_goal_without_a_band_is_unchanged(robot) -> None:
    mpc = RobustNMPC(robot, MPCSettings(horizon=6, parametric=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        terminal = mpc.set_goal(np.array([1.2, 0.1, 0.0, 0.0]))
    assert type(terminal) is TerminalIngredients
