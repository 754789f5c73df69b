"""The local controller `h(x)` as an input law, and where dual mode's terminal region stays invariant.

Every input law that does not come straight from a fresh plan is an affine feedback around a reference,
clipped into the input box `U`:

    u = clip(u_ref_l + K_l (x - x_ref_l), u_min, u_max).

With the terminal ingredients' `(x_g, u_g, K)` it is the local controller `h(x)` (`RobustNMPC.local_control`);
with a plan's prediction, inputs and gains it is the feedback hold of the trigger environments
(`etmpc_gym.trigger.hold`). `clipped_feedback` is that law in numpy, the one place where such an input is
clipped into `U` (the certified cost check, `etmpc_gym.trigger.cost_check`, writes the same law in CasADi).
`invariance_bound` gives the disturbance bound under which `Phi = {V <= alpha}` stays robustly invariant
under `h`.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["clipped_feedback", "invariance_bound"]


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
