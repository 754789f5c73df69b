"""Robot models: a `pinocchio.Model` with its constraint sets, start and goal.

`load_robot` accepts the name of an `example-robot-data` robot (see `ROBOT_NAMES`) or the path of a URDF
file. The model is always fixed-base (no free-flyer is added) and every joint must be a 1-DoF revolute or
prismatic joint with `nq == nv`; anything else is rejected with an error that names the joint.

Limits that a URDF leaves out (several `example-robot-data` files carry zero effort, velocity or position
limits) get documented defaults, recorded in `Robot.defaulted_limits`:

- position: `[-pi, pi]` rad for a revolute joint, `[-1, 1]` m for a prismatic one, where the URDF gives
  `lower >= upper` or a non-finite bound;
- velocity: 5 rad/s (revolute) or 1 m/s (prismatic) where the URDF gives `<= 0` or a non-finite value;
- effort: twice the largest gravity torque the joint has to hold anywhere in its position box (estimated
  with `pin.computeGeneralizedGravity` on 1024 seeded samples of the box), rounded up to 0.1 N·m,
  and at least 1 N·m. The arm can therefore always hold itself still with half its torque.

The state is `x = [q, v]`; the constraint set `X` is the box of position and velocity limits, the input set
`U` the box `[-effort, effort]`.
"""

from __future__ import annotations

import importlib.metadata
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = [
    "ROBOT_NAMES",
    "Robot",
    "example_robot_data_dir",
    "load_robot",
]

# Joint types with one position and one velocity coordinate (nq == nv == 1).
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}

_DEFAULT_REVOLUTE_RANGE = math.pi
_DEFAULT_PRISMATIC_RANGE = 1.0
_DEFAULT_REVOLUTE_VELOCITY = 5.0
_DEFAULT_PRISMATIC_VELOCITY = 1.0
_MIN_DEFAULT_EFFORT = 1.0
_EFFORT_GRAVITY_FACTOR = 2.0
_EFFORT_SAMPLES = 1024


@dataclass(frozen=True)
class _Entry:
    """A known robot: its URDF inside example-robot-data and how to use it."""

    urdf: str
    locked_joints: tuple[str, ...] = ()
    start: tuple[float, ...] | None = None
    goal: tuple[float, ...] | None = None
    description: str = ""


_HALF_PI = math.pi / 2
_ROBOTS: dict[str, _Entry] = {
    "two_link": _Entry(
        "ur_description/urdf/ur5_robot.urdf",
        locked_joints=("shoulder_pan_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"),
        start=(_HALF_PI, 0.0, 0.0, 0.0),
        goal=(0.0, 0.0, 0.0, 0.0),
        description="the paper's 2-link planar arm: the UR5's shoulder-lift and elbow joints",
    ),
    "double_pendulum": _Entry("double_pendulum_description/urdf/double_pendulum.urdf"),
    "double_pendulum_simple": _Entry("double_pendulum_description/urdf/double_pendulum_simple.urdf"),
    "double_pendulum_continuous": _Entry("double_pendulum_description/urdf/double_pendulum_continuous.urdf"),
    "asr_twodof": _Entry("asr_twodof_description/urdf/TwoDofs.urdf"),
    "ur3": _Entry("ur_description/urdf/ur3_robot.urdf"),
    "ur3_limited": _Entry("ur_description/urdf/ur3_joint_limited_robot.urdf"),
    "ur5": _Entry(
        "ur_description/urdf/ur5_robot.urdf",
        start=(0.0, -_HALF_PI, _HALF_PI, -_HALF_PI, -_HALF_PI, 0.0) + (0.0,) * 6,
        goal=(0.6, -1.2, 1.2, -1.6, -_HALF_PI, 0.4) + (0.0,) * 6,
    ),
    "ur5_limited": _Entry("ur_description/urdf/ur5_joint_limited_robot.urdf"),
    "ur10": _Entry("ur_description/urdf/ur10_robot.urdf"),
    "ur10_limited": _Entry("ur_description/urdf/ur10_joint_limited_robot.urdf"),
    "panda": _Entry(
        "panda_description/urdf/panda.urdf",
        locked_joints=("panda_finger_joint1", "panda_finger_joint2"),
        start=(0.0, -0.3, 0.0, -2.2, 0.0, 2.0, math.pi / 4) + (0.0,) * 7,
        goal=(0.4, -math.pi / 4, 0.2, -3 * math.pi / 4, 0.0, _HALF_PI, math.pi / 4) + (0.0,) * 7,
    ),
    "z1": _Entry("z1_description/urdf/z1.urdf", locked_joints=("jointGripper",)),
    # so100 keeps its gripper joint: its URDF names a link and a joint "gripper", which
    # pin.buildReducedModel (pin 4.1) cannot disambiguate.
    "so100": _Entry("so_arm_description/urdf/so100.urdf"),
    "so101": _Entry("so_arm_description/urdf/so101.urdf", locked_joints=("gripper",)),
    "xarm7": _Entry("xarm_description/urdf/xarm7.urdf"),
    "kinova": _Entry("kinova_description/robots/kinova.urdf"),
    "finger_edu": _Entry("finger_edu_description/robots/finger_edu.urdf"),
    "talos_arm": _Entry("talos_data/robots/talos_left_arm.urdf"),
    "baxter": _Entry("baxter_description/urdf/baxter.urdf"),
}

