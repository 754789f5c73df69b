"""The feedback tube (`MPCSettings(tightening="feedback")`): sets, radii, feedback, Monte Carlo."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.tube_feedback import design_ancillary
from etmpc_gym.mpc.tube_region import input_region, pd_error_dynamics
from etmpc_gym.robots import load_robot
from etmpc_gym.trigger.env import TriggerEnv

# A given input region (U_R about the goal's gravity torque; the other knobs searched), at its disturbance.
GAMMA = 0.03
FEEDBACK = MPCSettings(tightening="feedback", feedback_input_fraction=(1.0, 0.3), horizon=20)


@pytest.fixture(scope="module")
def mpc() -> RobustNMPC:
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)  # no 'guarantee void' warning at this bound
        return RobustNMPC(load_robot("two_link"), FEEDBACK, disturbance_bound=GAMMA)


def test_bound_covers_the_design_disturbance(mpc: RobustNMPC) -> None:
    assert mpc.ancillary.rho < 1
    assert mpc.robust_bound >= GAMMA
    assert mpc.robust_bound == min(mpc.robust_bound_terminal, mpc.robust_bound_fit)


def test_the_rate_backs_the_bound_up_to_the_tube_it_was_searched_on(mpc: RobustNMPC) -> None:
    from etmpc_gym.mpc.certify_rate import proven_disturbance

    anc, design = mpc.ancillary, mpc._design
    # the rate's tube is the limit tube of the design's own disturbance: the rate backs that, no more
    assert mpc.robust_bound_rate == pytest.approx(GAMMA, rel=1e-12)
    assert mpc.robust_bound_rate >= GAMMA and mpc.robust_bound_rate >= proven_disturbance(anc)
    assert design.backed_bound == min(mpc.robust_bound, mpc.robust_bound_rate) <= mpc.robust_bound
    assert design.backed_bound >= GAMMA  # the design's own bound stays covered
    assert mpc.max_hold(GAMMA) >= 1


def test_tightened_sets_are_nonempty_and_nested(mpc: RobustNMPC) -> None:
    lower, upper = mpc.state_bounds()
    assert np.all(lower < mpc.cost.x_goal) and np.all(mpc.cost.x_goal < upper)
    assert np.all(np.diff(lower, axis=0) >= 0) and np.all(np.diff(upper, axis=0) <= 0)
    u_lo = mpc.u_lower + mpc.input_radii
    u_hi = mpc.u_upper - mpc.input_radii
    assert np.all(u_lo < mpc.cost.u_goal) and np.all(mpc.cost.u_goal < u_hi)
    assert np.all(np.diff(u_lo, axis=0) >= 0) and np.all(np.diff(u_hi, axis=0) <= 0)
    robot = mpc.robot
    assert np.all(mpc.u_lower >= robot.u_min) and np.all(mpc.u_upper <= robot.u_max)
    # The terminal region lies in the last tightened box (support function of the ellipsoid).
    spread = np.sqrt(mpc.terminal.alpha * np.diag(np.linalg.inv(mpc.terminal.P)))
    assert np.all(mpc.cost.x_goal - spread >= lower[-1] - 1e-12)
    assert np.all(mpc.cost.x_goal + spread <= upper[-1] + 1e-12)


@settings(max_examples=50, deadline=None)
@given(N=st.integers(1, 10_000), gamma=st.floats(0, 1))
def test_radii_are_bounded_for_every_horizon(mpc: RobustNMPC, N: int, gamma: float) -> None:
    anc = mpc.ancillary
    radii = anc.radii(gamma, N)
    assert radii[0] == 0
    assert np.all(np.diff(radii) >= -1e-15)
    assert radii[-1] <= anc.radius_limit(gamma) * (1 + 1e-12)
    # r_{j+1} = r_j + rho^j c_w: the recursion behind recursive feasibility.
    j = np.arange(N)
    np.testing.assert_allclose(radii[1:] - radii[:-1], anc.rho**j * anc.disturbance_gain * gamma, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(N=st.integers(1, 5_000), share=st.floats(0, 1))
def test_tightened_state_and_input_sets_are_nonempty_nested_and_bounded(
    mpc: RobustNMPC, N: int, share: float
) -> None:
    """For every horizon and every disturbance up to the tube fit: `X_j` and `U_R,j` hold the goal."""
    anc, robot, goal, u_goal = mpc.ancillary, mpc.robot, mpc.cost.x_goal, mpc.cost.u_goal
    gamma = share * mpc.robust_bound_fit
    x_shrink, u_shrink = anc.state_tightening(gamma, N), anc.input_tightening(gamma, N)
    assert x_shrink.shape == (N + 1, robot.nx) and u_shrink.shape == (N + 1, robot.nu)
    for shrink, limit_spread in ((x_shrink, anc.state_spread), (u_shrink, anc.input_spread)):
        assert np.all(shrink[0] == 0) and np.all(np.diff(shrink, axis=0) >= -1e-15)  # nested
        assert np.all(shrink <= anc.radius_limit(gamma) * limit_spread * (1 + 1e-12))  # bounded in N
    x_lo, x_hi = anc.x_lo + x_shrink, anc.x_hi - x_shrink
    u_lo, u_hi = anc.u_lo + u_shrink, anc.u_hi - u_shrink
    cap = mpc.settings.max_tightening
    # Within the fit, the goal keeps at least (1 - cap) of its margins to X_R in every tightened set.
    assert np.all(goal - x_lo >= (1 - cap) * (goal - anc.x_lo) * (1 - 1e-9))
    assert np.all(x_hi - goal >= (1 - cap) * (anc.x_hi - goal) * (1 - 1e-9))
    assert np.all(u_goal - u_lo >= (1 - cap) * (u_goal - anc.u_lo) * (1 - 1e-9))
    assert np.all(u_hi - u_goal >= (1 - cap) * (anc.u_hi - u_goal) * (1 - 1e-9))
    assert np.all(robot.u_min <= anc.u_lo) and np.all(anc.u_hi <= robot.u_max)


@settings(max_examples=100, deadline=None)
@given(
    fraction=st.lists(st.floats(0.01, 1), min_size=3, max_size=3),
    centre=st.lists(st.floats(-20, 20), min_size=3, max_size=3),
)
def test_input_region_keeps_its_size_inside_U_about_the_centre(fraction: list, centre: list) -> None:
    u_min, u_max = np.array([-10.0, -5.0, -1.0]), np.array([10.0, 15.0, 1.0])
    lo, hi = input_region(u_min, u_max, np.array(fraction), np.array(centre))
    assert np.all(u_min <= lo + 1e-12) and np.all(hi <= u_max + 1e-12)
    np.testing.assert_allclose(hi - lo, np.array(fraction) * (u_max - u_min))
    # Centred on `centre` unless that would leave U; then against U's edge.
    inside = (np.array(centre) - lo >= -1e-12) & (hi - np.array(centre) >= -1e-12)
    middle = (lo + hi) / 2
    at_edge = np.isclose(lo, u_min) | np.isclose(hi, u_max)
    assert np.all(np.isclose(middle, centre) | at_edge)
    assert np.all(inside | at_edge)
    lo_mid, hi_mid = input_region(u_min, u_max, 0.5)
    np.testing.assert_allclose((lo_mid + hi_mid) / 2, (u_min + u_max) / 2)
    with pytest.raises(ValueError, match="centre"):
        input_region(u_min, u_max, 0.5, np.array([0.0, np.nan, 0.0]))


def test_input_region_is_centred_on_the_goal_input(mpc: RobustNMPC) -> None:
    """The arm's gravity torque at the goal is the middle of U_R (symmetric feedback headroom)."""
    anc, robot, u_goal = mpc.ancillary, mpc.robot, mpc.cost.u_goal
    shrunk = anc.u_hi - anc.u_lo < robot.u_max - robot.u_min  # joints whose U_R is smaller than U
    assert np.any(shrunk)
    np.testing.assert_allclose(((anc.u_lo + anc.u_hi) / 2)[shrunk], u_goal[shrunk])


