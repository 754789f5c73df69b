"""Tests for the OCP solver (`etmpc_gym.mpc.solver`, `etmpc_gym.mpc.backends`): warm start, RTI, QPs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from two_link_problem import N_TEST

from etmpc_gym.dynamics import Plant
from etmpc_gym.mpc.nmpc import RobustNMPC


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


def test_failures_are_reported_not_raised(two_link) -> None:
    mpc = RobustNMPC(two_link, horizon=N_TEST, max_iter=1)
    plan = mpc.solve(two_link.x_start, warm_start=False)
    assert not plan.success and plan.status
    nan_plan = mpc.solve(np.full(4, np.nan))
    assert not nan_plan.success and "non-finite" in nan_plan.status
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        mpc.solve(np.zeros(3))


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


@pytest.mark.parametrize("mode", ["speed", "robust"])
def test_rti_hpipm_mode_keeps_the_closed_loop(two_link, mode: str) -> None:
    """hpipm's `speed_abs` (the RTI's default) and its stricter modes give the same closed loop."""
    settings = {"horizon": N_TEST, "qp_solver": "hpipm", "real_time_iteration": True}
    default, u_default = _closed_loop(RobustNMPC(two_link, **settings), two_link, 60)
    other, u_other = _closed_loop(RobustNMPC(two_link, rti_hpipm_mode=mode, **settings), two_link, 60)
    assert default == pytest.approx(other, rel=1e-6)
    np.testing.assert_allclose(u_default, u_other, atol=1e-4 * float(np.max(two_link.u_max)))


def _reference_guess(mpc: RobustNMPC, x: np.ndarray, shift: int) -> dict[str, np.ndarray]:
    """The warm start written out stage by stage: states and inputs shifted, the tail padded with the
    local controller along `F` (interpreted), the multipliers shifted by stages (the tail keeps its own)."""
    ocp, n, nx, nu = mpc._ocp, mpc.settings.horizon, mpc.robot.nx, mpc.robot.nu
    old = ocp._warm
    x_old, u_old = old["w"][ocp.x_index], old["w"][ocp.u_index]
    x_new, u_new = x_old.copy(), u_old.copy()
    x_new[: n + 1 - shift] = x_old[shift:]
    u_new[: n - shift] = u_old[shift:]
    for k in range(n - shift, n):
        u_new[k] = mpc.local_control(x_new[k])
        x_new[k + 1] = np.asarray(mpc.F(x_new[k], u_new[k])).ravel()
    x_new[0] = x
    w = np.empty_like(old["w"])
    w[ocp.x_index], w[ocp.u_index] = x_new, u_new
    lam_x, lam_g = old["lam_x"].copy(), old["lam_g"].copy()
    stride, gaps = nx + nu, n * nx
    if shift:
        lam_x[: -shift * stride] = old["lam_x"][shift * stride :]
        lam_g[: gaps - shift * nx] = old["lam_g"][shift * nx : gaps]
    return {"x0": w, "lam_x0": lam_x, "lam_g0": lam_g}


@pytest.mark.parametrize("shift", [0, 1, 3, N_TEST])
def test_warm_start_shifts_and_pads_the_last_solution(mpc, two_link, shift: int) -> None:
    mpc.reset()
    plan = mpc.solve(two_link.x_start)
    assert plan.success
    x = plan.x[min(shift, N_TEST)]
    expected = _reference_guess(mpc, x, shift)
    guess = mpc._ocp._initial_guess(x, shift)
    for name, value in expected.items():
        np.testing.assert_allclose(guess[name], value, rtol=0, atol=1e-12, err_msg=name)
    cold = mpc._ocp._initial_guess(x, None)
    np.testing.assert_array_equal(cold["x0"][mpc._ocp.x_index], np.tile(x, (N_TEST + 1, 1)))
    np.testing.assert_array_equal(cold["x0"][mpc._ocp.u_index], mpc._ocp.u_guess)
    assert not cold["lam_x0"].any() and not cold["lam_g0"].any()


def test_the_warm_start_pads_with_the_compiled_prediction_map(mpc, two_link) -> None:
    """Compiled with the linearisation's flags, the padding's step agrees with `F` to round-off."""
    step = mpc._ocp._pad_step
    assert step.function.is_a("External")
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.uniform(two_link.x_min, two_link.x_max)
        u = rng.uniform(two_link.u_min, two_link.u_max)
        step.inputs["x"][:], step.inputs["u"][:] = x, u
        step()
        expected = np.asarray(mpc.F(x, u)).ravel()
        np.testing.assert_allclose(step.outputs["x_next"], expected, rtol=1e-12, atol=1e-12)


def test_real_time_iteration_falls_back_to_a_full_solve(two_link) -> None:
    rti = RobustNMPC(two_link, horizon=N_TEST, real_time_iteration=True)
    rti.solve(two_link.x_start)
    far = np.array(two_link.x_goal, dtype=float)  # a jump the shifted warm start cannot follow in one step
    rti._rti_solver.tol = -1.0  # every step "infeasible": the full solve must take over
    plan = rti.solve(far)
    assert plan.success and plan.status == "Solve_Succeeded"


def test_real_time_iteration_rejects_a_non_finite_step(two_link) -> None:
    rti = RobustNMPC(two_link, horizon=N_TEST, real_time_iteration=True)
    first = rti.solve(two_link.x_start)
    ocp = rti._ocp
    guess = ocp._initial_guess(first.x[1], 1)
    stats, _ = ocp.rti.solve(guess, ocp.bounds, ocp._x0, first.x[1])
    assert stats["success"] and stats["return_status"] == "RTI_Step"
    guess["lam_g0"][0] = np.nan  # a NaN multiplier warm-starts the active-set QP into a NaN step
    stats, _ = ocp.rti.solve(guess, ocp.bounds, ocp._x0, first.x[1])
    assert not stats["success"] and stats["return_status"] == "RTI_Step_Infeasible"
    assert not np.isfinite(ocp.rti.outputs["x"]).all()  # rejected for it


def test_compiled_and_interpreted_solvers_agree(mpc, two_link) -> None:
    interpreted = RobustNMPC(two_link, horizon=N_TEST, compile=False)
    a = mpc.solve(two_link.x_start, warm_start=False)
    b = interpreted.solve(two_link.x_start, warm_start=False)
    assert a.success and b.success
    np.testing.assert_allclose(a.u, b.u, atol=1e-8)


def test_the_recovery_problem_drops_the_tightening_and_the_terminal_set(two_link) -> None:
    import warnings

    from etmpc_gym.errors import GuaranteeWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        tight = RobustNMPC(two_link, horizon=8, disturbance_bound=0.01)
    ocp = tight._ocp
    relaxed = ocp.relaxed_bounds()
    n = tight.settings.horizon
    np.testing.assert_array_equal(relaxed["lbx"][ocp.x_index[1:]], np.tile(two_link.x_min, (n, 1)))
    np.testing.assert_array_equal(relaxed["ubx"][ocp.u_index], np.tile(two_link.u_max, (n, 1)))
    assert relaxed["ubg"][-1] == np.inf and ocp.bounds["ubg"][-1] < np.inf  # the OCP's own stay
    assert np.all(ocp.bounds["ubx"][ocp.x_index[1:]] < relaxed["ubx"][ocp.x_index[1:]])
    # From the start the tightened OCP of this short horizon has no solution; the recovery problem has.
    x = two_link.x_start
    assert not tight.solve(x, warm_start=False).success
    plan = tight.solve(x, warm_start=False, relaxed=True)
    assert plan.success
    assert np.all(plan.x >= two_link.x_min - 1e-6) and np.all(plan.x <= two_link.x_max + 1e-6)
    assert np.all(np.abs(plan.u) <= two_link.tau_max + 1e-6)


@pytest.mark.parametrize(
    ("qp_solver", "rti"), [("qrqp", False), ("hpipm", True)], ids=["qrqp-sqp", "hpipm-rti"]
)
def test_stage_linearisation_keeps_the_closed_loop(two_link, qp_solver: str, rti: bool) -> None:
    """The stage-wise Jacobian (compiled with its own flags) gives the closed loop of CasADi's AD of g."""
    settings = {"horizon": N_TEST, "qp_solver": qp_solver, "real_time_iteration": rti}
    reference = RobustNMPC(two_link, linearisation="nlp", **settings)
    staged = RobustNMPC(two_link, linearisation="stage", **settings)
    portable = RobustNMPC(two_link, linearisation="stage", linearisation_flags="-O1", **settings)
    assert reference._ocp.solver.function.get_function("nlp_jac_fg").name() != "ocp_linearisation"
    assert staged._ocp.solver.function.get_function("nlp_jac_fg").name() == "ocp_linearisation"
    cost_ref, u_ref = _closed_loop(reference, two_link, 100)
    for mpc in (staged, portable):
        cost, u = _closed_loop(mpc, two_link, 100)
        assert cost == pytest.approx(cost_ref, rel=1e-6)
        np.testing.assert_allclose(u, u_ref, atol=1e-6 * float(np.max(two_link.u_max)))


