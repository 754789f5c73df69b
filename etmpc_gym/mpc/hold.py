"""What a trigger environment applies on a hold, and where dual mode's terminal region stays invariant.

A *hold* keeps using the last plan instead of solving again. Every hold law here is an affine feedback
around a reference, clipped into the input box `U`:

    u = clip(u_ref_l + K_l (x - x_ref_l), u_min, u_max),

- `"open_loop"` (the paper's (6)): `u_ref = u*`, `K = 0`: the stored plan, open loop;
- `"feedback"`: `u_ref = u*`, `x_ref = xhat` (the plan's nominal prediction), `K_l` the time-varying LQR
  gains of the plan's linearisation (`etmpc_gym.mpc.bounds`): an ancillary feedback that keeps the state
  near the plan. `xhat` and `e = ||x - xhat||` keep their meaning: the plan's nominal prediction and the
  deviation from it (which the feedback now shrinks instead of letting it grow open loop);
- the local controller `h(x) = K (x - x_g) + u_g` of the terminal ingredients (`u_ref = u_g`,
  `x_ref = x_g`), applied after the plan in the candidate of the proofs and, in *dual mode*, on every hold
  inside `Phi = {V <= alpha}`.

`clipped_feedback` is that law in numpy, the one place where an input is clipped into `U` (the trigger
environments' feedback hold, `RobustNMPC.local_control`); the certified cost check
(`etmpc_gym.mpc.candidate.CandidateCheck`, importable from here too) writes the same law in CasADi.
`invariance_bound` and `phi_invariance_bound` give the disturbance bound under which dual mode's `Phi`
stays robustly invariant under `h`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

# The cost check lived here first: its names stay importable from this module.
from etmpc_gym.mpc.candidate import CandidateCheck, CandidateInputs, CandidateResult, candidate_references

__all__ = [
    "HOLD_MODES",
    "CandidateCheck",
    "CandidateInputs",
    "CandidateResult",
    "candidate_references",
    "clipped_feedback",
    "invariance_bound",
    "phi_invariance_bound",
]

#: Hold laws of the trigger environments.
HOLD_MODES = ("open_loop", "feedback")


def clipped_feedback(
    x: np.ndarray,
    x_ref: np.ndarray,
    u_ref: np.ndarray,
    K: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
) -> np.ndarray:
    """The hold law `clip(u_ref + K (x - x_ref), u_min, u_max)` for a state `(nx,)` or a batch `(n, nx)`.

    With `(x_ref, u_ref, K)` the terminal ingredients' `(x_g, u_g, K)` it is the local controller `h(x)`
    clipped into `U`; with a plan's `(xhat_l, u*_l, K_l)` the feedback hold.
    """
    dx = np.asarray(x, dtype=float) - x_ref
    # `np.minimum(np.maximum(...))` is `np.clip` (NaN included) without its per-call dispatch cost.
    return np.minimum(np.maximum(dx @ np.asarray(K).T + u_ref, u_min), u_max)


def invariance_bound(P: np.ndarray, alpha: float, alpha_v: float, disturbed: np.ndarray) -> float:
    """The disturbance bound under which `Phi = {V <= alpha}` is robustly invariant under `h`.

    For `x` in `Phi`, `V(F(x, h(x))) <= alpha_v` (the terminal ingredients' property), and `sqrt(V)` is a
    norm (the `P`-norm of `x - x_g`), so `sqrt(V(F + E w)) <= sqrt(alpha_v) + ||E w||_P` with
    `||E w||_P <= sqrt(lambda_max(E' P E)) ||w||`. The next state stays in `Phi` whenever

        gamma_d <= (sqrt(alpha) - sqrt(alpha_v)) / sqrt(lambda_max(E' P E)),

    with `E` the columns of the state the disturbance acts on (`disturbed`, indices). This is never smaller
    than the Lipschitz bound `(alpha - alpha_v) / L_V`, `L_V = 2 sqrt(alpha lambda_max(P))`.

    Args:
        P: Terminal weight `(nx, nx)`.
        alpha: Level of `Phi`.
        alpha_v: Level of the terminal set (`V(F(x, h(x))) <= alpha_v` on `Phi`).
        disturbed: Indices of the state components the disturbance enters.

    Returns:
        The bound (>= 0).
    """
    idx = np.asarray(disturbed, dtype=int)
    block = np.asarray(P)[np.ix_(idx, idx)]
    scale = math.sqrt(float(np.linalg.eigvalsh(block).max()))
    return max(math.sqrt(alpha) - math.sqrt(alpha_v), 0.0) / scale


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
