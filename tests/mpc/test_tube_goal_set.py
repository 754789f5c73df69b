"""The feedback tube over a goal set (`etmpc_gym.mpc.tube_goal_set`, `feedback_goal_region`)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.tube_goal_set import GoalRegion, goal_guard, goal_region, goal_set_data, gravity_range
from etmpc_gym.mpc.tube_region import input_region
from etmpc_gym.mpc.tube_search import TubeChoice, TubeRegionData
from etmpc_gym.robots import load_robot
from etmpc_gym.tasks import TaskSampler

TWO_LINK = load_robot("two_link")
LOW, HIGH = np.array([-0.8, -0.8]), np.array([0.8, 0.8])
CHOICE = TubeChoice("inertia", 11.0, 0.5, 0.25, 20.0)


def _gravity(q: np.ndarray) -> np.ndarray:
    return np.array(pin.computeGeneralizedGravity(TWO_LINK.model, TWO_LINK.model.createData(), q))


def _data() -> TubeRegionData:
    nq = TWO_LINK.nq
    x_goal = np.array(TWO_LINK.x_goal, dtype=float)
    u_goal = _gravity(x_goal[:nq])
    return TubeRegionData(
        x_min=np.concatenate([TWO_LINK.q_min, -np.full(nq, 4.0)]),
        x_max=np.concatenate([TWO_LINK.q_max, np.full(nq, 4.0)]),
        u_min=-np.full(nq, 150.0),
        u_max=np.full(nq, 150.0),
        x_goal=x_goal,
        u_goal=u_goal,
        x_start=np.zeros(2 * nq),
        u_start=_gravity(np.zeros(nq)),
        mass_matrix=np.eye(nq),
        horizon_time=1.0,
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"low": (0.0, "a"), "high": (1.0, 1.0)}, "GoalRegion.low must be"),
        ({"low": (0.0, math.nan), "high": (1.0, 1.0)}, "finite"),
        ({"low": (0.0,), "high": (1.0, 1.0)}, "same length"),
        ({"low": (0.0, 2.0), "high": (1.0, 1.0)}, "low must be <= high"),
        ({"low": (0.0, 0.0), "high": (1.0, 1.0), "start_low": (0.0, 0.0)}, "given together"),
        ({"low": (0.0, 0.0), "high": (1.0, 1.0), "travel": (-1.0, 0.0)}, "travel"),
        ({"low": (0.0, 0.0), "high": (1.0, 1.0), "samples": 0}, "samples"),
    ],
)
def test_a_bad_goal_region_is_refused_with_what_is_allowed(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GoalRegion(**kwargs)


def test_the_settings_take_a_goal_region_or_a_mapping_of_its_fields_and_refuse_anything_else() -> None:
    region = GoalRegion((-0.5, -0.5), (0.5, 0.5))
    assert (
        MPCSettings(feedback_goal_region={"low": [-0.5, -0.5], "high": [0.5, 0.5]}).feedback_goal_region
        == region
    )
    assert MPCSettings().feedback_goal_region is None
    with pytest.raises(TypeError, match="feedback_goal_region must be None, a GoalRegion"):
        MPCSettings(feedback_goal_region=[(-0.5, -0.5), (0.5, 0.5)])
    with pytest.raises(TypeError, match=r"unknown GoalRegion fields \['lo'\]"):
        MPCSettings(feedback_goal_region={"lo": (0.0,), "high": (1.0,)})


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=2))
def test_the_gravity_range_contains_the_gravity_torque_at_every_point_of_the_box(u: list[float]) -> None:
    g_lo, g_hi = _cached_range()
    q = LOW + np.array(u) * (HIGH - LOW)
    g = _gravity(q)
    assert np.all(g >= g_lo - 1e-9) and np.all(g <= g_hi + 1e-9)


_RANGE: list = []


def _cached_range() -> tuple[np.ndarray, np.ndarray]:
    if not _RANGE:
        _RANGE.append(gravity_range(TWO_LINK.model, LOW, HIGH, samples=64, seed=3))
    return _RANGE[0]


def test_the_ascent_finds_the_extremes_that_a_fine_grid_finds() -> None:
    g_lo, g_hi = _cached_range()
    grid = np.stack(np.meshgrid(np.linspace(-0.8, 0.8, 81), np.linspace(-0.8, 0.8, 81)), -1).reshape(-1, 2)
    g = np.array([_gravity(q) for q in grid])
    assert np.allclose(g_lo, g.min(axis=0), atol=1e-3 * np.ptp(g, axis=0).max())
    assert np.allclose(g_hi, g.max(axis=0), atol=1e-3 * np.ptp(g, axis=0).max())
    with pytest.raises(ValueError, match="low must be <= high"):
        gravity_range(TWO_LINK.model, HIGH, LOW)
    with pytest.raises(ValueError, match=r"finite \(2,\) corners"):
        gravity_range(TWO_LINK.model, LOW[:1], HIGH)


def test_the_single_goal_input_region_is_the_one_about_the_goal_input() -> None:
    data = _data()
    u_lo, u_hi = data.input_region(CHOICE)
    ref = input_region(data.u_min, data.u_max, data.input_fraction_for(CHOICE), data.u_goal)
    assert np.array_equal(u_lo, ref[0]) and np.array_equal(u_hi, ref[1])
    state, inputs = data.goal_margins(data.x_min, data.x_max, u_lo, u_hi)
    assert np.array_equal(state, np.minimum(data.x_goal - data.x_min, data.x_max - data.x_goal))
    assert np.array_equal(inputs, np.minimum(data.u_goal - u_lo, u_hi - data.u_goal))


def test_the_goal_set_regions_cover_the_goal_box_and_its_gravity_range_with_the_margins() -> None:
    region = GoalRegion(tuple(LOW), tuple(HIGH), travel=(0.8, 0.8), samples=64)
    data = goal_set_data(_data(), region, TWO_LINK)
    g_lo, g_hi = data.gravity_low, data.gravity_high
    assert np.all(g_lo <= data.u_goal) and np.all(data.u_goal <= g_hi)
    x_lo, x_hi = data.state_region(CHOICE)
    assert np.allclose(x_lo[:2], np.maximum(data.x_min[:2], np.minimum(LOW, data.x_goal[:2]) - 0.5))
    assert np.allclose(x_hi[:2], np.minimum(data.x_max[:2], np.maximum(HIGH, data.x_goal[:2]) + 0.5))
    # the velocity region lets a joint travel 0.8 rad within the horizon (1 s), TRAVEL_FACTOR times over,
    # in the box the tube leaves (at most max_tightening = 0.5 of it)
    assert np.all(x_hi[2:] >= np.minimum(data.x_max[2:], 1.25 * 0.8 / 0.5) - 1e-12)
    u_lo, u_hi = data.input_region(CHOICE)
    room = CHOICE.acceleration / np.diag(np.linalg.inv(data.mass_matrix))
    assert np.allclose(u_lo, np.maximum(data.u_min, g_lo - room))
    assert np.allclose(u_hi, np.minimum(data.u_max, g_hi + room))
    state, inputs = data.goal_margins(x_lo, x_hi, u_lo, u_hi)
    assert np.allclose(inputs, np.minimum(g_lo - u_lo, u_hi - g_hi))
    assert np.allclose(state[:2], np.minimum(data.goal_low - x_lo[:2], x_hi[:2] - data.goal_high))
    with pytest.raises(ValueError, match="has 3 joints, the robot 2"):
        goal_set_data(_data(), GoalRegion((0.0,) * 3, (0.1,) * 3), TWO_LINK)
    with pytest.raises(ValueError, match="leaves the position limits"):
        goal_set_data(_data(), GoalRegion((-100.0, 0.0), (0.0, 0.1)), TWO_LINK)
    with pytest.raises(ValueError, match="outside the input limits"):
        weak = TubeRegionData(**{**_data().__dict__, "u_min": -np.ones(2), "u_max": np.ones(2)})
        goal_set_data(weak, region, TWO_LINK)


def test_a_tracking_sampler_has_no_goal_region() -> None:
    with pytest.raises(ValueError, match="goals at rest"):
        goal_region(TaskSampler(TWO_LINK, "track"))
    region = goal_region(TaskSampler(TWO_LINK, reach=0.3))
    assert region.travel == (0.3, 0.3)


def test_a_reach_trigger_env_with_the_goal_set_tube_solves_from_sampled_starts_and_goals() -> None:
    from etmpc_gym.envs.reach import ReachEnv
    from etmpc_gym.errors import GuaranteeWarning
    from etmpc_gym.trigger.reach import ReachTriggerEnv

    task = ReachEnv("two_link", disturbance="uniform", disturbance_bound=0.01, goal_period=0.5, reach=0.3)
    s = MPCSettings(
        tightening="feedback",
        horizon=8,
        disturbance_bound=0.01,
        feedback_goal_region=goal_region(task.sampler),
        constants_samples=200,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = ReachTriggerEnv(env=task, mpc_settings=s)
    guard = goal_guard(env.mpc)
    assert guard is not None
    anc = env.mpc.ancillary
    # U_R covers every goal's gravity torque: the design goal's alone would leave some out
    assert np.all(anc.u_lo < _cached_range()[0]) and np.all(_cached_range()[1] < anc.u_hi)
    task.sampler.set_admissible(guard)
    failed = switches = 0
    for seed in range(3):
        env.reset(seed=seed)
        assert guard(task.task.goal) and guard(task.task.start)
        for _ in range(15):
            _, _, terminated, truncated, info = env.step(1)
            failed += bool(info["solve_failed"])
            switches += bool(info["goal_switched"])
            assert info["constraint_violation"] == 0
            assert not (terminated or truncated)
    assert failed == 0 and switches >= 3
    assert goal_guard(object()) is None
