"""The joints and the spatial algebra of the symbolic articulated-body algorithm (`etmpc_gym.mpc.symbolic`).

`check_model` validates a fixed-base `pinocchio.Model` and gives the kind (revolute or prismatic) and unit
axis of every joint; `joint_motion` is a joint's motion in its own frame. The transforms act on spatial
vectors `[linear; angular]` and on spatial inertias as 3x3 blocks rather than 6x6 matrices, keeping the
diagonal blocks exactly symmetric, which keeps the CasADi expression graph small.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

__all__ = [
    "act_force",
    "act_inertia",
    "act_inv_motion",
    "check_model",
    "clean",
    "joint_kind",
    "joint_motion",
    "skew",
    "sym3",
]

_REVOLUTE_AXES = {
    "JointModelRX": (1.0, 0.0, 0.0),
    "JointModelRY": (0.0, 1.0, 0.0),
    "JointModelRZ": (0.0, 0.0, 1.0),
}
_PRISMATIC_AXES = {
    "JointModelPX": (1.0, 0.0, 0.0),
    "JointModelPY": (0.0, 1.0, 0.0),
    "JointModelPZ": (0.0, 0.0, 1.0),
}
# Numeric entries below this magnitude (e.g. cos(pi/2) = 6e-17 in joint
# placements) are treated as exact zeros so CasADi can drop the products.
_ZERO_TOL = 1e-14


def clean(a: np.ndarray) -> np.ndarray:
    """Return a float copy of ``a`` with round-off-sized entries set to zero."""
    out = np.array(a, dtype=float, copy=True)
    out[np.abs(out) < _ZERO_TOL] = 0.0
    return out


def joint_kind(model: pin.Model, joint_id: int) -> tuple[str, np.ndarray]:
    """Classify a joint as revolute or prismatic and return its unit axis.

    Args:
        model: The Pinocchio model.
        joint_id: Index of the joint in ``model.joints`` (>= 1).

    Returns:
        ``("revolute" | "prismatic", axis)`` with ``axis`` a unit 3-vector
        expressed in the joint frame.

    Raises:
        ValueError: If the joint is not a supported 1-DoF joint.
    """
    joint = model.joints[joint_id]
    kind = joint.shortname()
    name = model.names[joint_id]
    if joint.nq != 1 or joint.nv != 1:
        raise ValueError(
            f"joint {name!r} ({kind}) has nq={joint.nq}, nv={joint.nv}; only 1-DoF "
            "revolute/prismatic joints with nq == nv == 1 are supported (no "
            "continuous/unbounded, spherical, planar or free-flyer joints)"
        )
    if kind in _REVOLUTE_AXES:
        return "revolute", np.array(_REVOLUTE_AXES[kind])
    if kind in _PRISMATIC_AXES:
        return "prismatic", np.array(_PRISMATIC_AXES[kind])
    if kind in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
        axis = np.asarray(joint.extract().axis, dtype=float).reshape(3)
        norm = np.linalg.norm(axis)
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError(f"joint {name!r} ({kind}) has a degenerate axis {axis}")
        axis = clean(axis / norm)
        return ("revolute" if "Revolute" in kind else "prismatic"), axis
    raise ValueError(
        f"joint {name!r} has unsupported type {kind}; only JointModelRX/RY/RZ, "
        "JointModelRevoluteUnaligned, JointModelPX/PY/PZ and "
        "JointModelPrismaticUnaligned are supported"
    )


def skew(p: ca.SX) -> ca.SX:
    """Return the 3x3 cross-product matrix ``[p]x`` of a 3-vector."""
    return ca.vertcat(
        ca.horzcat(0, -p[2], p[1]),
        ca.horzcat(p[2], 0, -p[0]),
        ca.horzcat(-p[1], p[0], 0),
    )


def sym3(m: ca.SX) -> ca.SX:
    """Mirror the upper triangle of a square matrix onto its lower triangle."""
    return ca.triu(m) + ca.triu(m, False).T


def joint_motion(kind: str, axis: np.ndarray, q: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Joint motion ``(R_j(q), p_j(q))`` of a 1-DoF joint in its own frame."""
    if kind == "prismatic":
        return ca.SX.eye(3), ca.SX(axis) * q
    c, s = ca.cos(q), ca.sin(q)
    nz = np.flatnonzero(axis)
    if len(nz) == 1 and axis[nz[0]] == 1.0:  # aligned axis: plain elementary rotation
        i = int(nz[0])
        j, k = (i + 1) % 3, (i + 2) % 3
        rot = ca.SX.zeros(3, 3)
        rot[i, i] = 1
        rot[j, j] = c
        rot[k, k] = c
        rot[j, k] = -s
        rot[k, j] = s
        rot = ca.densify(rot)
    else:  # Rodrigues' formula
        a = ca.SX(axis)
        rot = c * ca.SX.eye(3) + s * skew(a) + (1 - c) * ca.SX(np.outer(axis, axis))
    return rot, ca.SX.zeros(3, 1)


def act_force(rot: ca.SX, pos: ca.SX, f_lin: ca.SX, f_ang: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Transform a force from the child frame to the parent frame."""
    lin = rot @ f_lin
    return lin, rot @ f_ang + ca.cross(pos, lin)


def act_inv_motion(rot: ca.SX, pos: ca.SX, m_lin: ca.SX, m_ang: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Transform a motion from the parent frame to the child frame."""
    rt = rot.T
    return rt @ (m_lin - ca.cross(pos, m_ang)), rt @ m_ang


def act_inertia(rot: ca.SX, pos: ca.SX, a: ca.SX, b: ca.SX, c: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Transform a spatial inertia ``[[A, B], [B^T, C]]`` child -> parent.

    Computes ``X* Y X^-1`` blockwise, with ``X*`` = ``[[R, 0], [P R, R]]`` and
    ``P = [pos]x``, keeping the diagonal blocks exactly symmetric.
    """
    rt = rot.T
    a2 = sym3(rot @ a @ rt)
    b2 = rot @ b @ rt
    c2 = sym3(rot @ c @ rt)
    pos_x = skew(pos)
    e = pos_x @ a2 + b2.T  # lower-left block
    # E P^T + P B' + C' with P^T = -P
    d = sym3(c2 - e @ pos_x + pos_x @ b2)
    return a2, e.T, d


def check_model(model: pin.Model) -> list[tuple[str, np.ndarray]]:
    """Validate ``model`` and return the (kind, axis) of every joint 1..njoints-1."""
    if model.nq != model.nv:
        # Report the first offending joint by name.
        for jid in range(1, model.njoints):
            joint_kind(model, jid)
        raise ValueError(f"model has nq={model.nq} != nv={model.nv}")
    kinds = [joint_kind(model, jid) for jid in range(1, model.njoints)]
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        if joint.idx_q != joint.idx_v:
            raise ValueError(f"joint {model.names[jid]!r} has idx_q={joint.idx_q} != idx_v={joint.idx_v}")
        if model.parents[jid] >= jid:
            raise ValueError(f"joint {model.names[jid]!r} has parent {model.parents[jid]} >= itself")
    return kinds
