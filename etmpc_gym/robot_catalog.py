"""The robots `load_robot` knows by name: their URDFs inside `example-robot-data` and how to use them.

`ROBOTS` maps each name to a `RobotEntry` (the URDF's path inside the package's robots folder, the joints
to lock, and the paper's or a hand-picked start and goal where there is one); `resolve` turns a name or
the path of a URDF file into its entry, file and robot name.
"""

from __future__ import annotations

import importlib.metadata
import math
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ROBOTS", "ROBOT_NAMES", "RobotEntry", "example_robot_data_dir", "resolve"]


@dataclass(frozen=True)
class RobotEntry:
    """A known robot: its URDF inside example-robot-data and how to use it."""

    urdf: str
    locked_joints: tuple[str, ...] = ()
    start: tuple[float, ...] | None = None
    goal: tuple[float, ...] | None = None
    description: str = ""


_HALF_PI = math.pi / 2
#: The known robots, by name.
ROBOTS: dict[str, RobotEntry] = {
    "two_link": RobotEntry(
        "ur_description/urdf/ur5_robot.urdf",
        locked_joints=("shoulder_pan_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"),
        start=(_HALF_PI, 0.0, 0.0, 0.0),
        goal=(0.0, 0.0, 0.0, 0.0),
        description="the paper's 2-link planar arm: the UR5's shoulder-lift and elbow joints",
    ),
    "double_pendulum": RobotEntry("double_pendulum_description/urdf/double_pendulum.urdf"),
    "double_pendulum_simple": RobotEntry("double_pendulum_description/urdf/double_pendulum_simple.urdf"),
    "double_pendulum_continuous": RobotEntry(
        "double_pendulum_description/urdf/double_pendulum_continuous.urdf"
    ),
    "asr_twodof": RobotEntry("asr_twodof_description/urdf/TwoDofs.urdf"),
    "ur3": RobotEntry("ur_description/urdf/ur3_robot.urdf"),
    "ur3_limited": RobotEntry("ur_description/urdf/ur3_joint_limited_robot.urdf"),
    "ur5": RobotEntry(
        "ur_description/urdf/ur5_robot.urdf",
        start=(0.0, -_HALF_PI, _HALF_PI, -_HALF_PI, -_HALF_PI, 0.0) + (0.0,) * 6,
        goal=(0.6, -1.2, 1.2, -1.6, -_HALF_PI, 0.4) + (0.0,) * 6,
    ),
    "ur5_limited": RobotEntry("ur_description/urdf/ur5_joint_limited_robot.urdf"),
    "ur10": RobotEntry("ur_description/urdf/ur10_robot.urdf"),
    "ur10_limited": RobotEntry("ur_description/urdf/ur10_joint_limited_robot.urdf"),
    "panda": RobotEntry(
        "panda_description/urdf/panda.urdf",
        locked_joints=("panda_finger_joint1", "panda_finger_joint2"),
        start=(0.0, -0.3, 0.0, -2.2, 0.0, 2.0, math.pi / 4) + (0.0,) * 7,
        goal=(0.4, -math.pi / 4, 0.2, -3 * math.pi / 4, 0.0, _HALF_PI, math.pi / 4) + (0.0,) * 7,
    ),
    "z1": RobotEntry("z1_description/urdf/z1.urdf", locked_joints=("jointGripper",)),
    # so100 keeps its gripper joint: its URDF names a link and a joint "gripper", which
    # pin.buildReducedModel (pin 4.1) cannot disambiguate.
    "so100": RobotEntry("so_arm_description/urdf/so100.urdf"),
    "so101": RobotEntry("so_arm_description/urdf/so101.urdf", locked_joints=("gripper",)),
    "xarm7": RobotEntry("xarm_description/urdf/xarm7.urdf"),
    "kinova": RobotEntry("kinova_description/robots/kinova.urdf"),
    "finger_edu": RobotEntry("finger_edu_description/robots/finger_edu.urdf"),
    "talos_arm": RobotEntry("talos_data/robots/talos_left_arm.urdf"),
    "baxter": RobotEntry("baxter_description/urdf/baxter.urdf"),
}

#: Every robot name `load_robot` knows, sorted.
ROBOT_NAMES: tuple[str, ...] = tuple(sorted(ROBOTS))


def example_robot_data_dir() -> Path:
    """Return the folder holding the URDFs of the installed `example-robot-data` package.

    Raises:
        FileNotFoundError: If `example-robot-data` is not installed or its robots folder is missing.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise FileNotFoundError(
            "example-robot-data is not installed; install it with `pip install example-robot-data`"
        ) from err
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():
        raise FileNotFoundError(f"example-robot-data is installed but its robots folder {root} is missing")
    return root


def resolve(name_or_path: str | Path) -> tuple[RobotEntry, Path, str]:
    """The entry, URDF file and robot name of a known name or of a URDF path (an entry of its own).

    Raises:
        ValueError: If the name is unknown (the message lists the known names).
        FileNotFoundError: If a URDF path does not exist.
    """
    text = str(name_or_path)
    if text in ROBOTS:
        entry = ROBOTS[text]
        return entry, example_robot_data_dir() / entry.urdf, text
    if isinstance(name_or_path, Path) or text.lower().endswith(".urdf") or "/" in text:
        path = Path(text).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"URDF file {text!r} does not exist")
        return RobotEntry(str(path)), path, path.stem
    raise ValueError(
        f"unknown robot {text!r}: pass a URDF path or one of the example-robot-data names "
        f"{', '.join(ROBOT_NAMES)}"
    )
