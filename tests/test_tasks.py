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
    with pytest.raises(ValueError, match="task='reach'"):
        TaskSampler(robot, "track").set_admissible(lambda q: True)
    sampler.set_admissible(lambda q: False)
    with pytest.raises(ValueError, match=r"no admissible start in 1000 draws.*feedback_goal_region"):
        sampler.sample(np.random.default_rng(0))


def test_the_workspace_box_is_the_sampled_one() -> None:
    sampler = TaskSampler(load_robot("two_link"))
    low, high = sampler.workspace(0.0)
    assert np.array_equal(low, sampler.low) and np.array_equal(high, sampler.high)
    sampler.set_tightening(0.2)
    assert np.array_equal(sampler.workspace(0.2)[0], sampler.low)