#: Every robot name `load_robot` knows, sorted.
ROBOT_NAMES: tuple[str, ...] = tuple(sorted(_ROBOTS))


@dataclass(frozen=True, eq=False)
class Robot:
    """A fixed-base manipulator model with its constraint sets.

    Attributes:
        name: Robot name (a key of `ROBOT_NAMES`, or the URDF file stem).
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

    @property
    def u_min(self) -> np.ndarray:
        """Lower corner of the input box U."""
        return -np.asarray(self.tau_max)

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


def example_robot_data_dir() -> Path:
    """Return the folder holding the URDFs of the installed `example-robot-data` package.

    Raises:
        FileNotFoundError: If `example-robot-data` is not installed or its robots folder is missing.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise FileNotFoundError(
            "example-robot-data is not installed; install it with `pip install example-robot-data`"
        ) from err
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():
        raise FileNotFoundError(f"example-robot-data is installed but its robots folder {root} is missing")
    return root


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
        name_or_path: A name from `ROBOT_NAMES` (e.g. `"two_link"`, `"ur5"`, `"panda"`) or the path of a
            URDF file.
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
    entry, urdf_path, name = _resolve(name_or_path)
    model = pin.buildModelFromUrdf(str(urdf_path))
    if locked_joints is not None:  # another set of joints: the entry's start and goal no longer apply
        entry = _Entry(entry.urdf, tuple(locked_joints))
    locked = entry.locked_joints
    if locked:
        model = _lock_joints(model, locked)
    _check_joints(model, name)

    q_min, q_max, notes = _position_limits(model)
    v_max, more = _velocity_limits(model, velocity_limit)
    notes += more
    tau_max, more = _effort_limits(model, q_min, q_max, effort_limit)
    notes += more

    nv = model.nv
    centre, half = (q_max + q_min) / 2, 0.9 * (q_max - q_min) / 2
    goal_state = _state(goal if goal is not None else entry.goal, nv, "goal")
    if goal_state is None:
        goal_state = np.concatenate([np.clip(np.zeros(nv), centre - half, centre + half), np.zeros(nv)])
    start_state = _state(start if start is not None else entry.start, nv, "start")
    if start_state is None:
        q_start = np.clip(goal_state[:nv] + 0.3, centre - half, centre + half)
        start_state = np.concatenate([q_start, np.zeros(nv)])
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


