"""The feedback tube designed over a task's goal set (`MPCSettings(feedback_goal_region=GoalRegion(...))`).

Without a goal region the tube's regions are made about ONE start and goal (`etmpc_gym.mpc.tube_search`):
`X_R`'s positions span the robot's start and goal widened by the margin, and `U_R` is a box about the goal's
gravity torque. A goal-conditioned task (`etmpc_gym.tasks.TaskSampler`) moves the goal every episode
(`RobustNMPC.set_goal`); a goal whose gravity torque lies outside `U_R` (or whose position lies outside
`X_R`) is not an equilibrium the OCP can hold, and every solve fails. With a `GoalRegion` the regions cover
the whole goal set instead (`GoalSetRegionData`, the drop-in for `TubeRegionData` that the search takes):

- **positions**: the box spanning the goal box, the start box and the robot's own goal, widened by
  the searched (or given) `position_margin` and clipped to `X`;
- **velocities**: the searched fraction of `X`'s, per joint at least `TRAVEL_FACTOR` times the speed
  that covers the region's largest start-to-goal distance (`GoalRegion.travel`) within the horizon, in
  the velocity box left after the largest tightening the tube may take (`max_tightening` of it): a goal
  switch must leave the OCP a solution;
- **inputs**: `U_R = [g_lo - h, g_hi + h]` clipped to `U`, with `[g_lo, g_hi]` the range of the gravity
  torques over the goal box (`gravity_range`) and `h` the feedback's room (the acceleration budget's
  torque `a / (M^-1)_ii` at the robot's own goal, or `feedback_input_fraction` times half of `U`);
- **the fit bound** takes the worst goal of the set: the margins of the goal box (at rest) to `X_R` and of
  the gravity range to `U_R`, per coordinate.

The gravity range is an estimate, not an enclosure: the extremes of dense seeded samples of the box (its
corners included up to `CORNER_MAX_NQ` joints), each joint's extremes then raised by a projected-gradient
ascent (pinocchio's analytical `dg/dq`) from the best samples (`etmpc_gym.mpc.tube_gravity`, whose
`gravity_range` and `CORNER_MAX_NQ` this module re-exports). `goal_guard` (`etmpc_gym.mpc.tube_guards`,
re-exported here, as `reference_guard` and `ReferenceGuard`) turns a designed NMPC into the
check the task sampler applies (`TaskSampler.set_admissible`): a goal's position must lie in `X_R` shrunk
by the tube's largest state radius and its gravity torque in `U_R` shrunk by the largest input radius, so
a goal the estimate missed is rejected rather than solved for.

**Tracking** (`SweepRegion`, `sweep_region(sampler)`): a tracked reference never rests, so the region is
the one the task's references sweep for all time (`etmpc_gym.tasks.TaskSampler.sweep`: positions, speeds,
accelerations), and `SweepRegionData` holds its states and torques: the velocity box is the speeds plus
the searched fraction of `X`'s, the torque range is the gravity range widened by `dynamic_torque_bound`
(the inertia and velocity torques the speeds and accelerations take), and the fit bound is the sweep's
worst point. `reference_guard(mpc)` is the check of a whole trajectory (`ReferenceGuard`), which the
tracking sampler applies, and of every reference window the environment solves for.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from etmpc_gym.mpc.tube_gravity import CORNER_MAX_NQ, gravity_range
from etmpc_gym.mpc.tube_guards import CHECK_SECONDS, ReferenceGuard, goal_guard, reference_guard
from etmpc_gym.mpc.tube_search import TRAVEL_FACTOR, TubeChoice, TubeRegionData

__all__ = [
    "CHECK_SECONDS",
    "CORNER_MAX_NQ",
    "GoalRegion",
    "GoalSetRegionData",
    "ReferenceGuard",
    "SweepRegion",
    "SweepRegionData",
    "dynamic_torque_bound",
    "goal_guard",
    "goal_region",
    "goal_set_data",
    "gravity_range",
    "reference_guard",
    "sweep_region",
]


def _box(value: Any, name: str) -> tuple[float, ...]:
    try:
        array = None if isinstance(value, str) else np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        array = None
    if array is None or array.ndim != 1 or array.size == 0 or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be a non-empty 1-D sequence of finite numbers (rad), got {value!r}")
    return tuple(float(v) for v in array)


@dataclass(frozen=True)
class GoalRegion:
    """The goals (at rest) and starts a goal-conditioned task draws, in joint positions (rad).

    Attributes:
        low: Lower corner of the goal box, `(nq,)`.
        high: Upper corner of the goal box.
        start_low: Lower corner of the start box (starts at rest); `None`: the goal box.
        start_high: Its upper corner (given with `start_low`).
        travel: Per joint, the largest distance from a start (or the previous goal) to a goal (rad): the
            velocity region lets it be covered within the horizon. `None`: the span of the boxes.
        samples: Samples of the gravity range (>= 1).
        seed: Their seed.

    Raises:
        ValueError: A corner that is not a finite vector, corners of different lengths, `low > high`,
            only one of the start corners, a negative or non-finite `travel`, `samples < 1`.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    start_low: tuple[float, ...] | None = None
    start_high: tuple[float, ...] | None = None
    travel: tuple[float, ...] | None = None
    samples: int = 512
    seed: int = 0

    def __post_init__(self) -> None:
        low, high = _box(self.low, "GoalRegion.low"), _box(self.high, "GoalRegion.high")
        if len(low) != len(high):
            raise ValueError(
                f"GoalRegion.low and high must have the same length, got {len(low)}, {len(high)}"
            )
        if (self.start_low is None) != (self.start_high is None):
            raise ValueError("GoalRegion.start_low and start_high must be given together (or neither)")
        boxes = [("", low, high)]
        if self.start_low is not None:
            s_lo, s_hi = (
                _box(self.start_low, "GoalRegion.start_low"),
                _box(self.start_high, "GoalRegion.start_high"),
            )
            if not len(s_lo) == len(s_hi) == len(low):
                raise ValueError(f"GoalRegion's start corners must have {len(low)} entries like low and high")
            object.__setattr__(self, "start_low", s_lo)
            object.__setattr__(self, "start_high", s_hi)
            boxes.append(("start_", s_lo, s_hi))
        for prefix, lo, hi in boxes:
            if any(a > b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"GoalRegion.{prefix}low must be <= {prefix}high per joint, got {lo}, {hi}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        if self.travel is not None:
            travel = np.broadcast_to(np.asarray(self.travel, dtype=float), (len(low),))
            if not (np.all(np.isfinite(travel)) and np.all(travel >= 0)):
                raise ValueError(f"GoalRegion.travel must be finite and >= 0 (rad), got {self.travel!r}")
            object.__setattr__(self, "travel", tuple(float(t) for t in travel))
        samples = self.samples
        if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples < 1:
            raise ValueError(f"GoalRegion.samples must be an integer >= 1, got {samples!r}")
        seed = self.seed
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"GoalRegion.seed must be an integer >= 0, got {seed!r}")
        object.__setattr__(self, "samples", int(samples))
        object.__setattr__(self, "seed", int(seed))

    @classmethod
    def coerce(cls, value: Any) -> GoalRegion | None:
        """`None`, a `GoalRegion`, or one from a mapping of its fields (what configuration files give).

        A mapping with `speed` or `acceleration` makes a `SweepRegion` (a tracking task's).

        Raises:
            TypeError: Anything else, or a mapping with keys that are not fields.
        """
        if value is None or isinstance(value, GoalRegion):
            return value
        if isinstance(value, Mapping):
            if cls is GoalRegion and {"speed", "acceleration"} & set(value):
                cls = SweepRegion
            fields = set(cls.__dataclass_fields__)
            unknown = sorted(str(k) for k in value if k not in fields)
            if unknown:
                raise TypeError(
                    f"feedback_goal_region: unknown GoalRegion fields {unknown}: its fields are "
                    f"{sorted(fields)}"
                )
            try:
                return cls(**value)
            except (TypeError, ValueError) as err:  # a missing field, or a bad value: name the setting
                raise type(err)(f"feedback_goal_region: {err}") from None
        raise TypeError(
            "feedback_goal_region must be None, a GoalRegion (etmpc_gym.mpc.tube_goal_set) or a "
            f"mapping of its fields, got {type(value).__name__}"
        )

    @property
    def nq(self) -> int:
        """Number of joints."""
        return len(self.low)

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """The box spanning the goal box and the start box."""
        lo, hi = np.array(self.low), np.array(self.high)
        if self.start_low is not None:
            lo, hi = np.minimum(lo, self.start_low), np.maximum(hi, self.start_high)
        return lo, hi

    def travel_distance(self) -> np.ndarray:
        """Per joint, the largest start-to-goal distance (`travel`, or the span of `positions()`)."""
        if self.travel is not None:
            return np.array(self.travel)
        lo, hi = self.positions()
        return hi - lo


