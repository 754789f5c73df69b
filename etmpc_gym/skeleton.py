"""The skeleton of a `pinocchio.Model` as the stick-figure renderer (`etmpc_gym.rendering`) sees it.

The world axis and kind of every joint, whether the robot moves in one plane (and the normal of that
plane), the tip drawn beyond each leaf joint, and the seeded configurations that fix the renderer's scale.
Pure numpy and Pinocchio: no graphics library is imported.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

__all__ = [
    "dominant_normal",
    "joint_axes",
    "planar_normal",
    "sample_configurations",
    "tip_offset",
    "unit",
]

_AXIS_TOL = 1e-3  # |sin| (or |cos|) of the angle under which two joint axes count as parallel (or normal)
_ZERO_TOL = 1e-9
_DEFAULT_TRAVEL = 1.0  # m, prismatic travel assumed when the URDF gives no usable position limits


def unit(v: np.ndarray) -> np.ndarray:
    """`v / ||v||`."""
    return v / np.linalg.norm(v)


def joint_axes(model: pin.Model, data: pin.Data, q0: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """World axis of each joint at `q0`: `(kind, unit axis)`, kind "revolute", "prismatic" or "other".

    `data` is the model's data, used as a work space.
    """
    pin.computeJointJacobians(model, data, q0)
    axes: list[tuple[str, np.ndarray]] = []
    for i in range(1, model.njoints):
        joint = model.joints[i]
        if joint.nv != 1:
            axes.append(("other", np.zeros(3)))
            continue
        col = pin.getJointJacobian(model, data, i, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:, joint.idx_v]
        lin, ang = col[:3], col[3:]
        if np.linalg.norm(ang) > _ZERO_TOL and np.linalg.norm(lin) <= _ZERO_TOL:
            axes.append(("revolute", unit(ang)))
        elif np.linalg.norm(ang) <= _ZERO_TOL and np.linalg.norm(lin) > _ZERO_TOL:
            axes.append(("prismatic", unit(lin)))
        else:
            axes.append(("other", np.zeros(3)))
    return axes


def planar_normal(axes: list[tuple[str, np.ndarray]]) -> np.ndarray | None:
    """Normal of the common motion plane, or None if the robot is not planar."""
    if not axes or any(kind == "other" for kind, _ in axes):
        return None
    revolute = [a for kind, a in axes if kind == "revolute"]
    prismatic = [a for kind, a in axes if kind == "prismatic"]
    if revolute:
        n = revolute[0]
        if any(np.linalg.norm(np.cross(a, n)) > _AXIS_TOL for a in revolute):
            return None
        if any(abs(float(a @ n)) > _AXIS_TOL for a in prismatic):
            return None
        return n
    # Prismatic only: planar if the axes span at most a plane.
    d = prismatic[0]
    others = [a for a in prismatic if np.linalg.norm(np.cross(a, d)) > _AXIS_TOL]
    if others:
        n = unit(np.cross(d, others[0]))
        if any(abs(float(a @ n)) > _AXIS_TOL for a in prismatic):
            return None
    else:
        z = np.array([0.0, 0.0, 1.0])
        c = np.cross(d, z)
        n = unit(c) if np.linalg.norm(c) > _AXIS_TOL else np.array([1.0, 0.0, 0.0])
    # Orient so that the screen "right" has a positive dominant component (x right in an xz view).
    z = np.array([0.0, 0.0, 1.0])
    up_hint = z if abs(float(n @ z)) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(up_hint, n)
    return -n if right[np.argmax(np.abs(right))] < 0 else n


def dominant_normal(axes: list[tuple[str, np.ndarray]]) -> np.ndarray:
    """View axis for a forced planar view of a non-planar robot: the dominant revolute axis."""
    revolute = [a for kind, a in axes if kind == "revolute"]
    if not revolute:
        return np.array([0.0, -1.0, 0.0])  # side view of the xz plane, x to the right
    scatter = sum(np.outer(a, a) for a in revolute)
    _, vecs = np.linalg.eigh(scatter)
    n = vecs[:, -1]
    ref = next((a for a in revolute if abs(float(a @ n)) > 0.5), revolute[0])
    return -n if float(ref @ n) < 0 else n


def tip_offset(model: pin.Model, leaf: int, parents: list[int]) -> np.ndarray:
    """Tip of a leaf joint, in the leaf joint frame (`parents`: the model's parent of every joint)."""
    best = np.zeros(3)
    for frame in model.frames:
        if frame.parentJoint != leaf or frame.type == pin.FrameType.JOINT:
            continue
        t = np.asarray(frame.placement.translation, dtype=float)
        if np.linalg.norm(t) > np.linalg.norm(best):
            best = t.copy()
    if np.linalg.norm(best) > 1e-6:
        return best
    inertia = model.inertias[leaf]
    lever = np.asarray(inertia.lever, dtype=float)
    if inertia.mass > 0 and np.linalg.norm(lever) > 1e-6:
        return 2.0 * lever
    # Extend the last non-degenerate link by half its length.
    j = leaf
    while j > 0:
        placement = model.jointPlacements[j]
        t = np.asarray(placement.translation, dtype=float)
        if np.linalg.norm(t) > 1e-6:
            # Direction of the incoming link at the neutral configuration, in the leaf frame.
            rot = np.eye(3)
            k = leaf
            while k != parents[j]:
                rot = np.asarray(model.jointPlacements[k].rotation) @ rot
                k = parents[k]
            # rot maps leaf-frame vectors to the frame of parent(j) (joints at neutral); t is in it.
            return 0.5 * (rot.T @ t)
        j = parents[j]
    return np.array([0.0, 0.0, 0.1])


def sample_configurations(model: pin.Model, kinds: list[str], count: int) -> np.ndarray:
    """Neutral plus `count` seeded random configurations within the position limits.

    A revolute joint without usable limits (non-finite or `lower >= upper`) is sampled in `[-pi, pi]`,
    a prismatic one in `[-1, 1]` m; a joint that is neither keeps its neutral value. `kinds` is the kind of
    every joint (`joint_axes`).
    """
    rng = np.random.default_rng(0)
    lower = np.asarray(model.lowerPositionLimit, dtype=float)
    upper = np.asarray(model.upperPositionLimit, dtype=float)
    qs = np.tile(pin.neutral(model), (count + 1, 1))
    for i in range(1, model.njoints):
        joint = model.joints[i]
        kind = kinds[i - 1]
        if joint.nv != 1 or kind == "other":
            continue
        if joint.nq == 2:  # continuous revolute joint stored as (cos, sin)
            theta = rng.uniform(-math.pi, math.pi, count)
            qs[1:, joint.idx_q] = np.cos(theta)
            qs[1:, joint.idx_q + 1] = np.sin(theta)
            continue
        lo, hi = lower[joint.idx_q], upper[joint.idx_q]
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi and max(abs(lo), abs(hi)) < 1e3):
            half = math.pi if kind == "revolute" else _DEFAULT_TRAVEL
            lo, hi = -half, half
        qs[1:, joint.idx_q] = rng.uniform(lo, hi, count)
    return qs
