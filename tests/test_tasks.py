"""The task distributions (`etmpc_gym.tasks`); the environments that use them: `tests/envs/test_reach.py`."""

from __future__ import annotations

import numpy as np
import pytest

from etmpc_gym.robots import load_robot
from etmpc_gym.tasks import TaskSampler


def test_an_empty_workspace_names_the_joints_and_the_remedy() -> None:
    # Baxter's gripper fingers move 2 cm: the default margin of 0.1 leaves them no room.
    robot = load_robot("baxter")
    with pytest.raises(ValueError, match=r"l_gripper_l_finger_joint.*margin=") as raised:
        TaskSampler(robot)
    assert "head_pan" not in str(raised.value)  # only the joints without room are named
    sampler = TaskSampler(robot, margin=0.005)
    task = sampler.sample(np.random.default_rng(0))
    q = task.start[: robot.nq]
    assert np.all(q >= robot.q_min + 0.005) and np.all(q <= robot.q_max - 0.005)
    with pytest.raises(ValueError, match=r"r_gripper_r_finger_joint.*tightening"):
        sampler.set_tightening(0.05)


def _tasks(sampler: TaskSampler, seed: int, n: int = 5) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        task = sampler.sample(rng)
        out += [task.start, task.goal, sampler.next_goal(rng, task.goal)]
    return out


def test_an_admissible_check_rejects_draws_deterministically_and_none_changes_nothing() -> None:
    robot = load_robot("two_link")
    plain = TaskSampler(robot)
    before = _tasks(plain, 7)
    plain.set_admissible(None)
    assert all(np.array_equal(a, b) for a, b in zip(before, _tasks(plain, 7), strict=True))
    guarded = TaskSampler(robot)
    guarded.set_admissible(lambda q: bool(q[0] > 0.2))
    first, second = _tasks(guarded, 7), _tasks(guarded, 7)
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))  # same seed, same tasks
    assert all(x[0] > 0.2 for x in first)  # every start and goal passes the check
    assert any(x[0] <= 0.2 for x in before)  # which the unchecked draws did not


def test_a_bad_or_impossible_admissible_check_raises_a_clear_error() -> None:
    robot = load_robot("two_link")
    sampler = TaskSampler(robot)
    with pytest.raises(TypeError, match="admissible must be None or a callable"):
        sampler.set_admissible(0.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="Task -> bool"):
        TaskSampler(robot, "track").set_admissible(1)  # type: ignore[arg-type]
    sampler.set_admissible(lambda q: False)
    with pytest.raises(ValueError, match=r"no admissible start in 1000 draws.*feedback_goal_region"):
        sampler.sample(np.random.default_rng(0))
    tracking = TaskSampler(robot, "track")
    tracking.set_admissible(lambda task: False)
    with pytest.raises(ValueError, match=r"no admissible trajectory in 1000 draws.*sweep_region"):
        tracking.sample(np.random.default_rng(0))


def test_a_tracking_check_sees_whole_trajectories_and_redraws_them_deterministically() -> None:
    robot = load_robot("two_link")
    plain = TaskSampler(robot, "track")
    before = [plain.sample(np.random.default_rng(s)) for s in range(8)]
    plain.set_admissible(lambda task: True)  # a check that accepts all draws the same tasks
    again = [plain.sample(np.random.default_rng(s)) for s in range(8)]
    assert all(np.array_equal(a.amplitudes, b.amplitudes) for a, b in zip(before, again, strict=True))
    guarded = TaskSampler(robot, "track")
    guarded.set_admissible(lambda task: bool(task.goal[0] > guarded.centre[0]))
    first = [guarded.sample(np.random.default_rng(s)) for s in range(8)]
    second = [guarded.sample(np.random.default_rng(s)) for s in range(8)]
    assert all(np.array_equal(a.phases, b.phases) for a, b in zip(first, second, strict=True))
    assert all(task.goal[0] > guarded.centre[0] for task in first)
    assert any(task.goal[0] <= plain.centre[0] for task in before)  # which the unchecked draws did not


@pytest.mark.parametrize("robot_name", ["two_link", "ur5"])
@pytest.mark.parametrize("options", [{}, {"spread": 0.05, "amplitude": 0.2}, {"frequency_range": (0.3, 0.9)}])
def test_every_reference_stays_in_the_samplers_sweep(robot_name: str, options: dict) -> None:
    robot = load_robot(robot_name)
    sampler = TaskSampler(robot, "track", **options)
    low, high, speed, acceleration = sampler.sweep()
    nq, dt = robot.nq, 0.01
    times = dt * np.arange(2000)
    for seed in range(6):
        task = sampler.sample(np.random.default_rng(seed))
        x, _ = task.reference(robot, times)
        q, v = x[:, :nq], x[:, nq:]
        assert np.all(q >= low - 1e-12) and np.all(q <= high + 1e-12)
        assert np.all(np.abs(v) <= speed + 1e-12)
        a = np.diff(v, axis=0) / dt  # the accelerations, to the difference quotient's error
        assert np.all(np.abs(a) <= acceleration * (1 + 1e-2) + 1e-9)
    # the bounds are reached: the sweep is no larger than the sampler's bounds make it
    w = 2 * np.pi * sampler.frequency_range[1]
    assert np.allclose(speed, sampler.amplitude * w) and np.allclose(acceleration, speed * w)
    centre_lo, centre_hi = sampler._centre_box(*sampler.workspace(0.0))
    assert np.allclose(low, centre_lo - sampler.amplitude) and np.allclose(
        high, centre_hi + sampler.amplitude
    )


def test_a_reaching_sampler_has_no_sweep() -> None:
    with pytest.raises(ValueError, match="task='track'"):
        TaskSampler(load_robot("two_link")).sweep()


def test_the_workspace_box_is_the_sampled_one() -> None:
    sampler = TaskSampler(load_robot("two_link"))
    low, high = sampler.workspace(0.0)
    assert np.array_equal(low, sampler.low) and np.array_equal(high, sampler.high)
    sampler.set_tightening(0.2)
    assert np.array_equal(sampler.workspace(0.2)[0], sampler.low)