def test_a_given_plan_is_the_next_solves_start(mpc, two_link) -> None:
    # A solver held to one iteration fails from a cold start, and converges from the optimal plan given
    # as its warm start (`start_from`: primal the plan, multipliers zero).
    plan = mpc.solve(two_link.x_start, warm_start=False)
    assert plan.success
    short = RobustNMPC(two_link, horizon=N_TEST, max_iter=1)
    assert not short.solve(two_link.x_start, warm_start=False).success
    short.start_from(plan.x, plan.u)
    guess = short._ocp._initial_guess(two_link.x_start, 0)
    np.testing.assert_array_equal(guess["x0"][short._ocp.x_index], plan.x)
    np.testing.assert_array_equal(guess["x0"][short._ocp.u_index], plan.u)
    assert not guess["lam_x0"].any() and not guess["lam_g0"].any()
    again = short.solve(two_link.x_start, shift=0)
    assert again.success and again.iterations == 1
    assert math.isclose(again.cost, plan.cost, rel_tol=1e-9)
    with pytest.raises(ValueError, match=r"states must be \(\d+, 4\) and inputs"):
        short.start_from(plan.x[:-1], plan.u)
    with pytest.raises(ValueError, match="finite"):
        short.start_from(np.full_like(plan.x, np.nan), plan.u)
