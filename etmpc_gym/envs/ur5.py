"""Universal Robots UR5."""

from __future__ import annotations

from typing import Any

from etmpc_gym.envs.manipulator import ManipulatorEnv

__all__ = ["UR5Env"]


class UR5Env(ManipulatorEnv):
    """UR5, 6 revolute joints (`etmpc_gym/UR5-v0`).

    ## Description
    Robot `"ur5"`: `example-robot-data`'s `ur_description/urdf/ur5_robot.urdf` with its own limits
    (`|q| <= 2 pi` except the elbow `|q3| <= pi`, `|v| <= 3.15-3.2` rad/s, `|tau| <= [150, 150, 150, 28,
    28, 28]` N·m). Start `q = [0, -pi/2, pi/2, -pi/2, -pi/2, 0]`, goal
    `q = [0.6, -1.2, 1.2, -1.6, -pi/2, 0.4]`, both at rest: a reach of about 0.6 rad on the big joints
    against gravity.

    State `[q (6), v (6)]`, action 6 torques; everything else (spaces, dynamics, disturbances, reward,
    termination, arguments) as in `ManipulatorEnv`, whose docstring is the full spec.

    ## Version History
    - v0: initial release.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("ur5", **kwargs)
