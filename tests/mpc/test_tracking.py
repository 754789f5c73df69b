"""The terminal ingredients about a moving reference: the time-varying LQR, the moving set and its levels."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.errors import DesignWarning, GuaranteeWarning
from etmpc_gym.mpc import RobustNMPC
from etmpc_gym.mpc.riccati import solve_dare, tv_riccati
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.tracking import TrackingDesign
from etmpc_gym.robots import load_robot
from etmpc_gym.tasks import TaskSampler

HORIZON = 10


@pytest.fixture(scope="module")
def moving():
    """A 2-link arm's tracking task (seed 0) and its moving terminal ingredients (Lipschitz tightening)."""
    robot = load_robot("two_link")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        mpc = RobustNMPC(
            robot,
            MPCSettings(horizon=HORIZON, parametric=True, disturbance_bound=0.01, tightening="lipschitz"),
        )
    task = TaskSampler(robot, "track").sample(np.random.default_rng(0))
    design = TrackingDesign(mpc, samples=256, design_span=120)
    return mpc, robot, task, design.episode(lambda t: task.reference(robot, t))


def test_tv_riccati_is_the_lqr_of_a_time_invariant_system_far_from_its_end() -> None:
    rng = np.random.default_rng(1)
    A, B = np.eye(2) + 0.1 * rng.standard_normal((2, 2)), rng.standard_normal((2, 1))
    Q, R = np.eye(2), np.eye(1)
    P, K = solve_dare(A, B, Q, R)
    S, gains = tv_riccati(np.repeat(A[None], 80, 0), np.repeat(B[None], 80, 0), Q, R, 10 * np.eye(2))
    np.testing.assert_allclose(S[0], P, rtol=1e-8)
    np.testing.assert_allclose(gains[0], K, rtol=1e-8)
    # The one-step identity of the recursion: x'S_l x = x'Qx + u'Ru + x+'S_{l+1} x+ under u = K_l x.
    x = rng.standard_normal(2)
    u = gains[40] @ x
    x_next = A @ x + B @ u
    assert x @ S[40] @ x == pytest.approx(x @ Q @ x + u @ R @ u + x_next @ S[41] @ x_next, rel=1e-10)
    with pytest.raises(ValueError, match="S_end"):
        tv_riccati(A[None], B[None], Q, R, -np.eye(2))
    with pytest.raises(ValueError, match="A must be"):
        tv_riccati(A, B, Q, R, np.eye(2))


def test_the_centres_are_a_trajectory_of_the_model_near_the_reference(moving) -> None:
    mpc, robot, task, mv = moving
    x_ref, u_ref = task.reference(robot, mpc.settings.dt * np.arange(150))
    for s in range(149):
        centre_next = np.asarray(mpc.F(mv.centre(s), mv.control(s, mv.centre(s)))).ravel()
        np.testing.assert_allclose(centre_next, mv.centre(s + 1), atol=1e-12)
    np.testing.assert_array_equal(mv.centre(0), x_ref[0])
    offsets = [np.linalg.norm(mv.centre(s) - x_ref[s]) for s in range(150)]
    assert max(offsets) < 5e-3  # the feed-forward and the LQR keep the model's trajectory on the reference
    # The held inverse dynamics miss the next reference point; the affine LQR's feed-forward much less.
    raw = max(
        np.linalg.norm(np.asarray(mpc.F(x_ref[s], u_ref[s])).ravel() - x_ref[s + 1]) for s in range(149)
    )
    assert max(np.linalg.norm(mv.mismatch(s)) for s in range(149)) < 0.25 * raw


def test_the_levels_are_inside_the_boxes_and_ordered(moving) -> None:
    mpc, _, _, mv = moving
    assert 0 < mv.alpha_v < mv.alpha and mv.certificate == "falsified"
    lower, upper = mpc.state_bounds()
    u_lower, u_upper = mpc.input_bounds()
    for s in range(0, 120, 7):
        assert mv.certified(s)
        P_inv = np.linalg.inv(mv.weight(s))
        spread = np.sqrt(np.diag(P_inv) * mv.alpha)  # the ellipsoid's extent per coordinate (exact)
        assert np.all(mv.centre(s) - spread >= lower[-1] - 1e-12)
        assert np.all(mv.centre(s) + spread <= upper[-1] + 1e-12)
        ingredients = mv.at(s)
        K = ingredients.K
        u_spread = np.sqrt(np.einsum("ij,jk,ik->i", K, P_inv, K) * mv.alpha)
        assert np.all(ingredients.u_goal - u_spread >= u_lower[-1] - 1e-9)
        assert np.all(ingredients.u_goal + u_spread <= u_upper[-1] + 1e-9)