@dataclass(frozen=True)
class SweepRegion(GoalRegion):
    """The region a tracking task's references sweep: positions, speeds and accelerations (per joint).

    A `GoalRegion` whose box is the references' positions (`low`, `high`, over all time), with the
    largest speed and acceleration of a reference per joint: the tube's regions then hold every state
    and input of every reference (`SweepRegionData`). `etmpc_gym.mpc.tube_goal_set.sweep_region` makes
    it from a tracking `TaskSampler`.

    Attributes (besides `GoalRegion`'s; `travel` defaults to 0, the episodes start on their reference):
        speed: Per joint, the largest `|v_ref|` (rad/s).
        acceleration: Per joint, the largest `|dv_ref/dt|` (rad/s^2).

    Raises:
        ValueError: As `GoalRegion`'s, or a speed or acceleration that is not a finite vector >= 0 of the
            region's length.
    """

    speed: tuple[float, ...] = ()
    acceleration: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.travel is None:
            object.__setattr__(self, "travel", (0.0,) * len(np.atleast_1d(self.low)))
        super().__post_init__()
        for name in ("speed", "acceleration"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (self.nq,) or not (np.all(np.isfinite(value)) and np.all(value >= 0)):
                raise ValueError(
                    f"SweepRegion.{name} must be {self.nq} finite values >= 0 (one per joint), "
                    f"got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, tuple(float(v) for v in value))


@dataclass(frozen=True)
class GoalSetRegionData(TubeRegionData):
    """`TubeRegionData` over a goal set (module docstring): the search's regions cover every goal of it.

    Attributes (besides `TubeRegionData`'s, whose goal and start stay the robot's own: the terminal set
    and the metric are made there):
        goal_low: Lower corner of the goal box, with the robot's own goal (`(nq,)`).
        goal_high: Its upper corner.
        position_low: Lower corner of the positions the region spans (goals, starts, the robot's own goal).
        position_high: Its upper corner.
        travel: Per joint, the largest start-to-goal distance (rad) over `1 - max_tightening`.
        gravity_low: Lower end of the gravity range over the goal box, with the robot's own goal's.
        gravity_high: Its upper end.
    """

    goal_low: np.ndarray = None  # type: ignore[assignment]
    goal_high: np.ndarray = None  # type: ignore[assignment]
    position_low: np.ndarray = None  # type: ignore[assignment]
    position_high: np.ndarray = None  # type: ignore[assignment]
    travel: np.ndarray = None  # type: ignore[assignment]
    gravity_low: np.ndarray = None  # type: ignore[assignment]
    gravity_high: np.ndarray = None  # type: ignore[assignment]

    def state_region(self, choice: TubeChoice) -> tuple[np.ndarray, np.ndarray]:
        """`X_R`: the positions widened by the margin (inside `X`), a fraction of the velocities."""
        nq = self.nq
        lo, hi = self.x_min.copy(), self.x_max.copy()
        if math.isfinite(choice.position_margin):
            lo[:nq] = np.maximum(lo[:nq], self.position_low - choice.position_margin)
            hi[:nq] = np.minimum(hi[:nq], self.position_high + choice.position_margin)
        middle = (self.x_min[nq:] + self.x_max[nq:]) / 2
        full = (self.x_max[nq:] - self.x_min[nq:]) / 2
        half = choice.velocity_fraction * full
        if self.horizon_time > 0:
            half = np.minimum(full, np.maximum(half, TRAVEL_FACTOR * self.travel / self.horizon_time))
        lo[nq:], hi[nq:] = middle - half, middle + half
        return lo, hi

    def _room(self, choice: TubeChoice) -> np.ndarray:
        """The feedback's torque room beyond the gravity range, per joint."""
        width = self.u_max - self.u_min
        if self.input_fraction is not None:
            return np.broadcast_to(self.input_fraction, width.shape) * width / 2
        if not math.isfinite(choice.acceleration):
            return width.astype(float)
        return choice.acceleration / np.diag(np.linalg.inv(self.mass_matrix))

    def input_region(self, choice: TubeChoice) -> tuple[np.ndarray, np.ndarray]:
        """`U_R = [g_lo - room, g_hi + room]` inside `U`."""
        room = self._room(choice)
        return np.maximum(self.u_min, self.gravity_low - room), np.minimum(
            self.u_max, self.gravity_high + room
        )

    def input_fraction_for(self, choice: TubeChoice) -> np.ndarray:
        """`U_R`'s size relative to `U` per joint (for the design's record)."""
        u_lo, u_hi = self.input_region(choice)
        return (u_hi - u_lo) / (self.u_max - self.u_min)

    def goal_margins(
        self, x_lo: np.ndarray, x_hi: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The worst goal's margins: of the goal box (at rest) to `X_R`, of the gravity range to `U_R`."""
        nq = self.nq
        state = np.minimum(self.x_goal - x_lo, x_hi - self.x_goal)
        state[:nq] = np.minimum(self.goal_low - x_lo[:nq], x_hi[:nq] - self.goal_high)
        return state, np.minimum(self.gravity_low - u_lo, u_hi - self.gravity_high)


@dataclass(frozen=True)
class SweepRegionData(GoalSetRegionData):
    """`GoalSetRegionData` over a tracking task's sweep (`SweepRegion`): its references are not at rest.

    `gravity_low` and `gravity_high` hold the range of the references' torques (the gravity range over
    the positions widened by `dynamic_torque_bound`), and the velocity region holds their speeds: per
    joint its half width is the speed plus the searched fraction of `X`'s (at most `X`'s), so that the
    fastest reference keeps the margin a goal at rest would have. The fit bound takes the worst point of
    the sweep: its positions' and speeds' margins to `X_R`, its torques' to `U_R`. Unlike a goal set's,
    the regions follow the search's per-joint scales (`TubeChoice.input_scale`, `velocity_scale`), so
    that its relief can widen the joint whose margin binds.

    Attributes (besides `GoalSetRegionData`'s):
        speed: Per joint, the references' largest speed (rad/s).
        rules: The version of the rules above (the design cache's key holds the data's fields).
    """

    speed: np.ndarray = None  # type: ignore[assignment]
    rules: int = 1

    def state_region(self, choice: TubeChoice) -> tuple[np.ndarray, np.ndarray]:
        """`X_R`: the positions widened by the margin (inside `X`), the speeds plus a fraction of `X`'s."""
        nq = self.nq
        lo, hi = GoalSetRegionData.state_region(self, choice)
        middle = (self.x_min[nq:] + self.x_max[nq:]) / 2
        full = (self.x_max[nq:] - self.x_min[nq:]) / 2
        room = choice.velocity_fraction * full
        if choice.velocity_scale is not None:
            room = room * np.asarray(choice.velocity_scale, dtype=float)
        half = np.minimum(full, self.speed + room)
        lo[nq:], hi[nq:] = middle - half, middle + half
        return lo, hi

    def _room(self, choice: TubeChoice) -> np.ndarray:
        """As `GoalSetRegionData`'s, times the choice's per-joint `input_scale` (the search's relief)."""
        room = GoalSetRegionData._room(self, choice)
        if choice.input_scale is None or self.input_fraction is not None:
            return room
        return room * np.asarray(choice.input_scale, dtype=float)

    def goal_margins(
        self, x_lo: np.ndarray, x_hi: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The sweep's worst margins: of its positions and speeds to `X_R`, of its torques to `U_R`."""
        nq = self.nq
        state, inputs = GoalSetRegionData.goal_margins(self, x_lo, x_hi, u_lo, u_hi)
        state[nq:] = np.minimum(x_hi[nq:] - self.speed, -self.speed - x_lo[nq:])
        return state, inputs


def dynamic_torque_bound(
    model: Any,
    low: np.ndarray,
    high: np.ndarray,
    speed: np.ndarray,
    acceleration: np.ndarray,
    *,
    samples: int = 256,
    seed: int = 0,
) -> np.ndarray:
    """Per joint, a bound of `|M(q) a + C(q, v) v|` over `q` in `[low, high]`, `|v| <= speed`, `|a| <= acc`.

    At each of `samples` seeded positions of the box (with its centre) the bound is exact in `a` and an
    upper bound in `v`: `sum_j |M_ij| acc_j + sum_jk |Q_i,jk| speed_j speed_k`, with `v' Q_i v` the
    velocity torques `rnea(q, v, 0) - g(q)` (a quadratic form, its coefficients by polarisation). Over
    `q` it is the largest of the samples: an estimate, as `gravity_range` is (`reference_guard` rejects
    the references it misses).

    Raises:
        ValueError: Corners, speeds or accelerations that are not finite `(nq,)` vectors (>= 0 for the
            last two), or `low > high`.
    """
    import pinocchio as pin

    nq = model.nq
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    speed, acceleration = np.asarray(speed, dtype=float), np.asarray(acceleration, dtype=float)
    for name, value in (("low", low), ("high", high), ("speed", speed), ("acceleration", acceleration)):
        if value.shape != (nq,) or not np.all(np.isfinite(value)):
            raise ValueError(f"{name} must be a finite ({nq},) vector, got {value!r}")
    if np.any(low > high) or np.any(speed < 0) or np.any(acceleration < 0):
        raise ValueError("need low <= high, speed >= 0 and acceleration >= 0 per joint")
    data = model.createData()
    rng = np.random.default_rng(seed)
    points = np.vstack([rng.uniform(low, high, (int(samples), nq)), (low + high) / 2])
    zero = np.zeros(nq)
    eye = np.eye(nq)
    bound = np.zeros(nq)
    for q in points:
        g = np.array(pin.rnea(model, data, q, zero, zero))
        M = np.array(pin.crba(model, data, q))
        M = np.triu(M) + np.triu(M, 1).T
        h = np.array([pin.rnea(model, data, q, e, zero) - g for e in eye])  # h[j] = Q_jj (per joint i)
        coriolis = np.abs(h.T) @ (speed * speed)
        for j in range(nq):
            for k in range(j + 1, nq):
                both = np.array(pin.rnea(model, data, q, eye[j] + eye[k], zero)) - g
                cross = (both - h[j] - h[k]) / 2  # Q_i,jk for every i
                coriolis += 2 * np.abs(cross) * speed[j] * speed[k]
        bound = np.maximum(bound, np.abs(M) @ acceleration + coriolis)
    return bound


def goal_set_data(
    data: TubeRegionData, region: GoalRegion, robot: Any, max_tightening: float = 0.5
) -> GoalSetRegionData:
    """The regions' data over `region` (module docstring), from the robot's single-goal `data`.

    The travel is divided by `1 - max_tightening`: the tube may take up to that fraction of the velocity
    box's margin at a goal at rest, and the plan to a new goal must still cover the distance within the
    horizon in the box it leaves (else the first solve after a goal switch has no solution).

    Raises:
        ValueError: The region has another number of joints than the robot, leaves its position limits, or
            its gravity range leaves `U` (no goal there is an equilibrium the inputs can hold).
    """
    nq = data.nq
    if region.nq != nq:
        raise ValueError(f"feedback_goal_region has {region.nq} joints, the robot {nq}")
    pos_lo, pos_hi = region.positions()
    q_min, q_max = data.x_min[:nq], data.x_max[:nq]
    outside = np.flatnonzero((pos_lo < q_min) | (pos_hi > q_max))
    if outside.size:
        raise ValueError(
            f"feedback_goal_region leaves the position limits [{q_min[outside]}, {q_max[outside]}] at "
            f"joint(s) {outside.tolist()}: its boxes must lie inside X"
        )
    goal_lo = np.minimum(np.array(region.low), data.x_goal[:nq])
    goal_hi = np.maximum(np.array(region.high), data.x_goal[:nq])
    g_lo, g_hi = gravity_range(
        robot.model, np.array(region.low), np.array(region.high), samples=region.samples, seed=region.seed
    )
    sweep = isinstance(region, SweepRegion)
    if sweep:  # the references' torques: gravity plus what their speeds and accelerations take
        extra = dynamic_torque_bound(
            robot.model,
            np.array(region.low),
            np.array(region.high),
            np.array(region.speed),
            np.array(region.acceleration),
            samples=max(1, region.samples // 2),
            seed=region.seed,
        )
        g_lo, g_hi = g_lo - extra, g_hi + extra
    g_lo, g_hi = np.minimum(g_lo, data.u_goal), np.maximum(g_hi, data.u_goal)
    bad = np.flatnonzero((g_lo <= data.u_min) | (g_hi >= data.u_max))
    if bad.size:
        what = "the references' torques over" if sweep else "the gravity torques over"
        raise ValueError(
            f"{what} feedback_goal_region reach [{g_lo[bad]}, {g_hi[bad]}] at joint(s) "
            f"{bad.tolist()}, outside the input limits [{data.u_min[bad]}, {data.u_max[bad]}]: restrict "
            "the region"
        )
    own_goal = data.x_goal[:nq]  # the terminal set and the metric are designed there
    fields = {k: getattr(data, k) for k in TubeRegionData.__dataclass_fields__}
    common = {
        "goal_low": goal_lo,
        "goal_high": goal_hi,
        "position_low": np.minimum(pos_lo, own_goal),
        "position_high": np.maximum(pos_hi, own_goal),
        "travel": region.travel_distance() / (1.0 - max_tightening),
        "gravity_low": g_lo,
        "gravity_high": g_hi,
    }
    if sweep:
        speed = np.array(region.speed)
        v_half = (data.x_max[nq:] - data.x_min[nq:]) / 2
        fast = np.flatnonzero(speed >= v_half)
        if fast.size:
            raise ValueError(
                f"the references' speeds {speed[fast]} at joint(s) {fast.tolist()} reach the velocity limits "
                f"{v_half[fast]}: restrict the sweep (a smaller amplitude or frequency)"
            )
        return SweepRegionData(**fields, **common, speed=speed)
    return GoalSetRegionData(**fields, **common)


def goal_region(sampler: Any) -> GoalRegion:
    """The `GoalRegion` of a reaching `etmpc_gym.tasks.TaskSampler`: its workspace box at no tightening.

    Starts and goals are drawn in the box; a goal lies within `reach` of its start (or the previous goal).

    Raises:
        ValueError: The sampler tracks a trajectory (its references move and need more than gravity).
    """
    if sampler.mode != "reach":
        raise ValueError(
            f"a goal region covers goals at rest (task='reach'), not task={sampler.mode!r}: a tracked "
            "trajectory's inputs include its accelerations' torques"
        )
    low, high = sampler.workspace(0.0)
    travel = np.minimum(high - low, sampler.reach)
    return GoalRegion(tuple(low), tuple(high), travel=tuple(travel))


def sweep_region(sampler: Any) -> SweepRegion:
    """The `SweepRegion` of a tracking `etmpc_gym.tasks.TaskSampler`: its `sweep()` at no tightening.

    One design per environment, before any episode: the sampler's bounds on the centres, amplitudes and
    frequencies give the box every reference stays in, and its speeds and accelerations.

    Raises:
        ValueError: The sampler draws goals at rest (`goal_region` is theirs).
    """
    if sampler.mode != "track":
        raise ValueError(
            f"a sweep region covers tracked references (task='track'), not task={sampler.mode!r}"
        )
    low, high, speed, acceleration = sampler.sweep(0.0)
    return SweepRegion(tuple(low), tuple(high), speed=tuple(speed), acceleration=tuple(acceleration))
