"""Looking at the arm: the robot's own meshes off screen and live in a browser.

With the goal, the reference and the plan's predicted end-effector path:

- `MeshRenderer` (`etmpc_gym.viewer.mesh_renderer`): RGB frames of the robot's meshes, pure numpy
  (`render_mode="rgb_array", renderer="mesh"`).
- `MeshcatViewer` (`etmpc_gym.viewer.human`): the live 3-D view of `render_mode="human"`, through
  Pinocchio's `MeshcatVisualizer` (the `viewer` extra).
- `Scene`, `scene_of`, `follow_plan`, `EndEffector` (`etmpc_gym.viewer.scene`): what the views draw.

The names are imported on first use, so that `import etmpc_gym.viewer` loads no mesh and no viewer.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["EndEffector", "MeshRenderer", "MeshcatViewer", "Scene", "follow_plan", "scene_of"]

_WHERE = {
    "MeshRenderer": "etmpc_gym.viewer.mesh_renderer",
    "MeshcatViewer": "etmpc_gym.viewer.human",
    "EndEffector": "etmpc_gym.viewer.scene",
    "Scene": "etmpc_gym.viewer.scene",
    "follow_plan": "etmpc_gym.viewer.scene",
    "scene_of": "etmpc_gym.viewer.scene",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'etmpc_gym.viewer' has no attribute {name!r}")