@settings(max_examples=60, deadline=None)
@given(
    index=st.integers(0, 118),
    direction=st.lists(st.floats(-1, 1), min_size=4, max_size=4),
    radius=st.floats(0, 1),
    push=st.lists(st.floats(-1, 1), min_size=2, max_size=2),
    scale=st.floats(0, 1),
)
def test_the_moving_set_is_invariant_under_disturbances_within_its_bound(
    moving, index, direction, radius, push, scale
) -> None:
    mpc, robot, _, mv = moving
    z = np.asarray(direction)
    if np.linalg.norm(z) < 1e-6:
        z = np.ones(4)
    # A state of Phi_s: x = c_s + P_s^-1/2 z sqrt(alpha), ||z|| <= 1.
    w_, v_ = np.linalg.eigh(mv.weight(index))
    x = mv.centre(index) + (v_ / np.sqrt(w_)) @ v_.T @ (z / np.linalg.norm(z) * radius) * math.sqrt(mv.alpha)
    assert mv.V(index, x) <= mv.alpha * (1 + 1e-9)
    bound = mv.invariance_bound(np.arange(robot.nv, robot.nx), span=119)
    assert bound > 0.01  # the disturbance the examples use is covered
    w = np.asarray(push)
    w = w / max(np.linalg.norm(w), 1e-12) * scale * bound  # ||w|| <= the bound, on the velocities
    u = mv.control(index, x)
    x_next = np.asarray(mpc.F(x, u)).ravel() + np.r_[np.zeros(robot.nq), w]
    assert mv.V(index + 1, x_next) <= mv.alpha * (1 + 1e-9)  # still in Phi_{s+1}
    # Nominal: into the terminal set, with the decrease about the centres.
    nominal = np.asarray(mpc.F(x, u)).ravel()
    assert mv.V(index + 1, nominal) <= mv.alpha_v * (1 + 1e-9)
    dx, du = x - mv.centre(index), u - mv.at(index).u_goal
    stage = dx @ mpc.cost.Q @ dx + du @ mpc.cost.R @ du
    assert mv.V(index + 1, nominal) - mv.V(index, x) <= -stage + 1e-12


def test_the_cost_offset_is_the_largest_difference_of_the_stage_costs(moving) -> None:
    mpc, robot, task, mv = moving
    rng = np.random.default_rng(3)
    s = 37
    x_r, u_r = task.reference(robot, s * mpc.settings.dt)
    Q, R = mpc.cost.Q, mpc.cost.R
    ingredients = mv.at(s)
    w_, v_ = np.linalg.eigh(ingredients.P)
    P_is = (v_ / np.sqrt(w_)) @ v_.T
    worst = -np.inf
    for _ in range(2000):
        z = rng.standard_normal(4)
        x = ingredients.x_goal + P_is @ (z / np.linalg.norm(z)) * math.sqrt(mv.alpha_v)
        u = ingredients.h(x)
        task_cost = (x - x_r) @ Q @ (x - x_r) + (u - u_r) @ R @ (u - u_r)
        dx, du = x - ingredients.x_goal, u - ingredients.u_goal
        worst = max(worst, task_cost - (dx @ Q @ dx + du @ R @ du))
    assert worst <= mv.cost_offset(s) * (1 + 1e-9)
    assert worst >= 0.95 * mv.cost_offset(s)  # the bound is attained (on the boundary of X_f)


def test_indices_beyond_the_design_span_are_checked_and_deterministic(moving) -> None:
    mpc, robot, task, mv = moving
    far = 260
    assert mv.certified(far) in (True, False)
    again = TrackingDesign(mpc, samples=256, design_span=120).episode(lambda t: task.reference(robot, t))
    assert (again.alpha, again.alpha_v) == (mv.alpha, mv.alpha_v)
    np.testing.assert_array_equal(again.weight(far), mv.weight(far))
    np.testing.assert_array_equal(again.centre(far), mv.centre(far))


def test_a_reference_outside_the_boxes_has_no_terminal_set(moving) -> None:
    mpc, robot, task, _ = moving
    outside = lambda t: (  # noqa: E731
        np.tile(np.r_[10.0, 0.0, 0.0, 0.0], (np.size(t), 1)),
        np.zeros((np.size(t), robot.nu)),
    )
    with pytest.warns(DesignWarning, match="no index"):
        empty = TrackingDesign(mpc, samples=64, design_span=20).episode(outside)
    assert not any(empty.certified(s) for s in range(40))
    assert empty.invariance_bound(np.arange(2, 4)) == 0.0
    with pytest.raises(ValueError, match="block"):
        TrackingDesign(mpc, block=0)
