from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from etmpc_gym.robot_catalog import example_robot_data_dir
from etmpc_gym.robots import Robot, load_robot


def test_two_link_is_the_paper_arm() -> None:
    robot = load_robot("two_link")
    assert isinstance(robot, Robot)
    assert robot.nq == robot.nv == 2 and robot.nx == 4 and robot.nu == 2
    assert robot.joint_names == ("shoulder_lift_joint", "elbow_joint")
    np.testing.assert_allclose(robot.x_start, [math.pi / 2, 0, 0, 0])
    np.testing.assert_allclose(robot.x_goal, 0.0)
    assert robot.urdf_path.endswith("ur5_robot.urdf")
    assert robot.defaulted_limits == ()
    # Planar: both joint axes are the world y axis.
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, np.array([0.3, -0.7]))
    for i in (1, 2):
        np.testing.assert_allclose(data.oMi[i].rotation[:, 1], [0, 1, 0], atol=1e-12)
    # The goal (arm horizontal) needs a holding torque; the start (hanging) almost none.
    assert np.all(np.abs(robot.u_goal) > 10)


def test_ur5_and_panda_use_urdf_limits() -> None:
    ur5 = load_robot("ur5")
    assert ur5.nv == 6 and ur5.defaulted_limits == ()
    np.testing.assert_allclose(ur5.tau_max, [150, 150, 150, 28, 28, 28])
    panda = load_robot("panda")
    assert panda.nv == 7  # fingers locked
    assert "panda_finger_joint1" not in panda.joint_names
    np.testing.assert_allclose(panda.tau_max, [87, 87, 87, 87, 12, 12, 12])
    for robot in (ur5, panda):
        assert np.all(robot.x_start >= robot.x_min) and np.all(robot.x_start <= robot.x_max)
        assert np.all(robot.x_goal >= robot.x_min) and np.all(robot.x_goal <= robot.x_max)


def test_box_sets() -> None:
    robot = load_robot("ur5")
    np.testing.assert_array_equal(robot.x_min, np.concatenate([robot.q_min, -robot.v_max]))
    np.testing.assert_array_equal(robot.u_max, robot.tau_max)
    np.testing.assert_array_equal(robot.u_min, -robot.tau_max)


def test_u_goal_holds_the_goal_still() -> None:
    robot = load_robot("ur5")
    data = robot.model.createData()
    q_goal = robot.x_goal[: robot.nq]
    ddq = pin.aba(robot.model, data, q_goal, np.zeros(robot.nv), robot.u_goal)
    np.testing.assert_allclose(ddq, 0.0, atol=1e-9)


def test_limits_are_read_only() -> None:
    robot = load_robot("two_link")
    with pytest.raises(ValueError):
        robot.tau_max[0] = 100.0
    with pytest.raises(ValueError):  # the input box is shared by every reader, so it is read-only too
        robot.u_min[0] = -100.0
    assert robot.u_min is robot.u_min and robot.u_max is robot.u_max


def test_urdf_path_loads() -> None:
    path = example_robot_data_dir() / "z1_description/urdf/z1.urdf"
    robot = load_robot(str(path), locked_joints=["jointGripper"])
    assert robot.name == "z1" and robot.nv == 6


@pytest.mark.parametrize(("name", "joint"), [("double_pendulum_continuous", "joint1"), ("kinova", "joint_1")])
def test_unsupported_joint_is_named(name: str, joint: str) -> None:
    with pytest.raises(ValueError, match=rf"joint '[^']*{joint}' is a JointModelRUB.*nq=2, nv=1"):
        load_robot(name)


def test_locking_an_unknown_joint() -> None:
    with pytest.raises(ValueError, match="cannot lock joint 'finger'"):
        load_robot("ur5", locked_joints=["finger"])


def test_overrides() -> None:
    robot = load_robot(
        "two_link", effort_limit=3.0, velocity_limit=[4.0, 6.0], start=[0.1, 0.2], goal=[0, 0, 0, 0]
    )
    np.testing.assert_allclose(robot.tau_max, 3.0)
    np.testing.assert_allclose(robot.v_max, [4.0, 6.0])
    np.testing.assert_allclose(robot.x_start, [0.1, 0.2, 0.0, 0.0])
    with pytest.raises(ValueError, match="start must have 2 .* or 4"):
        load_robot("two_link", start=[0.1, 0.2, 0.3])


def test_locking_other_joints_drops_the_robot_start() -> None:
    robot = load_robot("ur5", locked_joints=["wrist_3_joint"])
    assert robot.nv == 5 and robot.x_start.shape == (10,)


def test_generic_start_and_goal_are_inside_the_box() -> None:
    robot = load_robot("xarm7")
    assert np.all(robot.x_start >= robot.x_min) and np.all(robot.x_start <= robot.x_max)
    assert not np.allclose(robot.x_start, robot.x_goal)