def test_gain_makes_the_linearised_error_dynamics_the_target(mpc: RobustNMPC) -> None:
    anc = mpc.ancillary
    rng = np.random.default_rng(1)
    z = rng.uniform(anc.x_lo, anc.x_hi, (5, mpc.robot.nx))
    v = rng.uniform(anc.u_lo, anc.u_hi, (5, mpc.robot.nu)) * 0.3
    K = anc.gains(z, v)
    P_half = np.linalg.cholesky(anc.P).T
    target = np.linalg.norm(P_half @ anc.A_star @ np.linalg.inv(P_half), 2)
    for i in range(5):
        eps = 1e-6
        J = np.empty((mpc.robot.nx, mpc.robot.nx))
        base = np.asarray(mpc.F(z[i], v[i])).ravel()
        for c in range(mpc.robot.nx):
            e = np.zeros(mpc.robot.nx)
            e[c] = eps
            J[:, c] = (np.asarray(mpc.F(z[i] + e, v[i] + K[i] @ e)).ravel() - base) / eps
        rate = np.linalg.norm(P_half @ J @ np.linalg.inv(P_half), 2)
        assert rate < 1 and rate <= anc.rho_found + 1e-6
        assert rate == pytest.approx(target, abs=0.1)


def test_pd_error_dynamics_is_the_exact_discretisation() -> None:
    A = pd_error_dynamics(1, 0.05, 10.0, 1.0)
    # Critically damped: q(t) = (1 + omega t) exp(-omega t) from q = 1, v = 0.
    assert A[0, 0] == pytest.approx((1 + 0.5) * np.exp(-0.5), rel=1e-12)


