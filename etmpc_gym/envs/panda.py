"""Franka Emika Panda, arm joints only."""

from __future__ import annotations

from typing import Any

from etmpc_gym.envs.manipulator import ManipulatorEnv

__all__ = ["PandaEnv"]


class PandaEnv(ManipulatorEnv):
    """Franka Panda, the 7 arm joints with the two finger joints locked (`etmpc_gym/Panda-v0`).

    ## Description
    Robot `"panda"`: `example-robot-data`'s `panda_description/urdf/panda.urdf`, fingers locked closed with
    `pin.buildReducedModel`, with the URDF's limits (`|tau| <= [87 x4, 12 x3]` N·m, `|v| <= 2.175-2.61`
    rad/s, the joint ranges of the datasheet). Start `q = [0, -0.3, 0, -2.2, 0, 2.0, pi/4]`, goal
    `q = [0.4, -pi/4, 0.2, -3 pi/4, 0, pi/2, pi/4]` (near the usual "ready" pose), both at rest.

    State `[q (7), v (7)]`, action 7 torques; everything else (spaces, dynamics, disturbances, reward,
    termination, arguments) as in `ManipulatorEnv`, whose docstring is the full spec.

    ## Version History
    - v0: initial release.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("panda", **kwargs)
