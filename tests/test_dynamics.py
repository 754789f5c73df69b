from __future__ import annotations

import itertools
import math

import numpy as np
import pinocchio as pin
import pytest

from etmpc_gym.dynamics import DEFAULT_CONTINUOUS_SUBSTEPS, Plant
from etmpc_gym.robots import load_robot


@pytest.fixture(scope="module", params=["two_link", "ur5", "panda"])
def robot(request: pytest.FixtureRequest):
    return load_robot(request.param)


def _random_state(robot, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    x = rng.uniform(robot.x_min, robot.x_max)
    u = rng.uniform(robot.u_min, robot.u_max)
    return x, u


def _independent_rk4(model: pin.Model, x: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
    data = model.createData()
    n = model.nv

    def f(z: np.ndarray) -> np.ndarray:
        return np.concatenate([z[n:], pin.aba(model, data, z[:n], z[n:], u)])

    k1 = f(x)
    k2 = f(x + h / 2 * k1)
    k3 = f(x + h / 2 * k2)
    k4 = f(x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_f_is_pin_aba(robot) -> None:
    plant = Plant(robot.model, 0.05)
    data = robot.model.createData()
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, u = _random_state(robot, rng)
        expected = pin.aba(robot.model, data, x[: robot.nq], x[robot.nq :], u)
        np.testing.assert_array_equal(plant.f(x, u), np.concatenate([x[robot.nq :], expected]))


def test_discrete_map_is_one_rk4_step(robot) -> None:
    plant = Plant(robot.model, 0.05)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x, u = _random_state(robot, rng)
        np.testing.assert_allclose(
            plant.nominal_step(x, u), _independent_rk4(robot.model, x, u, 0.05), rtol=1e-12, atol=1e-12
        )
        x_next, w = plant.step(x, u, 0.0)
        np.testing.assert_array_equal(x_next, plant.nominal_step(x, u))
        np.testing.assert_array_equal(w, 0.0)


def test_discrete_disturbance_is_added_after_the_step() -> None:
    robot = load_robot("two_link")
    plant = Plant(robot.model, 0.05)
    x, u = robot.x_start, np.zeros(2)
    w = np.array([0.0, 0.0, 0.01, -0.02])
    x_next, applied = plant.step(x, u, 0.0, lambda t: w)
    np.testing.assert_array_equal(applied, w)
    np.testing.assert_allclose(x_next, plant.nominal_step(x, u) + w, rtol=0, atol=1e-15)


def test_continuous_converges_as_substeps_grow() -> None:
    robot = load_robot("two_link")
    x, u = robot.x_start, np.array([20.0, 5.0])
    reference = Plant(robot.model, 0.05, "continuous", substeps=1000).nominal_step(x, u)
    errors = [
        np.linalg.norm(Plant(robot.model, 0.05, "continuous", substeps=s).nominal_step(x, u) - reference)
        for s in (1, 2, 4, 8)
    ]
    assert all(later < earlier for earlier, later in itertools.pairwise(errors))
    # RK4 is 4th order: halving h divides the error by about 16.
    assert errors[2] / errors[3] > 10
    default = Plant(robot.model, 0.05, "continuous").nominal_step(x, u)
    assert np.linalg.norm(default - reference) < 1e-6


def test_continuous_default_accuracy_over_the_state_box() -> None:
    robot = load_robot("two_link")
    rng = np.random.default_rng(3)
    plant = Plant(robot.model, 0.05, "continuous")
    fine = Plant(robot.model, 0.05, "continuous", substeps=1000)
    assert plant.substeps == DEFAULT_CONTINUOUS_SUBSTEPS
    for _ in range(40):
        x, u = _random_state(robot, rng)
        assert np.linalg.norm(plant.nominal_step(x, u) - fine.nominal_step(x, u)) < 1e-6


def test_continuous_disturbance_is_sampled_per_substep() -> None:
    robot = load_robot("two_link")
    plant = Plant(robot.model, 0.05, "continuous", substeps=5)
    times: list[float] = []

    def w(t: float) -> np.ndarray:
        times.append(t)
        return np.zeros(4)

    x_next, applied = plant.step(robot.x_start, np.zeros(2), 1.0, w)
    assert applied.shape == (5, 4)
    np.testing.assert_allclose(times, 1.0 + 0.01 * np.arange(5))
    np.testing.assert_allclose(x_next, plant.nominal_step(robot.x_start, np.zeros(2)))


def test_constant_state_disturbance_in_continuous_time_shifts_the_state() -> None:
    robot = load_robot("two_link")
    plant = Plant(robot.model, 0.05, "continuous", substeps=10)
    w = np.array([0.1, 0.0, 0.0, 0.0])  # a constant drift on q1
    x_next, _ = plant.step(np.zeros(4), np.zeros(2), 0.0, lambda t: w)
    # Upright at rest with a small drift: q1 moves by about w * dt.
    drift = Plant(robot.model, 0.05, "continuous", substeps=10).nominal_step(np.zeros(4), np.zeros(2))
    assert math.isclose(x_next[0] - drift[0], 0.1 * 0.05, rel_tol=0.05)


@pytest.mark.parametrize("dt", [0.0, -0.1, math.nan, math.inf])
def test_bad_dt(dt: float) -> None:
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        Plant(load_robot("two_link").model, dt)


def test_bad_time_model_and_substeps() -> None:
    model = load_robot("two_link").model
    with pytest.raises(ValueError, match="time_model must be one of"):
        Plant(model, 0.05, "hybrid")
    with pytest.raises(ValueError, match="only for time_model='continuous'"):
        Plant(model, 0.05, "discrete", substeps=4)
    with pytest.raises(ValueError, match="substeps must be an integer >= 1"):
        Plant(model, 0.05, "continuous", substeps=0)


def test_rk4_with_a_zero_disturbance_is_the_nominal_step_and_keeps_no_state(robot) -> None:
    # The nominal and the disturbed RK4 are two code paths sharing the stage buffers: with w = 0 they
    # agree to round-off, and a step does not depend on the steps taken before it.
    plant, fresh = Plant(robot.model, 0.05), Plant(robot.model, 0.05)
    rng = np.random.default_rng(2)
    states = [_random_state(robot, rng) for _ in range(10)]
    for x, u in states:
        nominal = plant.rk4(x, u, 0.05)
        np.testing.assert_allclose(plant.rk4(x, u, 0.05, np.zeros(robot.nx)), nominal, rtol=1e-14, atol=1e-14)
    x, u = states[0]
    np.testing.assert_array_equal(plant.rk4(x, u, 0.05), fresh.rk4(x, u, 0.05))
    w = rng.normal(size=robot.nx)
    np.testing.assert_array_equal(plant.rk4(x, u, 0.01, w), fresh.rk4(x, u, 0.01, w))


def test_numpy_integer_substeps_are_integers() -> None:
    # substeps from a numpy range (a sweep) is an integer: not "must be an integer >= 1, got 4".
    model = load_robot("two_link").model
    plant = Plant(model, 0.05, "continuous", substeps=np.int64(4))
    assert plant.substeps == 4 and type(plant.substeps) is int
    assert Plant(model, 0.05, "discrete", substeps=np.int64(1)).substeps == 1
    for bad in (True, 2.5, np.float64(4.0)):
        with pytest.raises(ValueError, match="substeps must be an integer >= 1"):
            Plant(model, 0.05, "continuous", substeps=bad)
