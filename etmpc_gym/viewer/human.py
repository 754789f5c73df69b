"""`render_mode="human"`: the robot's own meshes in a browser, through Pinocchio's `MeshcatVisualizer`.

`MeshcatViewer` starts a MeshCat server on this machine (or connects to one, `zmq_url=`), loads the
robot's visual meshes (those of its URDF, reduced to its joints as `etmpc_gym.robots` reduces them), a
translucent green ghost of it at the goal, and draws the goal's end-effector position (a green sphere), the
reference ahead (orange) and the plan's predicted end-effector path (red). The page's address is logged
(`logging`, at INFO) and is `viewer.url`; open it in a browser and the view follows the episode.

It needs the `viewer` extra (`pip install "etmpc_gym[viewer]"`: `meshcat`); without it the viewer raises
`gymnasium.error.DependencyNotInstalled` naming the extra.
"""

from __future__ import annotations

import contextlib
import io
import logging
from typing import Any

import numpy as np

from etmpc_gym.robots import Robot
from etmpc_gym.viewer.meshes import robot_geometry
from etmpc_gym.viewer.scene import GOAL_COLOR, PLAN_COLOR, REFERENCE_COLOR, Scene

__all__ = ["MeshcatViewer", "require_meshcat"]

_LOG = logging.getLogger(__name__)
_GHOST_RGBA = [0.17, 0.63, 0.17, 0.3]


def require_meshcat() -> Any:
    """The `meshcat` module, or `DependencyNotInstalled` naming the `viewer` extra."""
    try:
        import meshcat
        import meshcat.geometry
    except ImportError as err:
        from gymnasium.error import DependencyNotInstalled

        raise DependencyNotInstalled(
            'render_mode="human" needs the viewer extra: pip install "etmpc_gym[viewer]" (meshcat); '
            'render_mode="rgb_array" needs nothing more'
        ) from err
    return meshcat


def _hex(color: tuple[int, int, int]) -> int:
    return (color[0] << 16) | (color[1] << 8) | color[2]


class MeshcatViewer:
    """A live 3-D view of a robot in a browser (MeshCat), with the goal, the reference and the plan.

    Args:
        robot: The robot; its URDF's visual meshes are shown.
        zmq_url: The address of a running MeshCat server (`meshcat-server` prints it); default: start one
            on this machine, stopped by `close()`.

    Raises:
        gymnasium.error.DependencyNotInstalled: `meshcat` is not installed.
        ValueError: The robot's meshes cannot be loaded.
    """

    def __init__(self, robot: Robot, zmq_url: str | None = None) -> None:
        meshcat = require_meshcat()
        from pinocchio.visualize import MeshcatVisualizer

        from etmpc_gym.viewer.scene import EndEffector

        model, geometry = robot_geometry(robot)
        with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints the address: it is logged instead
            self.viewer = meshcat.Visualizer(zmq_url=zmq_url)
        self._geometry = meshcat.geometry
        self._arm = MeshcatVisualizer(model, geometry, geometry, copy_models=True)
        self._arm.initViewer(viewer=self.viewer)
        self._arm.loadViewerModel(rootNodeName="etmpc/robot")
        self._ghost = MeshcatVisualizer(model, geometry, geometry, copy_models=True)
        self._ghost.initViewer(viewer=self.viewer)
        self._ghost.loadViewerModel(rootNodeName="etmpc/goal_ghost", visual_color=_GHOST_RGBA)
        self.end_effector = EndEffector(model)
        g = self._geometry
        self.viewer["etmpc/goal"].set_object(g.Sphere(0.02), g.MeshLambertMaterial(color=_hex(GOAL_COLOR)))
        self._goal_key: bytes | None = None
        self._lines: set[str] = set()
        _LOG.info("the 3-D view of %s is at %s", robot.name, self.url)

    @property
    def url(self) -> str:
        """The address of the page that shows the view."""
        return self.viewer.url()

    def show(self, scene: Scene) -> None:
        """Move the arm, the ghost and the paths to `scene`."""
        self._arm.display(np.asarray(scene.q, dtype=float))
        if scene.q_goal is not None and scene.q_goal.tobytes() != self._goal_key:
            self._goal_key = scene.q_goal.tobytes()
            self._ghost.display(np.asarray(scene.q_goal, dtype=float))
            if scene.goal is not None:
                transform = np.eye(4)
                transform[:3, 3] = scene.goal
                self.viewer["etmpc/goal"].set_transform(transform)
        self._line("reference", scene.reference, REFERENCE_COLOR)
        self._line("plan", scene.plan, PLAN_COLOR)

    def _line(self, name: str, points: np.ndarray | None, color: tuple[int, int, int]) -> None:
        node = self.viewer[f"etmpc/{name}"]
        if points is None or len(points) < 2:
            if name in self._lines:
                node.delete()
                self._lines.discard(name)
            return
        g = self._geometry
        vertices = np.asarray(points, dtype=np.float32).T
        material = g.LineBasicMaterial(color=_hex(color), linewidth=3)
        node.set_object(g.Line(g.PointsGeometry(vertices), material))
        self._lines.add(name)

    def static_html(self) -> str:
        """The current scene as one self-contained HTML page (MeshCat's own snapshot)."""
        return self.viewer.static_html()

    def close(self) -> None:
        """Stop the MeshCat server this viewer started (a server given by `zmq_url` is left running)."""
        window = self.viewer.window
        proc = getattr(window, "server_proc", None)
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except Exception:  # a server that does not stop in time is killed
                proc.kill()
            window.server_proc = None