def _resolve(name_or_path: str | Path) -> tuple[_Entry, Path, str]:
    text = str(name_or_path)
    if text in _ROBOTS:
        entry = _ROBOTS[text]
        return entry, example_robot_data_dir() / entry.urdf, text
    if isinstance(name_or_path, Path) or text.lower().endswith(".urdf") or "/" in text:
        path = Path(text).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"URDF file {text!r} does not exist")
        return _Entry(str(path)), path, path.stem
    raise ValueError(
        f"unknown robot {text!r}: pass a URDF path or one of the example-robot-data names "
        f"{', '.join(ROBOT_NAMES)}"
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
        if kind not in _REVOLUTE | _PRISMATIC or joint.nq != 1 or joint.nv != 1:
            raise ValueError(
                f"robot {robot!r}: joint {model.names[i]!r} is a {kind} with nq={joint.nq}, nv={joint.nv}; "
                "etmpc_gym supports only 1-DoF revolute or prismatic joints with nq == nv (continuous, "
                "spherical, planar and free-flyer joints are not supported: lock them or edit the URDF)"
            )


def _is_revolute(model: pin.Model) -> np.ndarray:
    return np.array([model.joints[i].shortname() in _REVOLUTE for i in range(1, model.njoints)])


def _position_limits(model: pin.Model) -> tuple[np.ndarray, np.ndarray, list[str]]:
    q_min = np.array(model.lowerPositionLimit, dtype=float)
    q_max = np.array(model.upperPositionLimit, dtype=float)
    revolute = _is_revolute(model)
    notes = []
    for i in range(model.nq):
        if not (np.isfinite(q_min[i]) and np.isfinite(q_max[i]) and q_min[i] < q_max[i]):
            half = _DEFAULT_REVOLUTE_RANGE if revolute[i] else _DEFAULT_PRISMATIC_RANGE
            q_min[i], q_max[i] = -half, half
            notes.append(f"{model.names[i + 1]}: position limits defaulted to [{-half:.4g}, {half:.4g}]")
    return q_min, q_max, notes


def _per_joint(value: float | Sequence[float], n: int, what: str) -> np.ndarray:
    array = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy() if np.ndim(value) == 0 else None
    if array is None:
        array = np.asarray(value, dtype=float)
        if array.shape != (n,):
            raise ValueError(f"{what} must be a scalar or have shape ({n},), got shape {array.shape}")
    if not np.all(np.isfinite(array)) or np.any(array <= 0):
        raise ValueError(f"{what} must be finite and > 0, got {array}")
    return array


def _velocity_limits(
    model: pin.Model, override: float | Sequence[float] | None
) -> tuple[np.ndarray, list[str]]:
    if override is not None:
        return _per_joint(override, model.nv, "velocity_limit"), []
    v_max = np.array(model.velocityLimit, dtype=float)
    revolute = _is_revolute(model)
    notes = []
    for i in range(model.nv):
        if not (np.isfinite(v_max[i]) and v_max[i] > 0):
            v_max[i] = _DEFAULT_REVOLUTE_VELOCITY if revolute[i] else _DEFAULT_PRISMATIC_VELOCITY
            notes.append(f"{model.names[i + 1]}: velocity limit defaulted to {v_max[i]:.4g}")
    return v_max, notes


def _effort_limits(
    model: pin.Model, q_min: np.ndarray, q_max: np.ndarray, override: float | Sequence[float] | None
) -> tuple[np.ndarray, list[str]]:
    if override is not None:
        return _per_joint(override, model.nv, "effort_limit"), []
    tau_max = np.array(model.effortLimit, dtype=float)
    missing = ~(np.isfinite(tau_max) & (tau_max > 0))
    if not missing.any():
        return tau_max, []
    holding = _max_gravity_torque(model, q_min, q_max)
    notes = []
    for i in map(int, np.flatnonzero(missing)):
        tau_max[i] = max(_MIN_DEFAULT_EFFORT, math.ceil(10 * _EFFORT_GRAVITY_FACTOR * holding[i]) / 10)
        notes.append(
            f"{model.names[i + 1]}: effort limit defaulted to {tau_max[i]:.4g} "
            f"(2x the largest gravity torque {holding[i]:.3g})"
        )
    return tau_max, notes


def _max_gravity_torque(model: pin.Model, q_min: np.ndarray, q_max: np.ndarray) -> np.ndarray:
    data = model.createData()
    samples = np.random.default_rng(0).uniform(q_min, q_max, size=(_EFFORT_SAMPLES, model.nq))
    largest = np.zeros(model.nv)
    for q in samples:
        largest = np.maximum(largest, np.abs(pin.computeGeneralizedGravity(model, data, q)))
    return largest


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
