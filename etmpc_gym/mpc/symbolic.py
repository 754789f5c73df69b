"""Symbolic (CasADi) forward dynamics generated from a ``pinocchio.Model``.

The MPC needs the robot's forward dynamics ``ddq = FD(q, v, tau)`` as a CasADi
expression so that IPOPT/SQP solvers get exact derivatives.  The ``pin`` wheels
do not ship ``pinocchio.casadi``, so this module builds the expression itself,
straight from the numeric model object: the kinematic tree
(``model.parents``), the constant joint placements (``model.jointPlacements``),
the joint axes (from the joint type, or ``joint.extract().axis`` for the
unaligned joints), the link inertias (``model.inertias``) and the gravity
(``model.gravity``).  Nothing is hand-written per robot.

Method
------
Featherstone's articulated-body algorithm (ABA), written in the same local
joint-frame convention as Pinocchio (spatial vectors are ``[linear; angular]``,
``liMi`` is the placement of joint ``i`` in its parent joint frame):

1. Forward pass: joint placements ``liMi(q_i)``, body velocities ``v_i`` and
   velocity-product accelerations ``c_i = v_i x (S_i qd_i)``; the
   articulated inertia ``Y_i`` and bias force ``p_i = v_i x* (I_i v_i)`` are
   initialised with the rigid-body values.
2. Backward pass: ``U_i = Y_i S_i``, ``D_i = S_i^T U_i``,
   ``u_i = tau_i - S_i^T p_i``; the articulated quantities
   ``Y_i - U_i U_i^T / D_i`` and ``p_i + Ia_i c_i + U_i u_i / D_i`` are
   transformed into the parent frame and accumulated there.
3. Forward pass: ``a_i = liMi^-1 a_parent + c_i``,
   ``ddq_i = (u_i - U_i^T a_i) / D_i``, ``a_i += S_i ddq_i``, with the base
   acceleration ``a_0 = -gravity`` (so gravity needs no separate term).

The algorithm is O(n) in the number of joints and never forms or factorises
the mass matrix, so the expression graph stays small (a few thousand SX nodes
for a 7-DoF arm) compared to a symbolic ``M(q)^-1 (tau - b)``.  To keep it
small the implementation works on 3x3 blocks rather than 6x6 spatial
matrices, transforms inertias with the block formula for ``X* Y X^-1``,
keeps articulated inertias exactly symmetric (only the upper triangle is
computed), lets CasADi fold the numeric constants (zeros and ones of the
joint axes, leaf-link inertias, gravity) and finally runs ``ca.cse``.

Only 1-DoF revolute and prismatic joints (``nq == nv == 1``) on a fixed base
are supported; anything else raises ``ValueError``.  Joint damping and
friction are ignored, exactly like ``pinocchio.aba``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

__all__ = ["compact_rk4_step", "continuous_dynamics", "forward_dynamics", "rk4_step"]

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


def _clean(a: np.ndarray) -> np.ndarray:
    """Return a float copy of ``a`` with round-off-sized entries set to zero."""
    out = np.array(a, dtype=float, copy=True)
    out[np.abs(out) < _ZERO_TOL] = 0.0
    return out


def _joint_kind(model: pin.Model, joint_id: int) -> tuple[str, np.ndarray]:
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
        axis = _clean(axis / norm)
        return ("revolute" if "Revolute" in kind else "prismatic"), axis
    raise ValueError(
        f"joint {name!r} has unsupported type {kind}; only JointModelRX/RY/RZ, "
        "JointModelRevoluteUnaligned, JointModelPX/PY/PZ and "
        "JointModelPrismaticUnaligned are supported"
    )


def _skew(p: ca.SX) -> ca.SX:
    """Return the 3x3 cross-product matrix ``[p]x`` of a 3-vector."""
    return ca.vertcat(
        ca.horzcat(0, -p[2], p[1]),
        ca.horzcat(p[2], 0, -p[0]),
        ca.horzcat(-p[1], p[0], 0),
    )


def _sym3(m: ca.SX) -> ca.SX:
    """Mirror the upper triangle of a square matrix onto its lower triangle."""
    return ca.triu(m) + ca.triu(m, False).T


def _rotation(kind: str, axis: np.ndarray, q: ca.SX) -> tuple[ca.SX, ca.SX]:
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
        rot = c * ca.SX.eye(3) + s * _skew(a) + (1 - c) * ca.SX(np.outer(axis, axis))
    return rot, ca.SX.zeros(3, 1)


def _act_force(rot: ca.SX, pos: ca.SX, f_lin: ca.SX, f_ang: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Transform a force from the child frame to the parent frame."""
    lin = rot @ f_lin
    return lin, rot @ f_ang + ca.cross(pos, lin)


