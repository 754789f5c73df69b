"""Tests for the robots known by name (`etmpc_gym.robot_catalog`)."""

from __future__ import annotations

import pytest

from etmpc_gym.robot_catalog import ROBOT_NAMES, ROBOTS, example_robot_data_dir
from etmpc_gym.robots import load_robot


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_every_known_name_points_at_an_installed_urdf(name: str) -> None:
    assert (example_robot_data_dir() / ROBOTS[name].urdf).is_file()


def test_unknown_robot_lists_known_names() -> None:
    with pytest.raises(ValueError, match="unknown robot 'nope'") as err:
        load_robot("nope")
    for name in ("two_link", "ur5", "panda"):
        assert name in str(err.value)


def test_missing_urdf_file() -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_robot("/no/such/robot.urdf")
