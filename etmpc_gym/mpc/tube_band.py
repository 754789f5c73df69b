"""The gravity-relative input region of the feedback tube: `|v - g(q)| <= h` (docs/theory.md, Section 10).

A box `U_R` in the inputs must hold the gravity torque of every position of `X_R`; at one position it then
admits net torques `v - g(q)` of the whole gravity span plus the feedback's room, and the tube's rate
grows with the net torque (the acceleration it gives within a step). The band

    |v_j - g_j(z_j)| <= h - s r_j   (per joint, every plan step j < N),

follows the arm instead: at every position only `h` of net torque. The tube's rate is then taken over
`X_R x {(z, v): |v - g(z)| <= h}` (`etmpc_gym.mpc.tube_rates.RateModel` with `gravity`: its input
coordinate is the net torque `d = v - g(z)`, so the region is a box again), and the OCP keeps its plan
inside the band with the tube's tightening (`etmpc_gym.mpc.transcription.transcribe`, the rows after the
gaps). The tightening `s r_j` covers the ancillary feedback and the gravity's change along the deviation:
for the candidate of the proofs, `(v + K e) - g(z + e) = (v - g(z)) + (K - G) e` with `G` the gravity's
Jacobian at a point of the segment, so `s_i = max ||K_i P^-1/2|| + max ||G_i P^-1/2||` (`gravity_spread`;
`G = [dg/dq, 0]`, its maximum over `X_R`'s positions, which hold the segment).

- `gravity_function`: `g(q)` as a CasADi SX function (the OCP's constraint, the rate model), generated
  from the Pinocchio model like `etmpc_gym.mpc.symbolic` (the centres of mass' moments about the joint
  axes); it equals `pinocchio.computeGeneralizedGravity` to round-off.
- `gravity_spread`: the sampled maximum of `||G_i(q) P^-1/2||` over a box of positions (seeded samples,
  the box's centre and, up to `CORNER_MAX_NQ` joints, its corners).
- `InputBand`: the band the OCP applies; `BandedTerminal`: the terminal ingredients that carry it to the
  OCP's transcription.
- `band_terminal_excess`: whether a terminal set keeps the terminal controller inside the band, the check
  a goal switch (`RobustNMPC.set_goal`) redoes at the new goal: on `Phi = {(x - x_g)' P (x - x_g) <= alpha}`
  the controller's net torque `u_g + K e - g(q)` is at most, per joint,

      |u_g - g(q_g)| + sqrt(alpha) (||K_i P^-1/2|| + max_q ||G_i(q) P^-1/2||)  <=  h - s r_N,

  (`e = x - x_g`, the gravity's change by the mean-value theorem over the segment in `X_R`'s positions).
  The design at the robot's goal checks the same with the room split in halves (the terminal controller's
  input box `|u - u_g| <= h/2 - s r_N`, the gravity's change `<= h/2`), which implies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.spatial import check_model, joint_motion
from etmpc_gym.mpc.terminal import TerminalIngredients
from etmpc_gym.mpc.tube_gravity import CORNER_MAX_NQ

__all__ = ["BandedTerminal", "InputBand", "band_terminal_excess", "gravity_function", "gravity_spread"]


def gravity_function(model: Any) -> ca.Function:
    """`g(q)`, the generalised gravity torque of `model` (the torque that holds it at rest), as SX.

    `g_i = -sum_{b in subtree(i)} m_b (a_i x (c_b - p_i)) . g_vec` for a revolute joint of world axis
    `a_i` at `p_i` (prismatic: `-sum m_b a_i . g_vec`), `c_b` the bodies' centres of mass.

    Raises:
        ValueError: If a joint is unsupported (`etmpc_gym.mpc.spatial.check_model`).
    """
    kinds = check_model(model)
    nq = model.nq
    q = ca.SX.sym("q", nq)
    gravity = np.asarray(model.gravity.linear, dtype=float)
    njoints = model.njoints
    rot: list[Any] = [ca.SX.eye(3)] * njoints
    pos: list[Any] = [ca.SX.zeros(3, 1)] * njoints
    axes: list[Any] = [None] * njoints
    com: list[Any] = [None] * njoints
    for i in range(1, njoints):
        kind, axis = kinds[i - 1]
        parent = model.parents[i]
        placement = model.jointPlacements[i]
        r_place = ca.SX(np.asarray(placement.rotation, dtype=float))
        p_place = ca.SX(np.asarray(placement.translation, dtype=float).reshape(3, 1))
        r_joint, p_joint = joint_motion(kind, np.asarray(axis, dtype=float), q[model.joints[i].idx_q])
        frame = rot[parent] @ r_place
        pos[i] = pos[parent] + rot[parent] @ p_place + frame @ p_joint
        rot[i] = frame @ r_joint
        axes[i] = (kind, rot[i] @ ca.SX(np.asarray(axis, dtype=float).reshape(3, 1)))
        inertia = model.inertias[i]
        lever = ca.SX(np.asarray(inertia.lever, dtype=float).reshape(3, 1))
        com[i] = (float(inertia.mass), pos[i] + rot[i] @ lever)
    torques = []
    for i in range(1, njoints):
        kind, a = axes[i]
        total = ca.SX(0)
        for b in range(i, njoints):
            ancestor = b
            while ancestor > i:
                ancestor = model.parents[ancestor]
            if ancestor != i:
                continue
            mass, c = com[b]
            force = ca.SX(mass * gravity.reshape(3, 1))
            if kind == "prismatic":
                total -= ca.dot(a, force)
            else:
                total -= ca.dot(ca.cross(a, c - pos[i]), force)
        torques.append(total)
    return ca.Function("gravity", [q], [ca.cse(ca.vertcat(*torques))], ["q"], ["g"])


def gravity_spread(
    model: Any, low: np.ndarray, high: np.ndarray, P: np.ndarray, *, samples: int = 512, seed: int = 0
) -> np.ndarray:
    """Per joint, the largest `||G_i(q) P^-1/2||` found over the positions `[low, high]`, `G = [dg/dq, 0]`.

    The maximum over `samples` seeded uniform points, the box's centre and (up to `CORNER_MAX_NQ` joints)
    its corners: an estimate of the supremum (`etmpc_gym.mpc.tube_gravity` finds the torques' own range
    the same way).
    """
    import pinocchio as pin

    from etmpc_gym.mpc.tube_geometry import sqrtm_pair

    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    nq = low.size
    rng = np.random.default_rng(seed)
    points = [rng.uniform(low, high, (int(samples), nq)), ((low + high) / 2)[None]]
    if nq <= CORNER_MAX_NQ:
        corners = np.array(np.meshgrid(*[(lo, hi) for lo, hi in zip(low, high, strict=True)], indexing="ij"))
        points.append(corners.reshape(nq, -1).T)
    _, P_inv_half = sqrtm_pair(P)
    data = model.createData()
    spread = np.zeros(nq)
    for q in np.concatenate(points):
        G = np.zeros((nq, 2 * nq))
        G[:, :nq] = pin.computeGeneralizedGravityDerivatives(model, data, q)
        spread = np.maximum(spread, np.linalg.norm(G @ P_inv_half, axis=1))
    return spread


@dataclass(frozen=True, eq=False)
class InputBand:
    """The OCP's gravity-relative input constraint `|u_j - g(q_j)| <= half_width - radii[j]` (j < N).

    Attributes:
        gravity: `g(q)` as a CasADi function (`gravity_function`).
        half_width: `h` per joint, `(nu,)`.
        radii: The tightening per plan step and joint, `(N + 1, nu)` (`s r_j`, module docstring).
    """

    gravity: ca.Function
    half_width: np.ndarray
    radii: np.ndarray

    def bounds(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """`(lower, upper)` of `u_j - g(q_j)` for `j < horizon`, `(horizon, nu)` each.

        Raises:
            ValueError: The tightening leaves no band at some step.
        """
        half = np.asarray(self.half_width, dtype=float)[None, :] - np.asarray(self.radii)[:horizon]
        if np.any(half <= 0):
            raise ValueError("the input band's tightening exceeds its half width: no input is admissible")
        return -half, half

    def admits(self, states: np.ndarray, inputs: np.ndarray, tol: float = 0.0) -> bool:
        """Whether a plan's inputs lie in the band: `|u_j - g(q_j)| <= h - radii[j] + tol` for every `j`.

        Args:
            states: The plan's states, `(N + 1, nx)` (or `(N, nx)`: the states the inputs act at).
            inputs: Its inputs, `(N, nu)`.
            tol: Slack of the check.
        """
        inputs = np.asarray(inputs, dtype=float)
        n, nq = inputs.shape[0], self.gravity.numel_in(0)
        q = np.asarray(states, dtype=float)[:n, :nq]
        gravity = np.array(self.gravity.map(n)(q.T)).T.reshape(n, -1)
        lower, upper = self.bounds(n)
        net = inputs - gravity
        return bool(np.all(net >= lower - tol) and np.all(net <= upper + tol))


@dataclass(frozen=True, eq=False)
class BandedTerminal(TerminalIngredients):
    """Terminal ingredients with the OCP's input band (`transcribe` reads `input_band`)."""

    input_band: InputBand | None = None


