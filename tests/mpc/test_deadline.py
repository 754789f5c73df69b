"""The wall-time limit of a solve (`MPCSettings.max_solve_time`) and Ctrl-C during a solve."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from two_link_problem import N_TEST

from etmpc_gym.mpc.deadline import TIME_LIMIT_STATUS
from etmpc_gym.mpc.nmpc import RobustNMPC


@pytest.mark.parametrize("backend", ["sqp", "ipopt"])
def test_a_solve_past_its_time_limit_fails_and_is_not_retried(two_link, backend) -> None:
    tiny = RobustNMPC(two_link, horizon=N_TEST, backend=backend, max_solve_time=1e-9)
    calls = []
    if tiny._ocp.fallback is not None:
        real = tiny._ocp.fallback.solve
        tiny._ocp.fallback.solve = lambda *a: calls.append(1) or real(*a)
    plan = tiny.solve(two_link.x_start, warm_start=False)
    assert not plan.success
    assert plan.status.startswith(TIME_LIMIT_STATUS) and "User_Requested_Stop" in plan.status
    assert calls == []  # the line-search retry does not start after the limit
    assert np.all(np.isfinite(plan.u))


def test_a_generous_limit_changes_nothing(two_link, mpc) -> None:
    limited = RobustNMPC(two_link, horizon=N_TEST, max_solve_time=60.0)
    x = two_link.x_start
    for _ in range(3):
        a, b = mpc.solve(x, warm_start=False), limited.solve(x, warm_start=False)
        assert a.success and b.success and a.status == b.status
        np.testing.assert_array_equal(a.u, b.u)
        x = a.x[1]


def test_keyboard_interrupt_inside_a_solve_propagates(two_link, monkeypatch) -> None:
    mpc = RobustNMPC(two_link, horizon=N_TEST)

    def interrupted(*args):  # what CasADi raises when Ctrl-C arrives inside sqpmethod
        raise RuntimeError(
            "Error in Function::call for 'nmpc' [Sqpmethod] at .../casadi/core/function.cpp:514:\n"
            "KeyboardInterrupt"
        )

    monkeypatch.setattr(mpc._ocp.solver, "solve", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mpc.solve(two_link.x_start, warm_start=False)


def test_casadi_reports_ctrl_c_in_sqpmethod_as_the_solver_expects() -> None:
    """The contract `_reraise_interrupt` relies on, with a real SIGINT in a child process."""
    code = textwrap.dedent(
        """
        import os, subprocess, casadi as ca
        from etmpc_gym.mpc.solver import _reraise_interrupt
        n = 400
        x = ca.MX.sym("x", n)
        f = ca.sumsqr(1 - x[:-1]) + 100 * ca.sumsqr(x[1:] - x[:-1] ** 2)
        quiet = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
        options = {"qpsol": "qrqp", "qpsol_options": quiet, "print_header": False, "print_iteration": False,
                   "print_status": False, "print_time": False, "max_iter": 10**6, "tol_pr": 1e-300,
                   "tol_du": 1e-300, "error_on_fail": False, "min_step_size": 0, "max_iter_ls": 0}
        solver = ca.nlpsol("s", "sqpmethod", {"x": x, "f": f, "g": ca.sin(x)}, options)
        subprocess.Popen(["sh", "-c", f"sleep 1; kill -INT {os.getpid()}"])
        try:
            solver(x0=[-1.2] * n, lbg=-0.5, ubg=0.5)
            print("returned")
        except RuntimeError as err:
            try:
                _reraise_interrupt(err)
                print("swallowed")
            except KeyboardInterrupt:
                print("interrupt")
        """
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.stdout.strip().splitlines()[-1] in ("interrupt", "returned"), result.stderr[-2000:]
    if result.stdout.strip().endswith("returned"):
        pytest.skip("the solve ended before the signal (a fast machine)")


def test_failed_solves_are_counted_not_printed(two_link, capfd) -> None:
    mpc = RobustNMPC(two_link, horizon=10, max_iter=3)
    rng = np.random.default_rng(0)
    capfd.readouterr()
    scale = np.array([1.0, 1.0, 10.0, 10.0])
    for _ in range(5):  # far outside X: the line search's trial points overflow to NaN
        mpc.solve((two_link.x_start + rng.normal(0, 3, 4) * scale) * 1e8, warm_start=False)
    out, err = capfd.readouterr()
    assert "CasADi" not in out + err and "NaN detected" not in out + err
    report = mpc.solver_report()
    assert report["failed"] == 5 == sum(report["by_status"].values())
    assert report["nan_evaluations"] >= 0
