"""What the views draw besides the arm: the goal, the reference and the plan's predicted end-effector path.

`Scene` is one frame's content; `scene_of(env)` reads it off a running torque environment (and, where a
trigger environment follows a plan, off the plan: `follow_plan`). `EndEffector` maps configurations to
end-effector positions, and `draw_overlay` paints the paths onto a frame with any camera. Pure numpy and
Pinocchio.
"""

from __future__ import annotations

import itertools
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from etmpc_gym.raster import disc, segment
from etmpc_gym.skeleton import tip_offset

__all__ = [
    "GOAL_COLOR",
    "PLAN_COLOR",
    "REFERENCE_COLOR",
    "EndEffector",
    "Scene",
    "draw_overlay",
    "follow_plan",
    "plan_states",
    "scene_of",
]

GOAL_COLOR = (44, 160, 44)
REFERENCE_COLOR = (255, 127, 14)
PLAN_COLOR = (214, 39, 40)
#: How far ahead a tracked reference is drawn (s).
REFERENCE_WINDOW = 2.0


@dataclass(frozen=True)
class Scene:
    """One frame's content.

    Attributes:
        q: The configuration drawn (the goal's if the state is not finite).
        q_goal: The goal configuration (drawn as a ghost), or None.
        goal: The goal's end-effector position `(3,)`, or None.
        reference: `(n, 3)` end-effector positions of the reference ahead (a tracking task), or None.
        plan: `(n, 3)` end-effector positions the plan predicts from now on, or None.
    """

    q: np.ndarray
    q_goal: np.ndarray | None = None
    goal: np.ndarray | None = None
    reference: np.ndarray | None = None
    plan: np.ndarray | None = None


class EndEffector:
    """End-effector positions of a model: the tip beyond its last leaf joint (as the stick figure's)."""

    def __init__(self, model: pin.Model) -> None:
        self.model, self.data = model, model.createData()
        parents = [int(p) for p in model.parents]
        leaves = [i for i in range(1, model.njoints) if i not in parents[1:]]
        self.joint = leaves[-1] if leaves else 0
        self.offset = tip_offset(model, self.joint, parents) if self.joint else np.zeros(3)

    def positions(self, qs: np.ndarray) -> np.ndarray:
        """`(n, 3)` world positions for configurations `(n, nq)`."""
        qs = np.atleast_2d(np.asarray(qs, dtype=float))
        out = np.zeros((len(qs), 3))
        for k, q in enumerate(qs):
            pin.forwardKinematics(self.model, self.data, q)
            out[k] = self.data.oMi[self.joint].act(self.offset)
        return out


def plan_states(trigger: Any) -> np.ndarray | None:
    """The states `(n, nx)` a trigger environment's plan predicts from now to its end, or None.

    Reads the trigger environment's public plan accessors (`plan`, `plan_prediction`, `plan_age`,
    `measured_state`); None when no plan is followed (before the first solve, after the local controller
    took over). Called from inside the trigger's step (the torque environment has stepped, the trigger
    has not yet advanced its plan: its measured state is still the one before the step), it starts one
    state later, so that the path always starts at the prediction for the current state.
    """
    if getattr(trigger, "plan", None) is None:
        return None
    xhat, age = trigger.plan_prediction, int(trigger.plan_age)
    torque = getattr(trigger, "torque_env", None)
    if torque is not None and not np.array_equal(torque.state, trigger.measured_state):
        age += 1
    return None if age >= len(xhat) else np.asarray(xhat[age:])


def follow_plan(env: Any) -> None:
    """Let the torque environment inside a trigger environment draw the trigger's plan.

    Sets `plan_view` of the torque environment (`env.unwrapped.torque_env`) to a callable that returns
    `plan_states` of the trigger (held weakly). A torque environment without a trigger is left alone.
    """
    trigger = getattr(env, "unwrapped", env)
    torque = getattr(trigger, "torque_env", None)
    if torque is None:
        return
    ref = weakref.ref(trigger)

    def view() -> np.ndarray | None:
        live = ref()
        return None if live is None else plan_states(live)

    torque.plan_view = view


def scene_of(env: Any, end_effector: EndEffector) -> Scene:
    """The scene of a torque environment now (`env`: a `ManipulatorEnv` or a subclass)."""
    nq = env.robot.nq
    q_goal = np.asarray(env.cost.x_goal[:nq], dtype=float)
    q = env.state[:nq]
    if not np.isfinite(q).all():  # a diverged state: show the goal alone rather than fail
        q = q_goal
    reference = None
    task = getattr(env, "task", None)
    if task is not None and task.mode == "track":
        times = env.time + env.dt * np.arange(round(REFERENCE_WINDOW / env.dt) + 1)
        reference = end_effector.positions(task.reference(env.robot, times)[0][:, :nq])
    plan = None
    view: Callable[[], np.ndarray | None] | None = getattr(env, "plan_view", None)
    states = view() if view is not None else None
    if states is not None and len(states):
        plan = end_effector.positions(np.concatenate([env.state[None, :nq], states[:, :nq]]))
    return Scene(q, q_goal, end_effector.positions(q_goal)[0], reference, plan)


def draw_overlay(
    image: np.ndarray, project: Callable[[np.ndarray], np.ndarray], scene: Scene, size: float
) -> None:
    """Paint the scene's goal, reference and plan onto `image` in place.

    Args:
        image: An RGB frame.
        project: World points `(n, 3)` to pixel coordinates `(n, 2)` (columns, rows).
        scene: What to draw.
        size: The frame's smaller side in pixels (line widths scale with it).
    """
    r = max(1.0, 0.005 * size)
    if scene.reference is not None and len(scene.reference) > 1:
        px = project(scene.reference)
        for k in range(0, len(px) - 1, 2):  # dashed
            segment(image, px[k], px[k + 1], r, REFERENCE_COLOR)
    if scene.plan is not None and len(scene.plan) > 1:
        px = project(scene.plan)
        for a, b in itertools.pairwise(px):
            segment(image, a, b, r, PLAN_COLOR)
        for point in px[1:]:
            disc(image, point, 1.6 * r, PLAN_COLOR)
    if scene.goal is not None:
        (u, v), k = project(scene.goal[None])[0], 3.5 * r
        segment(image, (u - k, v - k), (u + k, v + k), 0.8 * r, GOAL_COLOR)
        segment(image, (u - k, v + k), (u + k, v - k), 0.8 * r, GOAL_COLOR)
