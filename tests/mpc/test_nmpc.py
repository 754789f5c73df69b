from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401
from etmpc_gym.dynamics import Plant
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.controller import NMPCController
from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot

N_TEST = 15  # a short horizon keeps the tests fast; the benchmarks use N = 20


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def mpc(two_link) -> RobustNMPC:
    return RobustNMPC(two_link, horizon=N_TEST)


def test_nominal_closed_loop_reaches_the_goal() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    controller = NMPCController(env, horizon=N_TEST)
    obs, _ = env.reset(seed=0)
    for _ in range(env.spec.max_episode_steps):
        action, _ = controller.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        assert info["constraint_violation"] <= 1e-9  # the plan rides the velocity limit
        if terminated or truncated:
            break
    assert info["distance"] < 1e-3
    assert controller.failures == 0


def test_robust_closed_loop_never_leaves_X(two_link) -> None:
    probe = RobustNMPC(two_link, horizon=N_TEST, robust=False)
    bound = min(probe.robust_bound, 0.02)
    assert bound > 0
    for seed in range(3):
        env = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance="uniform", disturbance_bound=bound)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)  # the cap warning, if any, is tested elsewhere
            controller = NMPCController(env, horizon=N_TEST)
        obs, _ = env.reset(seed=seed)
        for _ in range(120):
            action, _ = controller.predict(obs)
            obs, _, terminated, truncated, info = env.step(action)
            assert info["constraint_violation"] <= 1e-9
            assert not terminated


def test_plan_predictions_are_the_plant_map(mpc, two_link) -> None:
    plan = mpc.solve(two_link.x_start, warm_start=False)
    assert plan.success, plan.status
    assert plan.u.shape == (N_TEST, 2) and plan.x.shape == (N_TEST + 1, 4)
    plant = Plant(two_link.model, 0.05)
    x = two_link.x_start
    for k in range(N_TEST):
        x = plant.nominal_step(x, plan.u[k])
        np.testing.assert_allclose(plan.x[k + 1], x, atol=1e-8)
    np.testing.assert_allclose(mpc.predict(two_link.x_start, plan.u), plan.x, atol=1e-10)
    assert math.isclose(mpc.objective(plan), plan.cost, rel_tol=1e-9)
    assert np.all(plan.u <= two_link.u_max + 1e-9) and np.all(plan.u >= two_link.u_min - 1e-9)
    assert plan.wall_time > 0 and plan.solver_time > 0 and plan.iterations >= 1


def test_warm_and_cold_solves_agree(mpc, two_link) -> None:
    x = two_link.x_start
    first = mpc.solve(x, warm_start=False)
    x_next = first.x[1]
    warm = mpc.solve(x_next, shift=1)
    cold = mpc.solve(x_next, warm_start=False)
    assert warm.success and cold.success
    np.testing.assert_allclose(warm.u, cold.u, atol=1e-3 * two_link.tau_max.max())
    assert math.isclose(warm.cost, cold.cost, rel_tol=1e-5)
    assert warm.iterations <= cold.iterations


def test_ipopt_backend_agrees_with_sqp(mpc, two_link) -> None:
    reference = RobustNMPC(two_link, horizon=N_TEST, backend="ipopt")
    a = mpc.solve(two_link.x_start, warm_start=False)
    b = reference.solve(two_link.x_start, warm_start=False)
    assert b.success, b.status
    assert math.isclose(a.cost, b.cost, rel_tol=1e-4)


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


def test_failures_are_reported_not_raised(two_link) -> None:
    mpc = RobustNMPC(two_link, horizon=N_TEST, max_iter=1)
    plan = mpc.solve(two_link.x_start, warm_start=False)
    assert not plan.success and plan.status
    nan_plan = mpc.solve(np.full(4, np.nan))
    assert not nan_plan.success and "non-finite" in nan_plan.status
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        mpc.solve(np.zeros(3))


def test_controller_falls_back_on_failure() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    controller = NMPCController(env, horizon=N_TEST)
    obs, _ = env.reset(seed=0)
    good, _ = controller.predict(obs)
    plan = controller.last_plan
    action, _ = controller.predict(np.full(4, np.nan))
    np.testing.assert_array_equal(action, plan.u[1])
    assert controller.failures == 1
    assert good.shape == (2,)


