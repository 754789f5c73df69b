"""The feedback tube that designs itself: a search over metric, gains and design region.

`MPCSettings(tightening="feedback")` needs, besides the gain law of `etmpc_gym.mpc.tube`, four choices
that decide whether the closed loop contracts and how large the robust bound is. Each is a setting; one
left at `None` is searched here (an explicit value wins):

- **the metric** `P = kron(P_1, S)` (`feedback_metric`): `P_1` solves the scalar Lyapunov equation of the
  PD target, `S = M^p` a power of the mass matrix at the goal (`METRIC_EXPONENTS`): the identity
  (`"identity"`, `p = 0`: every joint's error weighs the same), the mass matrix (`"inertia"`, `p = 1`: the
  error's kinetic energy, so that a light wrist's error does not count as much as a heavy shoulder's) or
  its square root (`"sqrt_inertia"`: the coupling kept, the wrist's tube less elongated). All satisfy
  `P = A*' P A* + kron(diag(omega^2, 1), S)` (`A*` is per joint);
- **the gains** (`feedback_omega`): the natural frequency of the target error dynamics;
- **the state region** `X_R` (`feedback_position_margin`, `feedback_velocity_fraction`): the box of the
  start's and the goal's positions widened by the margin (`inf`: all of `X`'s positions) times the given
  fraction of `X`'s velocity box, per joint at least `TRAVEL_FACTOR` times the speed that covers the
  joint's start-to-goal distance within the horizon `N dt` (else the first plan cannot leave the start's
  neighbourhood). The RK4 map of a 7-DoF arm is far from its linearisation over its whole configuration
  space (gravity and inertia change too much within a step); the plan is kept inside `X_R`
  (the OCP's state bounds are `X_R` tightened), so the state stays there;
- **the input region** `U_R` (`feedback_acceleration`, or `feedback_input_fraction`): per joint the torque
  that accelerates the joint alone by the given amount at the goal, `a / (M^-1)_ii`, about the goal's
  input and at least 1.5 times the change of its gravity torque between start and goal (`"goal"`), or
  added on both sides of the span of the start's and the goal's gravity torques (`"span"`;
  `TubeRegionData.input_box`), at most `U`; or the box `U` with the gravity-relative band `|v - g(z)| <= h`,
  `h` the budget's torque (`"band"`, `TubeRegionData.band_half`, `etmpc_gym.mpc.tube_band`). A light
  distal link that opposite extreme torques throw across its range within one step is what breaks the
  contraction; an acceleration budget gives each joint the torque its inertia tolerates.

**The search** maximises the tube-fit bound (the largest disturbance whose limit tube keeps the goal
within `max_tightening` of its margins to `X_R` and `U_R`), a coordinate ascent over the grids below from
a middle point, each candidate screened with a rate at `e = 0`: the maximum of `SCREEN_SAMPLES` samples
(the same seed for every candidate) raised by a short ascent from the worst of them (`SCREEN_STARTS`
starts, `SCREEN_STEPS` steps; without it the screening prefers aggressive gains whose worst case the
full design then finds above 1). The best `FINALISTS` screened candidates are then designed in
full (`etmpc_gym.mpc.tube_rates.fixed_point_rate`: the falsified rate on the tube of its own radius) and
the one with the largest fit bound is kept. Per-joint scales of the budget and of the velocity box
(`TubeChoice.input_scale`, `velocity_scale`) are not a grid: `etmpc_gym.mpc.tube` widens the joint whose
margin binds the fit bound (the relief) and retreats a finalist that fails to a smaller region. Without a
contracting candidate it raises a `ValueError` that lists what was tried and the rates found.

**Two stages** (`etmpc_gym.mpc.tube.design_tube`): the first searches `METRICS` and the `"goal"` box
(`_AXES`); only when it finds no design or one that does not cover the disturbance, the extended stage
searches `EXTENDED_METRICS` and `INPUT_SHAPES` too (`_EXTENDED_AXES`), with the relief and the retreat.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

__all__ = [
    "ACCELERATIONS",
    "EXTENDED_METRICS",
    "FINALISTS",
    "INPUT_SHAPES",
    "METRICS",
    "METRIC_EXPONENTS",
    "OMEGAS",
    "POSITION_MARGINS",
    "SCREEN_SAMPLES",
    "SCREEN_STARTS",
    "SCREEN_STEPS",
    "TRAVEL_FACTOR",
    "VELOCITY_FRACTIONS",
    "TubeChoice",
    "TubeRegionData",
    "coordinate_search",
]

#: Metrics of the incremental Lyapunov function searched first (module docstring).
METRICS = ("inertia", "identity")
#: Metrics of the extended search (module docstring): `S = M^p` for the exponents below.
EXTENDED_METRICS = ("inertia", "sqrt_inertia", "identity")
#: The mass matrix's exponent in each metric's `S`.
METRIC_EXPONENTS = {"inertia": 1.0, "sqrt_inertia": 0.5, "identity": 0.0}
#: Shapes of the input region (module docstring); the first search keeps `"goal"`.
INPUT_SHAPES = ("goal", "span", "band")
#: Natural frequencies searched (rad/s).
OMEGAS = (4.5, 6.0, 8.0, 11.0, 15.0, 20.0)
#: Margins of the position region about the start and the goal searched (rad; `inf`: all of X).
POSITION_MARGINS = (math.inf, 1.0, 0.5, 0.25, 0.12)
#: Fractions of X's velocity box searched.
VELOCITY_FRACTIONS = (1.0, 0.5, 0.25, 0.12)
#: Acceleration budgets of the input region searched (rad/s^2; `inf`: all of U).
ACCELERATIONS = (math.inf, 80.0, 40.0, 20.0, 10.0, 5.0)
#: The velocity region's half width per joint is at least this times the speed that covers the joint's
#: start-to-goal distance within the horizon.
TRAVEL_FACTOR = 1.25
#: Samples of the screening rate (the same seed for every candidate).
SCREEN_SAMPLES = 64
#: Starts and iterations of the screening's short worst-case ascent from its worst samples.
SCREEN_STARTS = 4
SCREEN_STEPS = 8
#: Screened candidates ranked again with a fixed-point sampled rate (`samples // 4`); the best of them
#: is designed in full (the next on failure).
FINALISTS = 2
# Start of the coordinate ascent.
_START = {
    "metric": "inertia",
    "omega": 11.0,
    "position_margin": 0.5,
    "velocity_fraction": 0.25,
    "acceleration": 20.0,
}
# The axes of the first search, and of the extended one.
_AXES = {
    "metric": METRICS,
    "omega": OMEGAS,
    "position_margin": POSITION_MARGINS,
    "velocity_fraction": VELOCITY_FRACTIONS,
    "acceleration": ACCELERATIONS,
}
_EXTENDED_AXES = {**_AXES, "metric": EXTENDED_METRICS, "input_shape": INPUT_SHAPES}


@dataclass(frozen=True)
class TubeChoice:
    """One point of the search: the metric, the gains and the region (module docstring)."""

    metric: str
    omega: float
    position_margin: float
    velocity_fraction: float
    acceleration: float
    input_shape: str = "goal"
    input_scale: tuple[float, ...] | None = None
    velocity_scale: tuple[float, ...] | None = None

    def describe(self) -> str:
        """`metric=inertia, omega=8, ...` for messages."""
        return (
            f"metric={self.metric}, omega={self.omega:g}, position_margin={self.position_margin:g}, "
            f"velocity_fraction={self.velocity_fraction:g}, acceleration={self.acceleration:g}, "
            f"input_shape={self.input_shape}"
            + ("" if self.input_scale is None else f", input_scale={_scales(self.input_scale)}")
            + ("" if self.velocity_scale is None else f", velocity_scale={_scales(self.velocity_scale)}")
        )

    def scaled(self, kind: str, joint: int, factor: float, nq: int) -> TubeChoice:
        """This choice with joint `joint`'s `kind` (`"input"` or `"velocity"`) scale times `factor`."""
        field = f"{kind}_scale"
        scale = np.ones(nq) if getattr(self, field) is None else np.array(getattr(self, field), float)
        scale[joint] *= factor
        return replace(self, **{field: tuple(float(x) for x in scale)})