def test_bad_settings_are_rejected() -> None:
    with pytest.raises(ValueError, match="tightening"):
        MPCSettings(tightening="tube")
    with pytest.raises(ValueError, match="discrete"):
        MPCSettings(tightening="feedback", time_model="continuous")
    with pytest.raises(ValueError, match="feedback_input_fraction"):
        MPCSettings(feedback_input_fraction=1.5)
    with pytest.raises(ValueError, match="feedback_omega"):
        MPCSettings(feedback_omega=0.0)


def test_no_contraction_is_a_clear_error() -> None:
    robot = load_robot("two_link")
    mpc = RobustNMPC(robot, horizon=5)
    with pytest.raises(ValueError, match="does not contract"):
        design_ancillary(
            mpc.F,
            robot.nq,
            0.05,
            robot.x_min,
            robot.x_max,
            robot.u_min,
            robot.u_max,
            np.arange(2, 4),
            omega=4.0,
            zeta=1.0,
            input_fraction=1.0,
            tube_radius=0.0,
            samples=500,
        )


@pytest.mark.parametrize("kind", ["uniform", "sinusoidal"])
def test_disturbed_closed_loops_at_the_bound_stay_in_X_and_U(kind: str) -> None:
    env = TriggerEnv(
        "two_link", mpc_settings=FEEDBACK, disturbance=kind, disturbance_bound=GAMMA, report_timing=False
    )
    robot = env.torque_env.robot
    sources = set()
    for seed in range(6):
        env.reset(seed=seed)
        for k in range(60):
            _, _, terminated, truncated, info = env.step(1 if k % 5 == 0 else 0)
            assert info["constraint_violation"] == 0
            assert not info["solve_failed"]
            u = info["applied_input"]
            assert np.all(u >= robot.u_min) and np.all(u <= robot.u_max)
            sources.add(info["hold_source"])
            if terminated or truncated:
                break
    assert "feedback" in sources  # the holds applied the ancillary feedback
