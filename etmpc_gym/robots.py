"""Robot models: a `pinocchio.Model` with its constraint sets, start and goal.

`load_robot` accepts the name of an `example-robot-data` robot (see `etmpc_gym.robot_catalog.ROBOT_NAMES`)
or the path of a URDF file. The model is always fixed-base (no free-flyer is added) and every joint must
be a 1-DoF revolute or prismatic joint with `nq == nv`; anything else is rejected with an error that names
the joint.

Limits that a URDF leaves out get documented defaults (`etmpc_gym.robot_limits`), recorded in
`Robot.defaulted_limits`. The robots known by name are listed in `etmpc_gym.robot_catalog`.

The state is `x = [q, v]`; the constraint set `X` is the box of position and velocity limits, the input set
`U` the box `[-effort, effort]`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from etmpc_gym.robot_catalog import RobotEntry, resolve
from etmpc_gym.robot_limits import PRISMATIC, REVOLUTE, effort_limits, position_limits, velocity_limits

__all__ = [
    "MAX_EFFORT",
    "MAX_POSITION_RANGE",
    "MAX_VELOCITY",
    "MIN_LIMIT",
    "Robot",
    "load_robot",
    "start_towards_goal",
]


@dataclass(frozen=True, eq=False)
class Robot:
    """A fixed-base manipulator model with its constraint sets.

    Attributes:
        name: Robot name (a key of `etmpc_gym.robot_catalog.ROBOT_NAMES`, or the URDF file stem).
        model: The Pinocchio model (fixed base, locked joints removed). Treat it as read-only: the plant
            and the controller are both built from it.
        urdf_path: The URDF the model was built from.
        q_min: Lower position limits, shape `(nq,)`.
        q_max: Upper position limits, shape `(nq,)`.
        v_max: Velocity limits (symmetric), shape `(nv,)`.
        tau_max: Torque (effort) limits (symmetric), shape `(nv,)`.
        x_start: Default start state `[q, v]`, shape `(2 nv,)`.
        x_goal: Goal state `[q, v]`, shape `(2 nv,)`.
        defaulted_limits: Human-readable notes on each limit that was missing from the URDF and defaulted.
    """

    name: str
    model: pin.Model
    urdf_path: str
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    tau_max: np.ndarray
    x_start: np.ndarray
    x_goal: np.ndarray
    defaulted_limits: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for array in (self.q_min, self.q_max, self.v_max, self.tau_max, self.x_start, self.x_goal):
            array.setflags(write=False)

    @property
    def nq(self) -> int:
        """Number of joint positions."""
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        """Number of joint velocities (equal to `nq` and to the number of torques)."""
        return int(self.model.nv)

    @property
    def nx(self) -> int:
        """State dimension `2 nv`."""
        return 2 * self.nv

    @property
    def nu(self) -> int:
        """Input dimension (one torque per joint)."""
        return self.nv

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the actuated joints, in state order."""
        return tuple(self.model.names[i] for i in range(1, self.model.njoints))

    @property
    def x_min(self) -> np.ndarray:
        """Lower corner of the state constraint box X."""
        return np.concatenate([self.q_min, -self.v_max])

    @property
    def x_max(self) -> np.ndarray:
        """Upper corner of the state constraint box X."""
        return np.concatenate([self.q_max, self.v_max])

    @functools.cached_property
    def u_min(self) -> np.ndarray:
        """Lower corner of the input box U (read-only, like `u_max`: computed once, read at every step)."""
        u_min = -np.asarray(self.tau_max)
        u_min.setflags(write=False)
        return u_min

    @property
    def u_max(self) -> np.ndarray:
        """Upper corner of the input box U."""
        return np.asarray(self.tau_max)

    @property
    def u_goal(self) -> np.ndarray:
        """The torque that holds the goal configuration still (gravity compensation)."""
        data = self.model.createData()
        return pin.computeGeneralizedGravity(self.model, data, self.x_goal[: self.nq]).copy()

    def __repr__(self) -> str:
        return f"Robot(name={self.name!r}, nq={self.nq}, joints={list(self.joint_names)})"