def _scales(scale: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in scale) + ")"


@dataclass(frozen=True)
class TubeRegionData:
    """What the regions are made from: the boxes, the goal and start, the inertia and gravity torques.

    Attributes:
        x_min: Lower corner of `X`.
        x_max: Upper corner of `X`.
        u_min: Lower corner of `U`.
        u_max: Upper corner of `U`.
        x_goal: The goal state.
        u_goal: The goal's input (gravity torque).
        x_start: The start state (the position region spans it and the goal).
        u_start: The gravity torque at the start.
        mass_matrix: `M(q_goal)`, `(nq, nq)`.
        input_fraction: An explicit `feedback_input_fraction` (then the acceleration is not searched),
            else `None`.
        horizon_time: `N dt` (s): the velocity region lets each joint cover its start-to-goal distance
            within it (`TRAVEL_FACTOR` times over), so that the first plan can reach the goal's
            neighbourhood; 0 for none.
    """

    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray
    x_start: np.ndarray
    u_start: np.ndarray
    mass_matrix: np.ndarray
    input_fraction: np.ndarray | None = None
    horizon_time: float = 0.0

    @property
    def nq(self) -> int:
        """Number of joints."""
        return self.u_min.size

    def state_region(self, choice: TubeChoice) -> tuple[np.ndarray, np.ndarray]:
        """`X_R`: positions spanning start and goal widened by the margin, a fraction of the velocities."""
        nq = self.nq
        lo, hi = self.x_min.copy(), self.x_max.copy()
        if math.isfinite(choice.position_margin):
            q_lo = np.minimum(self.x_start[:nq], self.x_goal[:nq]) - choice.position_margin
            q_hi = np.maximum(self.x_start[:nq], self.x_goal[:nq]) + choice.position_margin
            lo[:nq], hi[:nq] = np.maximum(lo[:nq], q_lo), np.minimum(hi[:nq], q_hi)
        middle = (self.x_min[nq:] + self.x_max[nq:]) / 2
        full = (self.x_max[nq:] - self.x_min[nq:]) / 2
        half = choice.velocity_fraction * full
        if choice.velocity_scale is not None:
            half = half * np.asarray(choice.velocity_scale, dtype=float)
        if self.horizon_time > 0:
            travel = np.abs(self.x_goal[:nq] - self.x_start[:nq]) / self.horizon_time
            half = np.minimum(full, np.maximum(half, TRAVEL_FACTOR * travel))
        lo[nq:], hi[nq:] = middle - half, middle + half
        return lo, hi

    def input_fraction_for(self, choice: TubeChoice) -> np.ndarray:
        """`U_R`'s size relative to `U` per joint (the explicit fraction, or the acceleration budget's)."""
        return self.input_box(choice)[0]

    def input_box(self, choice: TubeChoice) -> tuple[np.ndarray, np.ndarray]:
        """`U_R` as its size relative to `U` per joint and its centre (`tube_region.input_region`).

        An explicit fraction or an infinite budget is centred on the goal's input. Otherwise the budget's
        torque per joint is `h = a / (M^-1)_ii`, and the box is (`choice.input_shape`)

        - `"goal"`: centred on the goal's input, half width `h`, at least 1.5 times the change of the
          joint's gravity torque between start and goal;
        - `"span"`: the span of the start's and the goal's gravity torques widened by `h` on each side.
          The torque a joint needs to hold the arm moves along that span while the net torque that
          accelerates it (what the rate grows with) stays within `h` of it; a shoulder that lifts the arm
          gets the span plus the budget instead of three times the span.
        """
        width = self.u_max - self.u_min
        if self.input_fraction is not None:
            return np.broadcast_to(self.input_fraction, self.u_min.shape).astype(float), self.u_goal
        if not math.isfinite(choice.acceleration) or choice.input_shape == "band":
            return np.ones_like(width), self.u_goal
        inverse = np.diag(np.linalg.inv(self.mass_matrix))
        half = choice.acceleration / inverse
        if choice.input_scale is not None:
            half = half * np.asarray(choice.input_scale, dtype=float)
        if choice.input_shape == "span":
            lo = np.minimum(self.u_start, self.u_goal) - half
            hi = np.maximum(self.u_start, self.u_goal) + half
            return np.clip((hi - lo) / width, 1e-6, 1.0), (lo + hi) / 2
        if choice.input_shape != "goal":
            raise ValueError(f"input_shape must be one of {INPUT_SHAPES}, got {choice.input_shape!r}")
        half = np.maximum(half, 1.5 * np.abs(self.u_start - self.u_goal))
        return np.clip(2 * half / width, 1e-6, 1.0), self.u_goal

    def band_half(self, choice: TubeChoice) -> np.ndarray | None:
        """`h` of the gravity-relative band `|v - g(z)| <= h` (`input_shape="band"`), else `None`.

        The budget's torque `a / (M^-1)_ii` per joint (times `input_scale`), at most `U`'s half width;
        `None` too for an explicit input fraction or an infinite budget (the box is then `U_R`).
        """
        if choice.input_shape != "band" or self.input_fraction is not None:
            return None
        if not math.isfinite(choice.acceleration):
            return None
        half = choice.acceleration / np.diag(np.linalg.inv(self.mass_matrix))
        if choice.input_scale is not None:
            half = half * np.asarray(choice.input_scale, dtype=float)
        return np.minimum(half, (self.u_max - self.u_min) / 2)

    def input_region(self, choice: TubeChoice) -> tuple[np.ndarray, np.ndarray]:
        """`U_R`: the box of `input_box(choice)` inside `U` (`tube_region.input_region`)."""
        from etmpc_gym.mpc.tube_region import input_region

        fraction, centre = self.input_box(choice)
        return input_region(self.u_min, self.u_max, fraction, centre)

    def goal_margins(
        self, x_lo: np.ndarray, x_hi: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The goal's margins to `X_R` and `U_R` per coordinate (a goal set's: `tube_goal_set`)."""
        return (
            np.minimum(self.x_goal - x_lo, x_hi - self.x_goal),
            np.minimum(self.u_goal - u_lo, u_hi - self.u_goal),
        )

    def metric_weight(self, choice: TubeChoice) -> np.ndarray:
        """`S = M^p` of `P = kron(P_1, S)` (`METRIC_EXPONENTS`), normalised to `trace(S) = nq`."""
        if choice.metric not in METRIC_EXPONENTS:
            raise ValueError(f"metric must be one of {METRICS}, got {choice.metric!r}")
        exponent = METRIC_EXPONENTS[choice.metric]
        if exponent == 0:
            return np.eye(self.nq)
        M = (self.mass_matrix + self.mass_matrix.T) / 2
        if exponent == 1:
            return M * self.nq / np.trace(M)
        w, V = np.linalg.eigh(M)
        S = (V * w**exponent) @ V.T
        S = (S + S.T) / 2
        return S * self.nq / np.trace(S)


def coordinate_search(
    evaluate: Callable[[TubeChoice], float],
    pinned: dict[str, object],
    *,
    sweeps: int = 2,
    extended: bool = False,
) -> list[tuple[float, TubeChoice]]:
    """Coordinate ascent of `evaluate` over the grids, the `pinned` knobs held at their values.

    Args:
        evaluate: `choice -> score` (larger is better; memoised here).
        pinned: Knobs (field names of `TubeChoice`) with a fixed value.
        sweeps: At most this many sweeps over the axes.
        extended: Search the extended grids (the square-root metric, the input region's shape) instead
            of the first search's.

    Returns:
        Every evaluated `(score, choice)`, best first.
    """
    scores: dict[TubeChoice, float] = {}

    def score(choice: TubeChoice) -> float:
        if choice not in scores:
            scores[choice] = evaluate(choice)
        return scores[choice]

    current = TubeChoice(**{**_START, **pinned})
    score(current)
    for _ in range(sweeps):
        before = current
        for axis, values in (_EXTENDED_AXES if extended else _AXES).items():
            if axis in pinned:
                continue
            options = [replace(current, **{axis: value}) for value in values]
            best = max(options, key=lambda c: (score(c), c == current))
            if score(best) > score(current):
                current = best
        if current == before:
            break
    return sorted(((s, c) for c, s in scores.items()), key=lambda item: -item[0])


def grid_size(pinned: dict[str, object], extended: bool = False) -> int:
    """Number of points of the full grid with the `pinned` knobs fixed (for messages)."""
    axes = _EXTENDED_AXES if extended else _AXES
    return math.prod(len(v) for k, v in axes.items() if k not in pinned)
