"""Whether a goal or a tracked reference lies where the feedback tube's guarantee holds: the guards.

`goal_guard(mpc)` is the check a reaching task's sampler applies (`TaskSampler.set_admissible`): a goal's
position in `X_R` shrunk by the tube's largest state radius, its gravity torque in `U_R` shrunk by the
largest input radius. `reference_guard(mpc)` (`ReferenceGuard`) is the same for a whole tracked reference
(its states over all time, its torques over `CHECK_SECONDS`), applied by the tracking sampler and to every
reference window the environment solves for. Both are `None` for an NMPC without a feedback tube.
(`etmpc_gym.mpc.tube_goal_set` designs the regions they check against, and re-exports them.)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from etmpc_gym.mpc.tube_gravity import _gravity_function

__all__ = ["CHECK_SECONDS", "ReferenceGuard", "goal_guard", "reference_guard"]


def goal_guard(mpc: Any) -> Callable[[np.ndarray], bool] | None:
    """The check of a goal configuration `q` against the guarantee of `mpc`'s feedback tube (or `None`).

    True where `q` lies in `X_R`'s positions shrunk by the tube's largest state radius and `g(q)` in `U_R`
    shrunk by its largest input radius (the OCP's last-step bounds, which the plan's end must meet).
    `None` for an NMPC without a feedback tube.
    """
    if getattr(mpc, "tightening_used", None) != "feedback" or mpc.ancillary is None:
        return None
    anc, nq = mpc.ancillary, mpc.robot.nq
    state_r = np.max(np.asarray(mpc.state_radii), axis=0)[:nq]
    input_r = np.max(np.asarray(mpc.input_radii), axis=0)
    q_lo, q_hi = anc.x_lo[:nq] + state_r, anc.x_hi[:nq] - state_r
    u_lo, u_hi = anc.u_lo + input_r, anc.u_hi - input_r
    gravity, _ = _gravity_function(mpc.robot.model)

    def admissible(q: np.ndarray) -> bool:
        q = np.asarray(q, dtype=float)[:nq]
        if not (np.all(q > q_lo) and np.all(q < q_hi)):
            return False
        g = gravity(q)
        return bool(np.all(g > u_lo) and np.all(g < u_hi))

    return admissible


#: Seconds of a tracked reference whose torques `ReferenceGuard` checks when the task is drawn (at the
#: NMPC's sampling instants; the environment checks every window it solves for besides).
CHECK_SECONDS = 30.0


class ReferenceGuard:
    """The check of tracked references against the guarantee of an NMPC's feedback tube (`reference_guard`).

    A reference is covered where its states lie in `X_R` shrunk by the tube's largest state radius and its
    inputs in `U_R` shrunk by the largest input radius (the OCP's last-step bounds): the tube's fit bound
    was computed at such points, and a plan about them can stay inside the tightened regions.

    Args:
        x_lo: Lower corner of the covered states, `(nx,)`.
        x_hi: Its upper corner.
        u_lo: Lower corner of the covered inputs, `(nu,)`.
        u_hi: Its upper corner.
        robot: The robot (its model gives a reference's torques).
        dt: The NMPC's sampling time (s): the instants at which a task's torques are checked.
        duration: The seconds of a task's reference whose torques are checked (`CHECK_SECONDS`).
    """

    def __init__(
        self,
        x_lo: np.ndarray,
        x_hi: np.ndarray,
        u_lo: np.ndarray,
        u_hi: np.ndarray,
        robot: Any,
        dt: float,
        duration: float = CHECK_SECONDS,
    ) -> None:
        if not (math.isfinite(dt) and dt > 0 and math.isfinite(duration) and duration >= 0):
            raise ValueError(
                f"dt must be finite and > 0 and duration finite and >= 0, got {dt!r}, {duration!r}"
            )
        self.x_lo, self.x_hi = np.asarray(x_lo, dtype=float), np.asarray(x_hi, dtype=float)
        self.u_lo, self.u_hi = np.asarray(u_lo, dtype=float), np.asarray(u_hi, dtype=float)
        self.robot, self.dt, self.duration = robot, float(dt), float(duration)

    def covers(self, x_ref: np.ndarray, u_ref: np.ndarray) -> bool:
        """Whether every state `(n, nx)` and input `(m, nu)` of a reference lies in the covered boxes."""
        x, u = np.atleast_2d(x_ref), np.atleast_2d(u_ref)
        inside_x = np.all(x > self.x_lo) and np.all(x < self.x_hi)
        return bool(inside_x and np.all(u > self.u_lo) and np.all(u < self.u_hi))

    def __call__(self, task: Any) -> bool:
        """Whether a tracking `etmpc_gym.tasks.Task` is covered.

        Its positions and velocities over all time (the sums of its amplitudes, and of its amplitudes
        times its angular frequencies, about its centre), and its torques at the NMPC's sampling
        instants over `duration` seconds.
        """
        nq = self.robot.nq
        amplitude = np.sum(np.abs(task.amplitudes), axis=0)
        speed = np.sum(np.abs(task.amplitudes * 2 * math.pi * task.frequencies), axis=0)
        centre = np.asarray(task.goal, dtype=float)[:nq]
        if not (
            np.all(centre - amplitude > self.x_lo[:nq])
            and np.all(centre + amplitude < self.x_hi[:nq])
            and np.all(-speed > self.x_lo[nq:])
            and np.all(speed < self.x_hi[nq:])
        ):
            return False
        times = self.dt * np.arange(math.floor(self.duration / self.dt) + 1)
        _, u = task.reference(self.robot, times)
        return bool(np.all(u > self.u_lo) and np.all(u < self.u_hi))


def reference_guard(mpc: Any, duration: float = CHECK_SECONDS) -> ReferenceGuard | None:
    """The check of tracked references against `mpc`'s feedback tube (`ReferenceGuard`), or `None`.

    `None` for an NMPC without a feedback tube (e.g. where `tightening="auto"` fell back).
    """
    if getattr(mpc, "tightening_used", None) != "feedback" or mpc.ancillary is None:
        return None
    anc = mpc.ancillary
    state_r = np.max(np.asarray(mpc.state_radii), axis=0)
    input_r = np.max(np.asarray(mpc.input_radii), axis=0)
    return ReferenceGuard(
        anc.x_lo + state_r,
        anc.x_hi - state_r,
        anc.u_lo + input_r,
        anc.u_hi - input_r,
        mpc.robot,
        mpc.settings.dt,
        duration,
    )
