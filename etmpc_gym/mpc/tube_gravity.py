"""The range of the gravity torques over a box of joint positions (the inputs of a goal set's tube).

`gravity_range` estimates `[g_lo, g_hi]` over the box: the extremes of dense seeded samples of it (its
corners included up to `CORNER_MAX_NQ` joints), each joint's extremes then raised by a projected-gradient
ascent (pinocchio's analytical `dg/dq`, `ASCENT_STEPS` steps from the `ASCENT_STARTS` best points). It is
an estimate, not an enclosure: `etmpc_gym.mpc.tube_goal_set.goal_guard` rejects the goals it misses.
`_gravity_function` gives the gravity torque and its Jacobian of a Pinocchio model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["ASCENT_STARTS", "ASCENT_STEPS", "CORNER_MAX_NQ", "gravity_range"]


#: Up to this many joints the box's `2^nq` corners are evaluated besides the samples.
CORNER_MAX_NQ = 10
#: Projected-gradient steps of each joint's ascent of its gravity torque, and the starts it takes.
ASCENT_STEPS = 40
ASCENT_STARTS = 3


def _gravity_function(
    model: Any,
) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    import pinocchio as pin

    data = model.createData()

    def gravity(q: np.ndarray) -> np.ndarray:
        return np.array(pin.computeGeneralizedGravity(model, data, q), dtype=float)

    def jacobian(q: np.ndarray) -> np.ndarray:
        return np.array(pin.computeGeneralizedGravityDerivatives(model, data, q), dtype=float)

    return gravity, jacobian


def gravity_range(
    model: Any, low: np.ndarray, high: np.ndarray, *, samples: int = 512, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The range `[g_lo, g_hi]` of the gravity torques `g(q)` over the box `[low, high]` (an estimate).

    The extremes, per joint, of `samples` seeded uniform points, the box's centre and (up to
    `CORNER_MAX_NQ` joints) its corners, each then raised by a projected-gradient ascent of that joint's
    torque (`ASCENT_STEPS` steps with a halving step, from the `ASCENT_STARTS` best points). It is what a
    local search finds, not an enclosure (`etmpc_gym.mpc.tube_goal_set.goal_guard` rejects what it misses).

    Args:
        model: The Pinocchio model.
        low: Lower corner of the box, `(nq,)`.
        high: Upper corner.
        samples: Uniform samples (>= 1).
        seed: Their seed.

    Returns:
        `(g_lo, g_hi)`, each `(nq,)`.

    Raises:
        ValueError: If the corners have the wrong shape, are not finite or `low > high`.
    """
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    nq = model.nq
    if (
        low.shape != (nq,)
        or high.shape != (nq,)
        or not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)))
    ):
        raise ValueError(f"low and high must be finite ({nq},) corners, got shapes {low.shape}, {high.shape}")
    if np.any(low > high):
        raise ValueError(f"low must be <= high per joint, got {low}, {high}")
    gravity, jacobian = _gravity_function(model)
    rng = np.random.default_rng(seed)
    points = [rng.uniform(low, high, (int(samples), nq)), ((low + high) / 2)[None]]
    if nq <= CORNER_MAX_NQ:
        corners = np.array(np.meshgrid(*[(lo, hi) for lo, hi in zip(low, high, strict=True)], indexing="ij"))
        points.append(corners.reshape(nq, -1).T)
    q_all = np.concatenate(points)
    g_all = np.array([gravity(q) for q in q_all])
    g_lo, g_hi = g_all.min(axis=0), g_all.max(axis=0)
    width = high - low
    for joint in range(nq):
        for sign in (1.0, -1.0):
            order = np.argsort(-sign * g_all[:, joint])[:ASCENT_STARTS]
            for q in q_all[order]:
                value = sign * gravity(q)[joint]
                step = 0.25 * width
                for _ in range(ASCENT_STEPS):
                    grad = sign * jacobian(q)[joint]
                    scale = np.max(np.abs(grad) * width)
                    if scale <= 0 or np.max(step) <= 1e-9 * max(float(np.max(width)), 1.0):
                        break
                    trial = np.clip(q + step * grad * width / scale, low, high)
                    trial_value = sign * gravity(trial)[joint]
                    if trial_value > value:
                        q, value = trial, trial_value
                    else:
                        step = step / 2
                if sign > 0:
                    g_hi[joint] = max(g_hi[joint], value)
                else:
                    g_lo[joint] = min(g_lo[joint], -value)
    return g_lo, g_hi