def _act_inv_motion(rot: ca.SX, pos: ca.SX, m_lin: ca.SX, m_ang: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Transform a motion from the parent frame to the child frame."""
    rt = rot.T
    return rt @ (m_lin - ca.cross(pos, m_ang)), rt @ m_ang


def _act_inertia(rot: ca.SX, pos: ca.SX, a: ca.SX, b: ca.SX, c: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Transform a spatial inertia ``[[A, B], [B^T, C]]`` child -> parent.

    Computes ``X* Y X^-1`` blockwise, with ``X*`` = ``[[R, 0], [P R, R]]`` and
    ``P = [pos]x``, keeping the diagonal blocks exactly symmetric.
    """
    rt = rot.T
    a2 = _sym3(rot @ a @ rt)
    b2 = rot @ b @ rt
    c2 = _sym3(rot @ c @ rt)
    skew = _skew(pos)
    e = skew @ a2 + b2.T  # lower-left block
    # E P^T + P B' + C' with P^T = -P
    d = _sym3(c2 - e @ skew + skew @ b2)
    return a2, e.T, d


def _check_model(model: pin.Model) -> list[tuple[str, np.ndarray]]:
    """Validate ``model`` and return the (kind, axis) of every joint 1..njoints-1."""
    if model.nq != model.nv:
        # Report the first offending joint by name.
        for jid in range(1, model.njoints):
            _joint_kind(model, jid)
        raise ValueError(f"model has nq={model.nq} != nv={model.nv}")
    kinds = [_joint_kind(model, jid) for jid in range(1, model.njoints)]
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        if joint.idx_q != joint.idx_v:
            raise ValueError(f"joint {model.names[jid]!r} has idx_q={joint.idx_q} != idx_v={joint.idx_v}")
        if model.parents[jid] >= jid:
            raise ValueError(f"joint {model.names[jid]!r} has parent {model.parents[jid]} >= itself")
    return kinds


def forward_dynamics(model: pin.Model) -> ca.Function:
    """Build the forward dynamics of ``model`` as a CasADi SX function.

    The expression is generated by the articulated-body algorithm (see the
    module docstring) from the numeric data of ``model``; it matches
    ``pinocchio.aba(model, data, q, v, tau)`` to round-off.

    Args:
        model: A fixed-base Pinocchio model whose joints are all 1-DoF
            revolute (``JointModelRX/RY/RZ``, ``JointModelRevoluteUnaligned``)
            or prismatic (``JointModelPX/PY/PZ``,
            ``JointModelPrismaticUnaligned``), so ``nq == nv``.

    Returns:
        ``ca.Function`` named ``"aba"`` with inputs ``q``, ``v``, ``tau`` (each
        ``nv x 1``) and output ``ddq`` (``nv x 1``).

    Raises:
        ValueError: If a joint is unsupported (the message names the joint).
    """
    kinds = _check_model(model)
    nv = model.nv
    q = ca.SX.sym("q", nv)
    v = ca.SX.sym("v", nv)
    tau = ca.SX.sym("tau", nv)

    njoints = model.njoints
    rots: list[ca.SX] = [ca.SX.eye(3)] * njoints
    poss: list[ca.SX] = [ca.SX.zeros(3, 1)] * njoints
    s_lin: list[np.ndarray] = [np.zeros(3)] * njoints
    s_ang: list[np.ndarray] = [np.zeros(3)] * njoints
    vel: list[tuple[ca.SX, ca.SX] | None] = [None] * njoints
    cor: list[tuple[ca.SX, ca.SX] | None] = [None] * njoints
    ya: list[list[ca.SX]] = [[]] * njoints  # [A, B, C] blocks of articulated inertia
    pa: list[list[ca.SX]] = [[]] * njoints  # [linear, angular] articulated bias force

    # Pass 1: kinematics, rigid-body inertias and bias forces.
    for jid in range(1, njoints):
        kind, axis = kinds[jid - 1]
        iv = model.joints[jid].idx_v
        parent = model.parents[jid]
        placement = model.jointPlacements[jid]
        rp = ca.SX(_clean(placement.rotation))
        pp = ca.SX(_clean(placement.translation))
        rj, pj = _rotation(kind, axis, q[iv])
        rots[jid] = rp @ rj
        poss[jid] = pp + rp @ pj if kind == "prismatic" else pp
        if kind == "revolute":
            s_lin[jid], s_ang[jid] = np.zeros(3), axis
        else:
            s_lin[jid], s_ang[jid] = axis, np.zeros(3)
        vj_lin = ca.SX(s_lin[jid]) * v[iv]
        vj_ang = ca.SX(s_ang[jid]) * v[iv]
        if vel[parent] is None:
            vel[jid] = (vj_lin, vj_ang)
            cor[jid] = None  # v_i is parallel to S_i: c_i = 0
        else:
            lin, ang = _act_inv_motion(rots[jid], poss[jid], *vel[parent])
            vel[jid] = (lin + vj_lin, ang + vj_ang)
            wl, wa = vel[jid]
            cor[jid] = (ca.cross(wa, vj_lin) + ca.cross(wl, vj_ang), ca.cross(wa, vj_ang))

        inertia = model.inertias[jid]
        mass = float(inertia.mass)
        lever = _clean(inertia.lever)
        cx = np.array([[0, -lever[2], lever[1]], [lever[2], 0, -lever[0]], [-lever[1], lever[0], 0]])
        ya[jid] = [
            ca.SX(_clean(mass * np.eye(3))),
            ca.SX(_clean(-mass * cx)),
            ca.SX(_clean(inertia.inertia - mass * cx @ cx)),
        ]
        # Rigid-body bias force v x* (I v), with I v from mass, lever and inertia.
        wl, wa = vel[jid]
        h_lin = mass * (wl - ca.cross(ca.SX(lever), wa))
        h_ang = ca.SX(_clean(inertia.inertia)) @ wa + ca.cross(ca.SX(lever), h_lin)
        pa[jid] = [ca.cross(wa, h_lin), ca.cross(wa, h_ang) + ca.cross(wl, h_lin)]

    # Pass 2: articulated inertias and bias forces, leaves to root.
    u_vec: list[tuple[ca.SX, ca.SX] | None] = [None] * njoints
    dinv: list[ca.SX | None] = [None] * njoints
    uu: list[ca.SX | None] = [None] * njoints
    for jid in range(njoints - 1, 0, -1):
        iv = model.joints[jid].idx_v
        a, b, c = ya[jid]
        sl, sa = ca.SX(s_lin[jid]), ca.SX(s_ang[jid])
        u_lin = a @ sl + b @ sa
        u_ang = b.T @ sl + c @ sa
        d_inv = 1 / (ca.dot(sl, u_lin) + ca.dot(sa, u_ang))
        u_j = tau[iv] - ca.dot(sl, pa[jid][0]) - ca.dot(sa, pa[jid][1])
        u_vec[jid], dinv[jid], uu[jid] = (u_lin, u_ang), d_inv, u_j
        parent = model.parents[jid]
        if parent == 0:
            continue
        # Ia = Y - U U^T / D, kept symmetric.
        ia_a = _sym3(a - (u_lin * d_inv) @ u_lin.T)
        ia_b = b - (u_lin * d_inv) @ u_ang.T
        ia_c = _sym3(c - (u_ang * d_inv) @ u_ang.T)
        # pa = p + Ia c + U u / D
        f_lin = pa[jid][0] + u_lin * (u_j * d_inv)
        f_ang = pa[jid][1] + u_ang * (u_j * d_inv)
        if cor[jid] is not None:
            cl, cang = cor[jid]
            f_lin = f_lin + ia_a @ cl + ia_b @ cang
            f_ang = f_ang + ia_b.T @ cl + ia_c @ cang
        rot, pos = rots[jid], poss[jid]
        ta, tb, tc = _act_inertia(rot, pos, ia_a, ia_b, ia_c)
        fl, fa = _act_force(rot, pos, f_lin, f_ang)
        pya = ya[parent]
        ya[parent] = [pya[0] + ta, pya[1] + tb, pya[2] + tc]
        ppa = pa[parent]
        pa[parent] = [ppa[0] + fl, ppa[1] + fa]

    # Pass 3: accelerations, root to leaves; a_0 = -gravity.
    g = model.gravity
    acc: list[tuple[ca.SX, ca.SX]] = [
        (ca.SX(_clean(-np.asarray(g.linear))), ca.SX(_clean(-np.asarray(g.angular))))
    ] * njoints
    ddq: list[ca.SX] = [ca.SX(0)] * nv
    for jid in range(1, njoints):
        iv = model.joints[jid].idx_v
        lin, ang = _act_inv_motion(rots[jid], poss[jid], *acc[model.parents[jid]])
        if cor[jid] is not None:
            lin, ang = lin + cor[jid][0], ang + cor[jid][1]
        u_lin, u_ang = u_vec[jid]
        qdd = (uu[jid] - ca.dot(u_lin, lin) - ca.dot(u_ang, ang)) * dinv[jid]
        ddq[iv] = qdd
        acc[jid] = (lin + ca.SX(s_lin[jid]) * qdd, ang + ca.SX(s_ang[jid]) * qdd)

    # Common-subexpression elimination merges the few duplicated sub-graphs
    # (a few percent fewer nodes, no numerical change).
    out = ca.cse(ca.vertcat(*ddq))
    return ca.Function("aba", [q, v, tau], [out], ["q", "v", "tau"], ["ddq"])


def continuous_dynamics(model: pin.Model, name: str = "f") -> ca.Function:
    """Build the state-space dynamics ``xdot = f(x, u)`` of ``model``.

    Args:
        model: A supported fixed-base model (see :func:`forward_dynamics`).
        name: Name of the returned function.

    Returns:
        SX ``ca.Function`` ``name(x, u) -> xdot`` with ``x = [q; v]``
        (``2 nv``), ``u = tau`` (``nv``) and ``xdot = [v; ddq]``.

    Raises:
        ValueError: If a joint is unsupported.
    """
    aba = forward_dynamics(model)
    nv = model.nv
    x = ca.SX.sym("x", 2 * nv)
    u = ca.SX.sym("u", nv)
    q, v = x[:nv], x[nv:]
    ddq = aba(q, v, u)
    return ca.Function(name, [x, u], [ca.vertcat(v, ddq)], ["x", "u"], ["xdot"])


def rk4_step(f: ca.Function, dt: float, substeps: int = 1, name: str = "F") -> ca.Function:
    """Discretise ``xdot = f(x, u)`` with classic fixed-step RK4 (zero-order-hold ``u``).

    With ``h = dt / substeps`` and repeated ``substeps`` times::

        k1 = f(x, u); k2 = f(x + h/2*k1, u); k3 = f(x + h/2*k2, u)
        k4 = f(x + h*k3, u); x = x + h/6*(k1 + 2*k2 + 2*k3 + k4)

    which is exactly the formula the numeric plant integrates with.

    Args:
        f: Continuous dynamics ``f(x, u) -> xdot`` (e.g. from
            :func:`continuous_dynamics`).  If ``f`` is an SX function the step
            is built (and inlined) in SX, otherwise in MX with ``f`` called as
            a function.
        dt: Step length (> 0).
        substeps: Number of RK4 substeps per step (>= 1).
        name: Name of the returned function.

    Returns:
        ``ca.Function`` ``name(x, u) -> x_next``.

    Raises:
        ValueError: If ``dt <= 0`` or ``substeps < 1``.
    """
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps}")
    sym = ca.SX if f.is_a("SXFunction") else ca.MX
    x0 = sym.sym("x", f.sparsity_in(0))
    u = sym.sym("u", f.sparsity_in(1))
    h = dt / int(substeps)
    x = x0
    for _ in range(int(substeps)):
        x = _rk4(f, x, u, h)
    return ca.Function(name, [x0, u], [x], ["x", "u"], ["x_next"])


