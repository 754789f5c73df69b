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
