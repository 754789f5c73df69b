"""What a trigger environment applies on a step that does not take a fresh plan's first input (a hold).

`HoldPolicy` answers the environment's one question, "what do I apply now?", for the three cases that
are not a fresh solve:

- a hold that follows the stored plan: its input `u*_m`, open loop (`hold="open_loop"`, the paper's),
  or with the feedback on the deviation from the plan's prediction, `clip(u*_m + K_m (x - xhat_m))`
  (`hold="feedback"`, or always with the feedback tube, whose ancillary gains the plan carries);
- no plan at all (a failed solve with nothing left to hold): `h(x)` where it does not saturate, else the
  brake of `etmpc_gym.mpc.brake`;
- the references and gains of the same law for the certified cost check's candidate
  (`etmpc_gym.trigger.cost_check.CandidateInputs`, laid out once per plan): the rest of the plan, then
  the local controller.

The dual-mode hold inside `Phi` is `mpc.local_control(x)`; the environment decides when it applies, and
`phi_invariance_bound` says up to which disturbance bound `Phi` stays robustly invariant under it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etmpc_gym.mpc.brake import BrakeLaw
from etmpc_gym.mpc.local_control import clipped_feedback, invariance_bound
from etmpc_gym.trigger.cost_check import CandidateInputs

__all__ = ["HOLD_MODES", "HoldPolicy", "phi_invariance_bound"]

#: Hold laws of the trigger environments: the plan open loop (the paper's (6)), or with the feedback on
#: the deviation from its prediction.
HOLD_MODES = ("open_loop", "feedback")


class HoldPolicy:
    """The hold law of a trigger environment and its fallback without a plan.

    Args:
        mpc: The environment's `RobustNMPC` (its terminal ingredients, its tube if any).
        robot: The robot (torque limits, the brake's model).
        dt: Control period (s).
        mode: One of `HOLD_MODES`.

    Attributes:
        feedback: Whether held inputs get the feedback on `x - xhat` (feedback hold, or the tube).
        brake: The fallback far from the goal.
    """

    def __init__(self, mpc: Any, robot: Any, dt: float, mode: str) -> None:
        if mode not in HOLD_MODES:
            raise ValueError(f"hold must be one of {HOLD_MODES}, got {mode!r}")
        self.mpc, self.robot, self.mode = mpc, robot, mode
        self.feedback = mode == "feedback" or mpc.ancillary is not None
        self.brake = BrakeLaw(robot, dt)
        n, nu, nx = mpc.settings.horizon, robot.nu, robot.nx
        # `candidate`'s layout, and the plan and the reference (goal, input, gain) it holds: the arrays.
        self._candidate_inputs = CandidateInputs(n, nu, nx)
        self._candidate_plan: tuple = ()
        self._candidate_reference: tuple = (None, None, None)

    def held(
        self, x: np.ndarray, u_plan: np.ndarray, xhat: np.ndarray, gains: np.ndarray
    ) -> tuple[np.ndarray, str]:
        """The held input at plan index `m`: `u*_m` (`"plan"`) or with the feedback (`"feedback"`)."""
        if not self.feedback:
            return u_plan, "plan"
        return clipped_feedback(x, xhat, u_plan, gains, self.robot.u_min, self.robot.u_max), "feedback"

    def without_plan(self, x: np.ndarray, in_phi: bool) -> np.ndarray:
        """No plan: `h(x)` clipped where it does not saturate (always inside `Phi`), else the brake.

        Inside `Phi` `h(x)` is in U by design; outside, while it stays in U it still pulls towards the
        goal. Where it would saturate (far from the goal it asks for many times the torque limits, and
        clipped it can fling the arm into its limits) it brakes instead.
        """
        u = self.mpc.terminal.h(x)
        if in_phi or (np.all(u >= self.robot.u_min) and np.all(u <= self.robot.u_max)):
            return self.mpc.local_control(x)
        return self.brake(x)

    def candidate(
        self,
        plan: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
        m: int,
        x_goal: np.ndarray,
        u_goal: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`CandidateCheck.decide`'s references and gains from plan index `m` (`None`: the local controller).

        `x_goal`, `u_goal`: the local controller's reference, one point or one per step (tracking); its
        gain is that of the NMPC's terminal ingredients now (`mpc.terminal.K`). The plan and the
        reference are laid out again only when other arrays come (`CandidateInputs`: the plan's inputs,
        prediction and gains, the reference's arrays, compared by identity); a step otherwise takes three
        slices. An array changed in place must therefore be passed as a new one.

        Returns:
            `U_ref`, `X_ref` and `K`, flat: views, valid until the next call (read them, do not write).
        """
        inputs = self._candidate_inputs
        # The local controller of the NMPC's terminal ingredients as they are now: a parametric NMPC
        # has those of the current goal or reference point (`set_goal`, `set_reference`).
        gain = self.mpc.terminal.K
        if not _same(self._candidate_reference, (x_goal, u_goal, gain)):
            n, nu, nx = inputs.horizon, inputs.nu, inputs.nx
            inputs.set_reference(u_goal, x_goal, np.broadcast_to(gain, (n, nu, nx)))
            self._candidate_reference = (x_goal, u_goal, gain)
        if plan is None:
            return inputs.window(self.mpc.settings.horizon)
        if not _same(self._candidate_plan, plan):
            inputs.set_plan(plan)
            # The key keeps the arrays alive, so that no other array can take one of their identities.
            self._candidate_plan = tuple(plan)
        return inputs.window(m)


def _same(old: tuple, new: tuple) -> bool:
    """Whether two keys hold the same objects (identity, not equality: no array is compared)."""
    return len(old) == len(new) and all(a is b for a, b in zip(old, new))


def phi_invariance_bound(mpc: Any, disturbance_target: str, continuous: bool) -> float:
    """`invariance_bound` of an NMPC's terminal region for a disturbance on `disturbance_target`.

    The disturbance enters the velocities (`"velocity"`) or the whole state (`"state"`, and always in
    continuous time, where `w(t)` moves the whole state over a period). In continuous time the bound is
    on `sup ||w(t)||`: the discrete bound divided by the state's largest move over one period per unit
    disturbance, `gamma(dt, 1)`.
    """
    terminal, nx, nv = mpc.terminal, mpc.robot.nx, mpc.robot.nv
    disturbed = np.arange(nx) if disturbance_target == "state" or continuous else np.arange(nv, nx)
    bound = invariance_bound(terminal.P, terminal.alpha, terminal.alpha_v, disturbed)
    if continuous:
        per_step = mpc.constants.gamma(mpc.settings.dt, 1.0)
        bound = bound / per_step if per_step > 0 else math.inf
    return float(bound)