def test_real_time_iteration(two_link) -> None:
    rti = RobustNMPC(two_link, horizon=N_TEST, real_time_iteration=True)
    first = rti.solve(two_link.x_start)
    second = rti.solve(first.x[1])
    assert first.success and second.success and second.iterations == 1
    assert first.status == "Solve_Succeeded" and second.status == "RTI_Step"  # the first is a full solve
    # The step's cost is the objective at its iterate (exact: the objective is quadratic).
    assert second.cost == pytest.approx(rti.objective(second), rel=1e-12)


def _closed_loop(mpc: RobustNMPC, robot, steps: int) -> tuple[float, np.ndarray]:
    """Nominal closed loop from `x_start`: its cost `sum L dt` and the applied inputs."""
    plant = Plant(robot.model, mpc.settings.dt)
    x, total, inputs = np.array(robot.x_start, dtype=float), 0.0, []
    for _ in range(steps):
        plan = mpc.solve(x)
        assert plan.success, plan.status
        total += mpc.cost(x, plan.u[0]) * mpc.settings.dt
        inputs.append(plan.u[0])
        x = plant.nominal_step(x, plan.u[0])
    return total, np.array(inputs)


@pytest.mark.parametrize("rti", [False, True], ids=["sqp", "rti"])
def test_hpipm_closed_loop_equals_qrqp(two_link, rti: bool) -> None:
    reference = RobustNMPC(two_link, horizon=N_TEST, qp_solver="qrqp", real_time_iteration=rti)
    structured = RobustNMPC(two_link, horizon=N_TEST, qp_solver="hpipm", real_time_iteration=rti)
    cost_ref, u_ref = _closed_loop(reference, two_link, 60)
    cost, u = _closed_loop(structured, two_link, 60)
    assert cost == pytest.approx(cost_ref, rel=1e-6)
    np.testing.assert_allclose(u, u_ref, atol=1e-4 * float(np.max(two_link.u_max)))


def test_real_time_iteration_closed_loop_equals_full_sqp(two_link) -> None:
    full, _ = _closed_loop(RobustNMPC(two_link, horizon=N_TEST, qp_solver="hpipm"), two_link, 60)
    rti, _ = _closed_loop(
        RobustNMPC(two_link, horizon=N_TEST, qp_solver="hpipm", real_time_iteration=True), two_link, 60
    )
    assert rti == pytest.approx(full, rel=1e-6)


def test_real_time_iteration_falls_back_to_a_full_solve(two_link) -> None:
    rti = RobustNMPC(two_link, horizon=N_TEST, real_time_iteration=True)
    rti.solve(two_link.x_start)
    far = np.array(two_link.x_goal, dtype=float)  # a jump the shifted warm start cannot follow in one step
    rti._rti_solver.tol = -1.0  # every step "infeasible": the full solve must take over
    plan = rti.solve(far)
    assert plan.success and plan.status == "Solve_Succeeded"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"horizon": 0}, "horizon"),
        ({"dt": 0.0}, "dt must be"),
        ({"Q": -np.eye(4)}, "Q must be positive definite"),
        ({"R": [1.0, 0.0]}, "R must be positive definite"),
        ({"backend": "acados"}, "backend must be one of"),
        ({"qp_solver": "osqp"}, "qp_solver must be one of"),
        ({"terminal": "box"}, "terminal must be one of"),
        ({"disturbance_bound": -1.0}, "disturbance_bound"),
        ({"real_time_iteration": True, "backend": "ipopt"}, "real_time_iteration"),
        ({"safety_factor": 0.5}, "safety_factor"),
    ],
)
def test_bad_settings(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MPCSettings(**kwargs)


def test_compiled_and_interpreted_solvers_agree(mpc, two_link) -> None:
    interpreted = RobustNMPC(two_link, horizon=N_TEST, compile=False)
    a = mpc.solve(two_link.x_start, warm_start=False)
    b = interpreted.solve(two_link.x_start, warm_start=False)
    assert a.success and b.success
    np.testing.assert_allclose(a.u, b.u, atol=1e-8)