def load_robot(
    name_or_path: str | Path,
    *,
    locked_joints: Sequence[str] | None = None,
    start: Sequence[float] | np.ndarray | None = None,
    goal: Sequence[float] | np.ndarray | None = None,
    velocity_limit: float | Sequence[float] | None = None,
    effort_limit: float | Sequence[float] | None = None,
) -> Robot:
    """Load a robot by `example-robot-data` name or URDF path.

    Args:
        name_or_path: A name from `etmpc_gym.robot_catalog.ROBOT_NAMES` (e.g. `"two_link"`, `"ur5"`,
            `"panda"`) or the path of a URDF file.
        locked_joints: Joints to remove from the model, locked at position 0 (clipped into their limits).
            Defaults to the robot's own list (Panda and Z1 lock their fingers, `two_link` keeps two joints
            of the UR5); for a URDF path, none. Passing a list drops the robot's own start and goal.
        start: Start state `[q, v]` (length `2 nv`) or configuration `q` (length `nv`, zero velocity).
            Default: the robot's own; otherwise the goal shifted by 0.3 on every joint, kept inside 90 % of
            the position box.
        goal: Goal state or configuration, as `start`. Default: the robot's own; otherwise `q = 0`
            clipped into 90 % of the position box (so the goal is strictly inside X), `v = 0`.
        velocity_limit: Override of the velocity limits (scalar or one per joint, > 0).
        effort_limit: Override of the torque limits (scalar or one per joint, > 0).

    Returns:
        The robot with its model, limits, start and goal.

    Raises:
        ValueError: If the name is unknown (the message lists the known names), a joint is not a 1-DoF
            revolute or prismatic joint, a locked joint does not exist, or an override is invalid.
        FileNotFoundError: If a URDF path does not exist.
    """
    entry, urdf_path, name = resolve(name_or_path)
    model = pin.buildModelFromUrdf(str(urdf_path))
    if locked_joints is not None:  # another set of joints: the entry's start and goal no longer apply
        entry = RobotEntry(entry.urdf, tuple(locked_joints))
    locked = entry.locked_joints
    if locked:
        model = _lock_joints(model, locked)
    _check_joints(model, name)
    _check_bodies(model, name)

    q_min, q_max, notes = position_limits(model)
    v_max, more = velocity_limits(model, velocity_limit)
    notes += more
    tau_max, more = effort_limits(model, q_min, q_max, effort_limit)
    notes += more

    _check_limits(model, name, q_min, q_max, v_max, tau_max)
    nv = model.nv
    centre, half = (q_max + q_min) / 2, 0.9 * (q_max - q_min) / 2
    goal_state = _state(goal if goal is not None else entry.goal, nv, "goal")
    if goal_state is None:
        goal_state = np.concatenate([np.clip(np.zeros(nv), centre - half, centre + half), np.zeros(nv)])
    start_state = _state(start if start is not None else entry.start, nv, "start")
    if start_state is None:
        q_start = np.clip(goal_state[:nv] + 0.3, centre - half, centre + half)
        start_state = np.concatenate([q_start, np.zeros(nv)])
    _check_mass_matrix(model, name, [goal_state[:nv], start_state[:nv]], q_min, q_max)
    return Robot(
        name=name,
        model=model,
        urdf_path=str(urdf_path),
        q_min=q_min,
        q_max=q_max,
        v_max=v_max,
        tau_max=tau_max,
        x_start=start_state,
        x_goal=goal_state,
        defaulted_limits=tuple(notes),
    )


def _lock_joints(model: pin.Model, names: Sequence[str]) -> pin.Model:
    ids = []
    for joint in names:
        if not model.existJointName(joint):
            known = ", ".join(model.names[i] for i in range(1, model.njoints))
            raise ValueError(f"cannot lock joint {joint!r}: the model has no such joint (joints: {known})")
        ids.append(model.getJointId(joint))
    q_lock = np.clip(pin.neutral(model), model.lowerPositionLimit, model.upperPositionLimit)
    return pin.buildReducedModel(model, ids, q_lock)


def _check_joints(model: pin.Model, robot: str) -> None:
    if model.njoints < 2:
        raise ValueError(f"robot {robot!r} has no movable joint")
    for i in range(1, model.njoints):
        joint = model.joints[i]
        kind = joint.shortname()
        if kind not in REVOLUTE | PRISMATIC or joint.nq != 1 or joint.nv != 1:
            raise ValueError(
                f"robot {robot!r}: joint {model.names[i]!r} is a {kind} with nq={joint.nq}, nv={joint.nv}; "
                "etmpc_gym supports only 1-DoF revolute or prismatic joints with nq == nv (continuous, "
                "spherical, planar and free-flyer joints are not supported: lock them or edit the URDF)"
            )


#: The largest limits a model may carry: beyond them a URDF's number is a placeholder (1e300), not a
#: limit, and the NMPC's weights (scaled by `1 / tau_max^2`) and constants underflow or overflow. The
#: largest of the known robots are Baxter's 5e4 N m and 1e4 rad/s.
MAX_EFFORT = 1e6
MAX_VELOCITY = 1e5
MAX_POSITION_RANGE = 1e4
#: The smallest limits: below them the boxes X and U are degenerate.
MIN_LIMIT = 1e-6


def _link_of(model: pin.Model, joint: int) -> str:
    """The name of the link that `joint` moves (its first body frame), for the messages."""
    for frame in model.frames:
        if frame.parentJoint == joint and frame.type == pin.FrameType.BODY:
            return frame.name
    return model.names[joint]


