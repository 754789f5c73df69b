"""`render()` of the torque environments (and so of the trigger environments, which render theirs).

`render_env(env)` draws the environment's current frame in its `render_mode`, with the renderer it was
made with (`renderer=`):

- `"rgb_array"`, `renderer="stick"` (the default): the stick figure with the goal as a ghost
  (`etmpc_gym.rendering`), pure numpy, a few milliseconds a frame;
- `"rgb_array"`, `renderer="mesh"`: the robot's own meshes off screen (`etmpc_gym.viewer.mesh_renderer`),
  with the goal's ghost and end-effector position, the reference ahead and the plan's predicted
  end-effector path (where a trigger environment follows a plan);
- `"human"`: the same scene, live in a browser (`etmpc_gym.viewer.human`, the `viewer` extra); the
  environment updates it at every reset and step and `render()` returns None, as Gymnasium specifies.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["Rendering", "close_view", "render_env"]


class _StickView:
    def __init__(self, env: Any) -> None:
        from etmpc_gym.rendering import StickFigureRenderer

        self.renderer = StickFigureRenderer(env.robot.model, env._width, env._height)

    def draw(self, env: Any) -> np.ndarray:
        nq = env.robot.nq
        q = env._state[:nq]
        if not np.isfinite(q).all():  # a diverged state: show the goal alone rather than fail
            q = env.cost.x_goal[:nq]
        return self.renderer.render(q, env.cost.x_goal[:nq])


class _MeshView:
    def __init__(self, env: Any) -> None:
        from etmpc_gym.viewer.mesh_renderer import MeshRenderer
        from etmpc_gym.viewer.scene import EndEffector

        self.renderer = MeshRenderer(env.robot, env._width, env._height)
        self.end_effector = EndEffector(env.robot.model)

    def draw(self, env: Any) -> np.ndarray:
        from etmpc_gym.viewer.scene import scene_of

        scene = scene_of(env, self.end_effector)
        return self.renderer.render(scene.q, scene.q_goal, scene)


class _HumanView:
    def __init__(self, env: Any) -> None:
        from etmpc_gym.viewer.human import MeshcatViewer

        self.viewer = MeshcatViewer(env.robot, getattr(env, "viewer_url", None))
        self.end_effector = self.viewer.end_effector

    def draw(self, env: Any) -> None:
        from etmpc_gym.viewer.scene import scene_of

        self.viewer.show(scene_of(env, self.end_effector))

    def close(self) -> None:
        self.viewer.close()


def render_env(env: Any) -> np.ndarray | None:
    """The frame of `env` (a `ManipulatorEnv`) in its render mode; see the module docstring."""
    if env.render_mode is None:
        gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to make()")
        return None
    if env._renderer is None:
        if env.render_mode == "human":
            env._renderer = _HumanView(env)
        else:
            env._renderer = _MeshView(env) if env._renderer_kind == "mesh" else _StickView(env)
    return env._renderer.draw(env)


def close_view(env: Any) -> None:
    """Close the live viewer of `env`, if it has one."""
    renderer = getattr(env, "_renderer", None)
    if hasattr(renderer, "close"):
        renderer.close()
    env._renderer = None


class Rendering:
    """The `render()` and `close()` of `ManipulatorEnv` (a mixin: it reads the environment's render state).

    The environment sets `render_mode`, `_width`, `_height`, `_renderer_kind` and `_renderer` (None until
    the first frame), and in `"human"` mode calls `render()` after every reset and step.
    """

    render_mode: str | None
    _renderer: Any = None
    #: None, or a callable returning the states `(n, nx)` a plan predicts from now, which the 3-D views
    #: draw as the plan's end-effector path (`etmpc_gym.viewer.scene.follow_plan` sets it).
    plan_view: Any = None

    def render(self) -> np.ndarray | None:
        """An RGB frame (`"rgb_array"`: the stick figure or the meshes), or the live view's update."""
        return render_env(self)

    def close(self) -> None:
        """Stop the live 3-D viewer, if one runs."""
        if self._renderer is not None:
            close_view(self)
