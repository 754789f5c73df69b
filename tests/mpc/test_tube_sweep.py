"""The feedback tube over a tracking task's sweep (`SweepRegion`, `sweep_region`, `reference_guard`)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.mpc.tube_goal_set import (
    ReferenceGuard,
    SweepRegion,
    SweepRegionData,
    dynamic_torque_bound,
    goal_set_data,
    sweep_region,
)
from etmpc_gym.mpc.tube_search import TubeChoice
from etmpc_gym.robots import load_robot
from etmpc_gym.tasks import Task, TaskSampler
from tests.mpc.test_tube_goal_set import _data  # the 2-link boxes, goal and start of the goal-set tests

TWO_LINK = load_robot("two_link")
CHOICE = TubeChoice("inertia", 11.0, 0.5, 0.25, 20.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"speed": (1.0,), "acceleration": (1.0, 1.0)}, "SweepRegion.speed must be 2 finite"),
        ({"speed": (1.0, -1.0), "acceleration": (1.0, 1.0)}, "SweepRegion.speed"),
        ({"speed": (1.0, 1.0), "acceleration": (1.0, math.inf)}, "SweepRegion.acceleration"),
        ({"speed": (1.0, 1.0)}, "SweepRegion.acceleration"),
    ],
)
def test_a_bad_sweep_region_is_refused_with_what_is_allowed(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SweepRegion((0.0, 0.0), (1.0, 1.0), **kwargs)


def test_the_sweep_region_is_the_samplers_sweep_and_starts_on_the_reference() -> None:
    sampler = TaskSampler(TWO_LINK, "track", amplitude=0.2, frequency_range=(0.1, 0.5))
    region = sweep_region(sampler)
    low, high, speed, acceleration = sampler.sweep(0.0)
    assert region.low == tuple(low) and region.high == tuple(high)
    assert region.speed == tuple(speed) and region.acceleration == tuple(acceleration)
    assert region.travel == (0.0, 0.0)  # an episode starts on its reference: nothing to travel
    with pytest.raises(ValueError, match="task='track'"):
        sweep_region(TaskSampler(TWO_LINK))


@settings(max_examples=40, deadline=None)
@given(
    q=st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=2),
    v=st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
    a=st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
)
def test_the_dynamic_torque_bound_holds_at_every_speed_and_acceleration(q, v, a) -> None:
    # A one-point box: the bound is exact in the acceleration and an upper bound in the velocity.
    model, data = TWO_LINK.model, TWO_LINK.model.createData()
    speed, acceleration = np.array([0.7, 1.3]), np.array([2.0, 5.0])
    point = np.array(q)
    bound = dynamic_torque_bound(model, point, point, speed, acceleration, samples=1)
    vel, acc = np.array(v) * speed, np.array(a) * acceleration
    torque = pin.rnea(model, data, point, vel, acc) - pin.rnea(model, data, point, np.zeros(2), np.zeros(2))
    assert np.all(np.abs(torque) <= bound + 1e-9)
    # no slack in the acceleration: at rest the bound is sum_j |M_ij| A_j, reached by a = A sign(M_i.)
    M = np.array(pin.crba(model, data, point))
    M = np.triu(M) + np.triu(M, 1).T
    at_rest = dynamic_torque_bound(model, point, point, np.zeros(2), acceleration, samples=1)
    np.testing.assert_allclose(at_rest, np.abs(M) @ acceleration)


def test_the_dynamic_torque_bound_refuses_bad_arguments() -> None:
    z = np.zeros(2)
    with pytest.raises(ValueError, match="speed must be a finite"):
        dynamic_torque_bound(TWO_LINK.model, z, z, np.zeros(3), z)
    with pytest.raises(ValueError, match="speed >= 0"):
        dynamic_torque_bound(TWO_LINK.model, z, z, -np.ones(2), z)


def test_the_sweep_data_covers_every_state_and_torque_of_the_references_with_the_margins() -> None:
    sampler = TaskSampler(TWO_LINK, "track")
    region = sweep_region(sampler)
    data = goal_set_data(_data(), region, TWO_LINK)
    assert isinstance(data, SweepRegionData)
    nq = TWO_LINK.nq
    x_lo, x_hi = data.state_region(CHOICE)
    u_lo, u_hi = data.input_region(CHOICE)
    full = 4.0
    # the velocity box holds the fastest reference plus the fraction a goal at rest would have
    np.testing.assert_allclose(x_hi[nq:], np.minimum(full, data.speed + CHOICE.velocity_fraction * full))
    state, inputs = data.goal_margins(x_lo, x_hi, u_lo, u_hi)
    np.testing.assert_allclose(state[nq:], x_hi[nq:] - data.speed)
    assert np.all(state > 0) and np.all(inputs > 0)
    times = 0.05 * np.arange(400)
    for seed in range(5):
        task = sampler.sample(np.random.default_rng(seed))
        x, u = task.reference(TWO_LINK, times)
        assert np.all(x >= x_lo) and np.all(x <= x_hi)
        assert np.all(u >= data.gravity_low) and np.all(u <= data.gravity_high)  # the torque range
    # the relief's per-joint scales act on a sweep's regions (they do not on a goal set's)
    wider = CHOICE.scaled("input", 1, 1.5, nq).scaled("velocity", 0, 1.5, nq)
    assert data.input_region(wider)[1][1] > u_hi[1] and data.input_region(wider)[1][0] == u_hi[0]
    assert data.state_region(wider)[1][nq] > x_hi[nq]


def test_a_sweep_faster_than_the_velocity_limits_is_refused() -> None:
    fast = SweepRegion((-0.5, -0.5), (0.5, 0.5), speed=(5.0, 0.1), acceleration=(1.0, 1.0))
    with pytest.raises(ValueError, match=r"speeds \[5.\] at joint\(s\) \[0\] reach the velocity limits"):
        goal_set_data(_data(), fast, TWO_LINK)


def _task(centre: np.ndarray, amplitude: float, frequency: float = 0.2) -> Task:
    nq = TWO_LINK.nq
    a = np.full((1, nq), amplitude)
    f = np.full((1, nq), frequency)
    task = Task("track", np.zeros(2 * nq), np.concatenate([centre, np.zeros(nq)]), a, f, np.zeros((1, nq)))
    return Task("track", task.reference(TWO_LINK, 0.0)[0], task.goal, a, f, task.phases)


def test_the_reference_guard_checks_states_for_all_time_and_torques_at_the_instants() -> None:
    nq = TWO_LINK.nq
    x_lo, x_hi = -np.ones(2 * nq), np.ones(2 * nq)
    u_lo, u_hi = -np.full(nq, 200.0), np.full(nq, 200.0)
    guard = ReferenceGuard(x_lo, x_hi, u_lo, u_hi, TWO_LINK, 0.05, duration=5.0)
    assert guard(_task(np.zeros(nq), 0.3))
    assert not guard(_task(np.array([0.8, 0.0]), 0.3))  # its positions reach 1.1 at some time
    assert not guard(_task(np.zeros(nq), 0.3, frequency=0.6))  # its speed reaches 0.3 * 2 pi 0.6 > 1
    g = pin.computeGeneralizedGravity(TWO_LINK.model, TWO_LINK.model.createData(), np.zeros(nq))
    tight = ReferenceGuard(x_lo, x_hi, g - 1e-3, g + 1e-3, TWO_LINK, 0.05, duration=5.0)
    assert not tight(_task(np.zeros(nq), 0.3))  # its torques move away from the gravity's
    x, u = _task(np.zeros(nq), 0.3).window(TWO_LINK, 0.0, 5, 0.05)
    assert guard.covers(x, u) and not guard.covers(x * 10, u)
    with pytest.raises(ValueError, match="dt must be finite"):
        ReferenceGuard(x_lo, x_hi, u_lo, u_hi, TWO_LINK, 0.0)


def test_the_settings_take_a_sweep_region_as_a_mapping_of_its_fields() -> None:
    from etmpc_gym.mpc.settings import MPCSettings
    from etmpc_gym.mpc.tube_goal_set import GoalRegion

    fields = {"low": (0.0, 0.0), "high": (1.0, 1.0), "speed": (0.5, 0.5), "acceleration": (1.0, 1.0)}
    region = MPCSettings(feedback_goal_region=fields).feedback_goal_region
    assert isinstance(region, SweepRegion) and region == SweepRegion(**fields)
    assert type(GoalRegion.coerce({"low": (0.0,), "high": (1.0,)})) is GoalRegion
    with pytest.raises(ValueError, match=r"feedback_goal_region: SweepRegion.acceleration"):
        GoalRegion.coerce({"low": (0.0,), "high": (1.0,), "speed": (0.5,)})