def compact_rk4_step(f: ca.Function, dt: float) -> ca.Function:
    """The RK4 step of `rk4_step(f, dt)` in MX over four calls of `f`, for compact generated code.

    `f` is wrapped with `jac_penalty = 0`, so CasADi differentiates its calls through its full Jacobian
    (one small SX function) instead of forward sweeps through the articulated-body expression: the NLP's
    generated code shrinks about tenfold on a 6-7 DoF arm (7 MB -> 0.8 MB of C on UR5). The NMPC's
    horizon, the per-goal terminal design and the hold law's candidate all predict with it.
    """
    x_sx = ca.SX.sym("x", f.sparsity_in(0))
    u_sx = ca.SX.sym("u", f.sparsity_in(1))
    f_jac = ca.Function("f_jac", [x_sx, u_sx], [f(x_sx, u_sx)], ["x", "u"], ["xdot"], {"jac_penalty": 0})
    x = ca.MX.sym("x", f.sparsity_in(0))
    u = ca.MX.sym("u", f.sparsity_in(1))
    return ca.Function("F_chain", [x, u], [_rk4(f_jac, x, u, dt)], ["x", "u"], ["x_next"])


def _rk4(f: ca.Function, x: ca.SX | ca.MX, u: ca.SX | ca.MX, h: float) -> ca.SX | ca.MX:
    """One classic RK4 step `x + h/6 (k1 + 2 k2 + 2 k3 + k4)` of `xdot = f(x, u)`: the one formula of both."""
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
