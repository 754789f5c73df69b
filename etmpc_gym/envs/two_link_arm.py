"""The paper's example: a 2-link planar arm in the vertical plane (the UR5's shoulder and elbow)."""

from __future__ import annotations

from typing import Any

from etmpc_gym.envs.manipulator import ManipulatorEnv

__all__ = ["TwoLinkArmEnv"]


class TwoLinkArmEnv(ManipulatorEnv):
    """The 2-link planar manipulator of Eqtami et al., Section V (`etmpc_gym/TwoLinkArm-v0`).

    ## Description
    Robot `"two_link"`: the shoulder-lift and elbow joints of `example-robot-data`'s
    `ur_description/urdf/ur5_robot.urdf`, the other four joints locked at 0 with `pin.buildReducedModel`.
    Both joints turn about the world y axis, so this is a genuine 2-link planar arm in the vertical x-z
    plane under gravity: an upper arm of 0.425 m and 8.4 kg, a forearm (with the locked wrist) of about
    0.39 m and 4.9 kg, no friction, i.e. the paper's model (25) `B(q) qdd + C(q, qd) qd + g(q) = tau`.
    It keeps the URDF's own limits: `|q1| <= 2 pi`, `|q2| <= pi`, `|v| <= 3.15` rad/s,
    `|tau| <= 150` N·m. `q = 0` is the arm stretched out horizontally, `q = [pi/2, 0]` the arm hanging
    straight down, so the paper's start `[pi/2, 0, 0, 0]` is the arm at rest and its goal `x_desired = 0`
    is lifting it to the horizontal and holding it there against gravity (input reference
    `u_g = g(0) = [-59.2, -15.7]` N·m).

    Why not the two planar 2-link robots of `example-robot-data`: `double_pendulum` has 0.1 m links of
    0.3 kg whose reduced inertia (3.4e-4 kg m^2) against its torque makes the default `dt = 0.05` s
    meaningless (one RK4 step from the start is off by about 1 in `x` against a fine reference), and
    `asr_twodof` moves in the horizontal plane (`g(q) = 0`) with 30 N·m actuators on 0.55 kg links. Both
    stay available through `etmpc_gym/Manipulator-v0` (`robot="double_pendulum"`, `"asr_twodof"`).

    Everything else (spaces, dynamics, disturbances, reward, termination, arguments) is as in
    `ManipulatorEnv`, whose docstring is the full spec: state `[q1, q2, qd1, qd2]`, action
    `[tau1, tau2]`, `dt = 0.05` s, episodes of 200 steps.

    ## Version History
    - v0: initial release.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("two_link", **kwargs)
