"""Is a candidate admissible for the OCP? Its inputs against the OCP's own tightened input boxes.

A candidate that the trigger rules compare with a fresh solve (the rest of the held plan under its hold
law) is only a certificate of recursive feasibility when it is feasible for the OCP. Clipping its inputs
into `U` before costing it hides a candidate that is not: with the feedback tube the OCP's inputs at step
`j` lie in `U_R` shrunk by the tube's input radius `s r_j`, a strict subset of `U`. These pure functions
say how far a candidate's inputs are from those boxes (`RobustDesign.tightened_inputs` gives them).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["input_checks", "input_excess", "inputs_admissible"]


def input_excess(u: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Per step, the largest excess of the inputs over their boxes: `max_i max(lower - u, u - upper)`.

    Args:
        u: The candidate's inputs, `(n, nu)` (`n` at most the boxes' steps; step `j` of the candidate is
            checked against box `j`).
        lower: Lower corners of the boxes, `(N, nu)`, or one box `(nu,)` for every step.
        upper: Upper corners, the shape of `lower`.

    Returns:
        `(n,)`: `<= 0` where step `j`'s input is inside its box (the distance to the nearest face,
        negated), `> 0` by how much it leaves it.

    Raises:
        ValueError: Shapes that do not fit, more candidate steps than boxes, or values that are not finite.
    """
    u = np.atleast_2d(np.asarray(u, dtype=float))
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    if lower.shape != upper.shape:
        raise ValueError(f"lower and upper must have one shape, got {lower.shape} and {upper.shape}")
    if lower.ndim == 1:
        lower, upper = np.broadcast_to(lower, u.shape), np.broadcast_to(upper, u.shape)
    if lower.ndim != 2 or lower.shape[1] != u.shape[1]:
        raise ValueError(f"the boxes must be (N, nu) or (nu,) with nu = {u.shape[1]}, got {lower.shape}")
    n = u.shape[0]
    if n > lower.shape[0]:
        raise ValueError(f"u has {n} steps, more than the {lower.shape[0]} boxes")
    if not (np.all(np.isfinite(u)) and np.all(~np.isnan(lower)) and np.all(~np.isnan(upper))):
        raise ValueError("u must be finite and the boxes must not be NaN")
    return np.max(np.maximum(lower[:n] - u, u - upper[:n]), axis=1)


def inputs_admissible(u: np.ndarray, lower: np.ndarray, upper: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether every input of the candidate lies in its step's box, up to `tol` (`input_excess <= tol`)."""
    if not (tol >= 0):
        raise ValueError(f"tol must be >= 0, got {tol!r}")
    return bool(np.all(input_excess(u, lower, upper) <= tol))


def input_checks(U: ca.MX | ca.SX | ca.DM, lower: np.ndarray, upper: np.ndarray, tol: float = 1e-9):
    """The same test inside a CasADi graph: 0/1 per input of `U (nu, n)`, 1 where inside its box.

    For a compiled candidate check (its verdict the minimum of such comparisons): step `j`, column `j`
    of `U`, is compared with row `j` of `lower`, `upper` `(N, nu)` widened by `tol`. A NaN compares 0.

    Raises:
        ValueError: Shapes that do not fit or a negative `tol`.
    """
    lower, upper = np.atleast_2d(np.asarray(lower, float)), np.atleast_2d(np.asarray(upper, float))
    nu, n = U.shape
    if lower.shape != upper.shape or lower.shape[1] != nu or lower.shape[0] < n:
        raise ValueError(f"the boxes must be (N >= {n}, {nu}), got {lower.shape} and {upper.shape}")
    if not (tol >= 0):
        raise ValueError(f"tol must be >= 0, got {tol!r}")
    return ca.vertcat(
        ca.vec(ca.DM(lower[:n].T - tol) <= U),
        ca.vec(ca.DM(upper[:n].T + tol) >= U),
    )
