"""The render arguments of a torque environment, checked before anything is drawn.

Light on purpose: `etmpc_gym.envs.manipulator` imports it at start-up, so it imports no graphics library,
no mesh loader and no viewer.
"""

from __future__ import annotations

from collections.abc import Sequence

from etmpc_gym._validation import ArgumentTypeError, choice, integer

__all__ = ["MAX_FRAME_SIZE", "RENDERERS", "RENDER_MODES", "check_render_arguments"]

#: The largest rendered frame side in pixels (a 8192 x 8192 RGB frame is 200 MB).
MAX_FRAME_SIZE = 8192
#: The render modes of the torque and trigger environments: frames as arrays, or a live 3-D viewer.
RENDER_MODES = ("rgb_array", "human")
#: How `render_mode="rgb_array"` draws the arm: the stick figure (the default, a few ms a frame) or the
#: robot's own meshes (`etmpc_gym.viewer.mesh_renderer`, tens of ms a frame).
RENDERERS = ("stick", "mesh")


def check_render_arguments(
    render_mode: object, modes: Sequence[str], width: object, height: object, renderer: object
) -> tuple[str | None, int, int, str]:
    """`(render_mode, width, height, renderer)` checked.

    Raises:
        ValueError: A render mode or renderer that is not one of those allowed, a size out of
            `[1, MAX_FRAME_SIZE]`.
        TypeError: An argument of the wrong type.
    """
    modes = tuple(modes)
    if render_mode is not None and (not isinstance(render_mode, str) or render_mode not in modes):
        error = ValueError if isinstance(render_mode, str) else ArgumentTypeError
        raise error(f"render_mode must be None or one of {modes}, got {render_mode!r:.60}")
    width = integer(width, "width", 1, MAX_FRAME_SIZE)
    height = integer(height, "height", 1, MAX_FRAME_SIZE)
    return render_mode, width, height, choice(renderer, RENDERERS, "renderer")