def band_terminal_excess(
    band: InputBand,
    model: Any,
    terminal: TerminalIngredients,
    q_low: np.ndarray,
    q_high: np.ndarray,
    *,
    seed: int = 0,
) -> np.ndarray:
    """Per joint, how far the terminal controller's net torque may exceed the band on `Phi` (module doc).

    `<= 0` everywhere: the terminal set keeps the controller `h(x) = u_g + K (x - x_g)` inside the band's
    last row `|u - g(q)| <= h - s r_N`, as the proofs' candidate needs after the plan's end; a positive
    entry is the torque (N m) by which it may leave it. The gravity's Jacobian is bounded over the
    positions `[q_low, q_high]` (`X_R`'s, which hold `Phi`) by `gravity_spread` (seeded samples: an
    estimate of the supremum).

    Args:
        band: The OCP's band.
        model: The Pinocchio model `band.gravity` was generated from.
        terminal: The terminal ingredients (`P`, `K`, `x_goal`, `u_goal`, `alpha`).
        q_low: Lower position bounds, `(nq,)`.
        q_high: Upper position bounds, `(nq,)`.
        seed: The samples' seed.
    """
    from etmpc_gym.mpc.tube_geometry import sqrtm_pair

    nq = int(band.gravity.numel_in(0))
    P, K = np.asarray(terminal.P, dtype=float), np.asarray(terminal.K, dtype=float)
    _, P_inv_half = sqrtm_pair(P)
    reach = math.sqrt(max(float(terminal.alpha), 0.0))
    feedback = np.linalg.norm(K @ P_inv_half, axis=1)
    gravity = gravity_spread(model, q_low, q_high, P, seed=seed)
    q_goal = np.asarray(terminal.x_goal, dtype=float)[:nq]
    offset = np.abs(np.asarray(terminal.u_goal, dtype=float) - np.array(band.gravity(q_goal)).ravel())
    room = np.asarray(band.half_width, dtype=float) - np.asarray(band.radii, dtype=float)[-1]
    return offset + reach * (feedback + gravity) - room
