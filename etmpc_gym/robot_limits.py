"""The joint limits of a robot, with the documented defaults for those a URDF leaves out.

Several `example-robot-data` files carry zero effort, velocity or position limits; each one that is missing
gets a default, with a note for `Robot.defaulted_limits`:

- position: `[-pi, pi]` rad for a revolute joint, `[-1, 1]` m for a prismatic one, where the URDF gives
  `lower >= upper` or a non-finite bound;
- velocity: 5 rad/s (revolute) or 1 m/s (prismatic) where the URDF gives `<= 0` or a non-finite value;
- effort: twice the largest gravity torque the joint has to hold anywhere in its position box (estimated
  with `pin.computeGeneralizedGravity` on 1024 seeded samples of the box), rounded up to 0.1 N·m,
  and at least 1 N·m. The arm can therefore always hold itself still with half its torque.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

__all__ = [
    "PRISMATIC",
    "REVOLUTE",
    "effort_limits",
    "is_revolute",
    "max_gravity_torque",
    "per_joint",
    "position_limits",
    "velocity_limits",
]

# Joint types with one position and one velocity coordinate (nq == nv == 1).
REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}

_DEFAULT_REVOLUTE_RANGE = math.pi
_DEFAULT_PRISMATIC_RANGE = 1.0
_DEFAULT_REVOLUTE_VELOCITY = 5.0
_DEFAULT_PRISMATIC_VELOCITY = 1.0
_MIN_DEFAULT_EFFORT = 1.0
_EFFORT_GRAVITY_FACTOR = 2.0
_EFFORT_SAMPLES = 1024


def is_revolute(model: pin.Model) -> np.ndarray:
    """Whether each joint of `model` is revolute (else prismatic), in joint order."""
    return np.array([model.joints[i].shortname() in REVOLUTE for i in range(1, model.njoints)])


def position_limits(model: pin.Model) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The position box `(q_min, q_max)` of `model`, defaulted where the URDF has none, and the notes."""
    q_min = np.array(model.lowerPositionLimit, dtype=float)
    q_max = np.array(model.upperPositionLimit, dtype=float)
    revolute = is_revolute(model)
    notes = []
    for i in range(model.nq):
        if not (np.isfinite(q_min[i]) and np.isfinite(q_max[i]) and q_min[i] < q_max[i]):
            half = _DEFAULT_REVOLUTE_RANGE if revolute[i] else _DEFAULT_PRISMATIC_RANGE
            q_min[i], q_max[i] = -half, half
            notes.append(f"{model.names[i + 1]}: position limits defaulted to [{-half:.4g}, {half:.4g}]")
    return q_min, q_max, notes


def per_joint(value: float | Sequence[float], n: int, what: str) -> np.ndarray:
    """A limit override as `n` finite positive values (a scalar is broadcast); `what` names it in errors."""
    array = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy() if np.ndim(value) == 0 else None
    if array is None:
        array = np.asarray(value, dtype=float)
        if array.shape != (n,):
            raise ValueError(f"{what} must be a scalar or have shape ({n},), got shape {array.shape}")
    if not np.all(np.isfinite(array)) or np.any(array <= 0):
        raise ValueError(f"{what} must be finite and > 0, got {array}")
    return array


def velocity_limits(
    model: pin.Model, override: float | Sequence[float] | None
) -> tuple[np.ndarray, list[str]]:
    """The velocity limits of `model` (or the override), defaulted where the URDF has none, and the notes."""
    if override is not None:
        return per_joint(override, model.nv, "velocity_limit"), []
    v_max = np.array(model.velocityLimit, dtype=float)
    revolute = is_revolute(model)
    notes = []
    for i in range(model.nv):
        if not (np.isfinite(v_max[i]) and v_max[i] > 0):
            v_max[i] = _DEFAULT_REVOLUTE_VELOCITY if revolute[i] else _DEFAULT_PRISMATIC_VELOCITY
            notes.append(f"{model.names[i + 1]}: velocity limit defaulted to {v_max[i]:.4g}")
    return v_max, notes


def effort_limits(
    model: pin.Model, q_min: np.ndarray, q_max: np.ndarray, override: float | Sequence[float] | None
) -> tuple[np.ndarray, list[str]]:
    """The effort limits of `model` (or the override), defaulted where the URDF has none, and the notes."""
    if override is not None:
        return per_joint(override, model.nv, "effort_limit"), []
    tau_max = np.array(model.effortLimit, dtype=float)
    missing = ~(np.isfinite(tau_max) & (tau_max > 0))
    if not missing.any():
        return tau_max, []
    holding = max_gravity_torque(model, q_min, q_max)
    notes = []
    for i in map(int, np.flatnonzero(missing)):
        tau_max[i] = max(_MIN_DEFAULT_EFFORT, math.ceil(10 * _EFFORT_GRAVITY_FACTOR * holding[i]) / 10)
        notes.append(
            f"{model.names[i + 1]}: effort limit defaulted to {tau_max[i]:.4g} "
            f"(2x the largest gravity torque {holding[i]:.3g})"
        )
    return tau_max, notes


def max_gravity_torque(model: pin.Model, q_min: np.ndarray, q_max: np.ndarray) -> np.ndarray:
    """The largest `|g(q)|` of each joint over seeded samples of the position box (an estimate)."""
    data = model.createData()
    samples = np.random.default_rng(0).uniform(q_min, q_max, size=(_EFFORT_SAMPLES, model.nq))
    largest = np.zeros(model.nv)
    for q in samples:
        largest = np.maximum(largest, np.abs(pin.computeGeneralizedGravity(model, data, q)))
    return largest