def _check_bodies(model: pin.Model, robot: str) -> None:
    """Physical checks of every moving body and joint axis, naming the link or joint.

    Raises:
        ValueError: A mass that is not finite and > 0, a rotational inertia that is not finite,
            symmetric and positive semi-definite with the triangle inequality (`I_a <= I_b + I_c` for its
            principal moments), or a joint axis that is zero or not finite.
    """
    for i in range(1, model.njoints):
        link, joint = _link_of(model, i), model.names[i]
        inertia = model.inertias[i]
        mass = float(inertia.mass)
        where = f"robot {robot!r}: link {link!r} (moved by joint {joint!r})"
        if not (math.isfinite(mass) and mass > 0):
            raise ValueError(
                f"{where} has mass {mass!r}: every link a joint moves needs a finite mass > 0 (an "
                "<inertial> with <mass value=...> in the URDF)"
            )
        moments = np.asarray(inertia.inertia, dtype=float)
        if not (np.all(np.isfinite(moments)) and np.allclose(moments, moments.T)):
            raise ValueError(f"{where} has a rotational inertia that is not finite and symmetric: {moments}")
        principal = np.linalg.eigvalsh(moments)
        scale = max(float(np.abs(principal).max()), 1e-300)
        largest = float(principal.max())
        if principal.min() < -1e-9 * scale or largest > principal.sum() - largest + 1e-9 * scale:
            raise ValueError(
                f"{where} has an inertia that no body has (principal moments {principal.tolist()}: they must "
                "be >= 0 and each at most the sum of the other two)"
            )
        axis = getattr(model.joints[i].extract(), "axis", None)
        if axis is not None:
            axis = np.asarray(axis, dtype=float)
            norm = float(np.linalg.norm(axis)) if np.all(np.isfinite(axis)) else math.nan
            if not (math.isfinite(norm) and norm > 1e-9):
                raise ValueError(
                    f"robot {robot!r}: joint {joint!r} has the axis {axis.tolist()}: an axis must be a "
                    "finite, non-zero vector (<axis xyz=...> in the URDF)"
                )


def _check_limits(
    model: pin.Model, robot: str, q_min: np.ndarray, q_max: np.ndarray, v_max: np.ndarray, tau_max: np.ndarray
) -> None:
    """The limits must be finite, positive and of a physical size (`MIN_LIMIT` to `MAX_EFFORT`, ...).

    Raises:
        ValueError: The first joint whose limit is not, with the limit and what is allowed.
    """
    checks = (
        ("position range", q_max - q_min, MAX_POSITION_RANGE, "lower/upper of <limit>"),
        ("velocity limit", v_max, MAX_VELOCITY, "velocity= of <limit>, or velocity_limit="),
        ("effort limit", tau_max, MAX_EFFORT, "effort= of <limit>, or effort_limit="),
    )
    for what, values, largest, where in checks:
        for i, value in enumerate(np.asarray(values, dtype=float)):
            if not (math.isfinite(value) and MIN_LIMIT <= value <= largest):
                raise ValueError(
                    f"robot {robot!r}: joint {model.names[i + 1]!r} has the {what} {value:g}; it must be "
                    f"finite and in [{MIN_LIMIT:g}, {largest:g}] ({where})"
                )


def _check_mass_matrix(
    model: pin.Model, robot: str, configurations: list[np.ndarray], q_min: np.ndarray, q_max: np.ndarray
) -> None:
    """The joint-space mass matrix must be positive definite (else the dynamics divide by zero).

    Checked at `configurations` (the goal, the start) and at seeded samples of the position box.

    Raises:
        ValueError: It is singular somewhere; the message names the joint whose row is the weakest.
    """
    data = model.createData()
    samples = np.random.default_rng(0).uniform(q_min, q_max, size=(8, model.nq))
    for q in [*configurations, *samples]:
        mass = pin.crba(model, data, np.asarray(q, dtype=float))
        mass = np.triu(mass) + np.triu(mass, 1).T
        values, vectors = np.linalg.eigh(mass)
        if not (np.all(np.isfinite(values)) and values.min() > 1e-12 * max(float(values.max()), 1e-300)):
            joint = model.names[int(np.argmax(np.abs(vectors[:, 0]))) + 1]
            raise ValueError(
                f"robot {robot!r}: the mass matrix is singular at q = {np.round(q, 4).tolist()} (smallest "
                f"eigenvalue {values.min():.3g}, mostly joint {joint!r}): that joint moves no inertia about "
                "its axis; give the links it moves a mass and an inertia (<inertial>)"
            )


def _state(value: Sequence[float] | np.ndarray | None, nv: int, what: str) -> np.ndarray | None:
    if value is None:
        return None
    array = np.asarray(value, dtype=float).ravel()
    if array.shape == (nv,):
        array = np.concatenate([array, np.zeros(nv)])
    if array.shape != (2 * nv,):
        raise ValueError(f"{what} must have {nv} (q) or {2 * nv} ([q, v]) entries, got {array.size}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{what} must be finite, got {array}")
    return array


def start_towards_goal(robot: Robot, fraction: float) -> Robot:
    """`robot`, or (`fraction != 1`) a copy whose start is `x_goal + fraction (x_start - x_goal)`.

    The robot `ManipulatorEnv(start_fraction=fraction)` carries (its design regions span that start).
    """
    if fraction == 1:
        return robot
    goal, start = np.asarray(robot.x_goal, dtype=float), np.asarray(robot.x_start, dtype=float)
    return replace(robot, x_start=goal + fraction * (start - goal))
