"""A light, pure-numpy stick-figure renderer for fixed-base `pinocchio.Model` manipulators.

`StickFigureRenderer` draws the kinematic tree of a robot (base, links, joints and end effectors) into an
RGB `uint8` array, which is what Gymnasium expects from `render()` with `render_mode="rgb_array"`, so
`gymnasium.wrappers.RecordVideo` works without any graphics library: no matplotlib, OpenGL or PIL is
imported.

Geometry:

- The points drawn are the base (the world origin), the origin of every joint (`data.oMi[i]`) and one tip
  per leaf joint. The tip is the frame attached to the leaf joint that lies farthest from it (e.g. `tool0`
  or `panda_hand_tcp`); without such a frame it is twice the centre of mass of the leaf body (the end of
  a uniform rod), and failing that the last link direction extended by half its length.
- Each joint is joined to its parent (`model.parents`) by a link; a leaf is also joined to its tip.
- Planar robots (every revolute axis parallel to a common axis `n`, every prismatic axis perpendicular
  to it, at the neutral configuration) are seen along `n` with an orthographic projection, oriented so
  that positive rotations of the joints appear counter-clockwise, with world `z` (projected) up, or world
  `y` when the plane is horizontal. Other robots are seen with a fixed oblique orthographic camera
  (azimuth 45 deg, elevation 25 deg, `z` up) over a ground grid, with their shadow on the ground.
- The scale and centre are fixed per renderer from the robot's reach (the screen bounding box of every
  drawn point over 512 seeded random configurations within the position limits, plus 8 % slack), so
  the frames of a video do not jump and the robot is centred in its workspace.

The static layer (background and ground) is drawn once, and the goal ghost is cached while the goal does
not change, so a 480x480 frame takes a few milliseconds. The robot's skeleton (joint axes, planarity, tips,
the sampled configurations) comes from `etmpc_gym.skeleton`, the pixels are painted by `etmpc_gym.raster`.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from etmpc_gym.raster import disc, segment
from etmpc_gym.skeleton import (
    dominant_normal,
    joint_axes,
    planar_normal,
    sample_configurations,
    tip_offset,
    unit,
)

__all__ = [
    "BACKGROUND_COLOR",
    "BASE_COLOR",
    "GHOST_JOINT_COLOR",
    "GHOST_LINK_COLOR",
    "GRID_COLOR",
    "GROUND_COLOR",
    "JOINT_COLOR",
    "LINK_COLOR",
    "SHADOW_COLOR",
    "TIP_COLOR",
    "VIEWS",
    "StickFigureRenderer",
]

#: Allowed values of the `view` argument.
VIEWS = ("auto", "planar", "3d")

BACKGROUND_COLOR = (255, 255, 255)
GROUND_COLOR = (150, 150, 150)
GRID_COLOR = (225, 225, 225)
SHADOW_COLOR = (212, 212, 212)
LINK_COLOR = (31, 119, 180)
JOINT_COLOR = (40, 40, 40)
TIP_COLOR = (214, 39, 40)
BASE_COLOR = (90, 90, 90)
GHOST_LINK_COLOR = (190, 214, 232)
GHOST_JOINT_COLOR = (205, 205, 205)

_AZIMUTH = math.radians(45.0)
_ELEVATION = math.radians(25.0)
_FIT_SAMPLES = 512  # random configurations sampled to fix the scale and centre
_FIT_MARGIN = 1.08  # slack on the sampled extent, for configurations between the samples


def _nice_step(x: float) -> float:
    """The number of the form {1, 2, 5} * 10^k closest below `x`."""
    base = 10.0 ** math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * base <= x:
            return m * base
    return base


class StickFigureRenderer:
    """Rasterises a fixed-base manipulator as a stick figure into an RGB array.

    Args:
        model: the robot; joints should be 1-DoF revolute or prismatic (other joints are drawn, but make the
            `"auto"` view choose `"3d"`). The renderer keeps its own `model.createData()`.
        width: image width in pixels (positive int).
        height: image height in pixels (positive int).
        view: `"auto"` (planar if every joint moves in a common plane at the neutral configuration, else
            3-D), `"planar"` (orthographic view along the dominant revolute axis) or `"3d"` (fixed oblique
            orthographic camera).

    Raises:
        ValueError: if `view` is not one of `VIEWS` or `width`/`height` is not a positive int.

    Example:
        >>> renderer = StickFigureRenderer(robot.model)
        >>> frame = renderer.render(q, q_goal)  # (480, 480, 3) uint8
    """

    def __init__(self, model: pin.Model, width: int = 480, height: int = 480, view: str = "auto") -> None:
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if view not in VIEWS:
            raise ValueError(f"view must be one of {', '.join(repr(v) for v in VIEWS)}; got {view!r}")
        self.model = model
        self.data = model.createData()
        self.width = int(width)
        self.height = int(height)

        q0 = pin.neutral(model)
        axes = joint_axes(model, self.data, q0)
        self._kinds = [kind for kind, _ in axes]
        normal = planar_normal(axes)
        if view == "auto":
            self._planar = normal is not None
        else:
            self._planar = view == "planar"
        if self._planar and normal is None:
            normal = dominant_normal(axes)

        parents = [int(p) for p in model.parents]
        children = {i: [] for i in range(model.njoints)}
        for i in range(1, model.njoints):
            children[parents[i]].append(i)
        self._parents = parents
        self._leaves = [i for i in range(1, model.njoints) if not children[i]]
        self._tips = {i: tip_offset(model, i, parents) for i in self._leaves}

        # Camera: rows of `_basis` are the screen right, screen up and towards-the-viewer directions.
        if self._planar:
            z = np.array([0.0, 0.0, 1.0])
            up_hint = z if abs(float(normal @ z)) < 0.99 else np.array([0.0, 1.0, 0.0])
            up = unit(up_hint - (up_hint @ normal) * normal)
            right = np.cross(up, normal)
            self._basis = np.vstack([right, up, normal])
        else:
            view_dir = np.array(
                [
                    math.cos(_ELEVATION) * math.cos(_AZIMUTH),
                    math.cos(_ELEVATION) * math.sin(_AZIMUTH),
                    math.sin(_ELEVATION),
                ]
            )
            right = np.array([-math.sin(_AZIMUTH), math.cos(_AZIMUTH), 0.0])
            up = np.cross(view_dir, right)
            self._basis = np.vstack([right, up, view_dir])

        size = min(self.width, self.height)
        self._link_r = max(1.5, 0.011 * size)
        self._joint_r = max(2.5, 0.017 * size)
        self._tip_r = max(2.0, 0.013 * size)
        self._base_half = max(3, round(0.022 * size))
        # Fixed scale and centre, from the robot's reach over sampled configurations.
        self._fit_view()

        self._background = self._draw_background()
        self._ghost_key: bytes | None = None
        self._ghost_image: np.ndarray | None = None

    # ------------------------------------------------------------------ public API

    @property
    def planar(self) -> bool:
        """Whether the robot is drawn with the planar (orthographic, along the joint axis) view."""
        return self._planar

    @property
    def basis(self) -> np.ndarray:
        """The camera: rows are the screen right, screen up and towards-the-viewer world directions."""
        return self._basis.copy()

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates `(n, 2)` (columns, rows) of world points `(n, 3)` in this renderer's frames."""
        return self._to_pixels(np.asarray(points, dtype=float).reshape(-1, 3))[0]

    def render(self, q: np.ndarray, q_goal: np.ndarray | None = None) -> np.ndarray:
        """Draws the robot at configuration `q`, over a faint ghost of `q_goal` if given.

        Args:
            q: configuration, shape `(model.nq,)`.
            q_goal: goal configuration drawn as a faint ghost, shape `(model.nq,)`, or None.

        Returns:
            A new `uint8` array of shape `(height, width, 3)`.

        Raises:
            ValueError: if `q` or `q_goal` has the wrong size or non-finite entries.
        """
        q = self._check_q(q, "q")
        if q_goal is None:
            image = self._background.copy()
        else:
            q_goal = self._check_q(q_goal, "q_goal")
            key = q_goal.tobytes()
            if key != self._ghost_key or self._ghost_image is None:
                ghost = self._background.copy()
                self._draw_robot(ghost, q_goal, ghost_mode=True)
                self._ghost_key, self._ghost_image = key, ghost
            image = self._ghost_image.copy()
        self._draw_robot(image, q, ghost_mode=False)
        return image

    # ------------------------------------------------------------------ kinematics

    def _check_q(self, q: np.ndarray, name: str) -> np.ndarray:
        arr = np.asarray(q, dtype=float).reshape(-1)
        if arr.shape != (self.model.nq,):
            raise ValueError(f"{name} must have {self.model.nq} entries, got shape {np.shape(q)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} has non-finite entries: {arr}")
        return arr

    def _fit_view(self) -> None:
        """Fixes the scale and centre so that the robot fits the image at every sampled configuration."""
        clouds = [np.zeros((1, 3))]
        for q in sample_configurations(self.model, self._kinds, _FIT_SAMPLES):
            pts, tips = self._points(q)
            clouds.append(pts)
            clouds.append(np.array(list(tips.values())).reshape(-1, 3))
        cloud = np.concatenate(clouds)
        cam = cloud @ self._basis[:2].T
        lo, hi = cam.min(axis=0), cam.max(axis=0)
        half = np.maximum(0.5 * (hi - lo) * _FIT_MARGIN, 1e-3)
        self._centre_2d = 0.5 * (lo + hi)
        pad = self._joint_r + 2.0
        self._scale = min(
            max(1.0, 0.5 * self.width - pad) / half[0], max(1.0, 0.5 * self.height - pad) / half[1]
        )  # pixels per metre
        self._xy_box = (cloud[:, :2].min(axis=0), cloud[:, :2].max(axis=0))

    def _points(self, q: np.ndarray) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """World positions of the joints (row 0: base) and of the leaf tips at `q`."""
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, q)
        pts = np.zeros((model.njoints, 3))
        for i in range(1, model.njoints):
            pts[i] = data.oMi[i].translation
        tips = {i: np.asarray(data.oMi[i].act(self._tips[i]), dtype=float) for i in self._leaves}
        return pts, tips

    # ------------------------------------------------------------------ drawing

    def _to_pixels(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (columns, rows) and depth (larger is nearer) of world points `(n, 3)`."""
        cam = pts @ self._basis.T
        u = (self.width - 1) / 2 + self._scale * (cam[:, 0] - self._centre_2d[0])
        v = (self.height - 1) / 2 - self._scale * (cam[:, 1] - self._centre_2d[1])
        return np.stack([u, v], axis=1), cam[:, 2]

    def _draw_background(self) -> np.ndarray:
        image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        image[:] = BACKGROUND_COLOR
        line_r = max(0.5, 0.0025 * min(self.width, self.height))
        z = np.array([0.0, 0.0, 1.0])
        normal = self._basis[2]
        if self._planar and abs(float(normal @ z)) < 0.99:
            # Vertical plane: a ground line at z = 0 across the image.
            _, v0 = self._to_pixels(np.zeros((1, 3)))[0][0]
            segment(image, (-10.0, v0), (self.width + 10.0, v0), 1.2 * line_r + 0.5, GROUND_COLOR)
            return image
        # Horizontal plane (planar view from above) or 3-D view: a ground grid around the centre.
        (x0, y0), (x1, y1) = self._xy_box
        step = _nice_step(max(x1 - x0, y1 - y0, 1e-3) / 6.0)
        x0, y0 = (math.floor(x0 / step) - 1) * step, (math.floor(y0 / step) - 1) * step
        x1, y1 = (math.ceil(x1 / step) + 1) * step, (math.ceil(y1 / step) + 1) * step
        ends = []
        for x in np.arange(x0, x1 + 0.5 * step, step):
            ends.append(((x, y0, 0.0), (x, y1, 0.0)))
        for y in np.arange(y0, y1 + 0.5 * step, step):
            ends.append(((x0, y, 0.0), (x1, y, 0.0)))
        for a, b in ends:
            (pa, pb), _ = self._to_pixels(np.array([a, b]))
            segment(image, pa, pb, line_r, GRID_COLOR)
        return image

    def _draw_robot(self, image: np.ndarray, q: np.ndarray, ghost_mode: bool) -> None:
        pts, tips = self._points(q)
        px, depth = self._to_pixels(pts)
        leaves = list(tips)
        tip_px, tip_depth = self._to_pixels(np.array([tips[i] for i in leaves]).reshape(-1, 3))

        # Links: (depth, start, end); a link joins each joint to its parent, a leaf to its tip.
        links = [(0.5 * (depth[i] + depth[p]), px[p], px[i]) for i, p in enumerate(self._parents) if i > 0]
        links += [(0.5 * (depth[i] + tip_depth[k]), px[i], tip_px[k]) for k, i in enumerate(leaves)]
        links.sort(key=lambda item: item[0])

        if ghost_mode:
            for _, a, b in links:
                segment(image, a, b, self._link_r, GHOST_LINK_COLOR)
            for i in range(1, len(pts)):
                disc(image, px[i], self._joint_r, GHOST_JOINT_COLOR)
            for k in range(len(leaves)):
                disc(image, tip_px[k], self._tip_r, GHOST_JOINT_COLOR)
            return

        if not self._planar:
            # Shadow on the ground (z = 0) for depth perception.
            flat = pts.copy()
            flat[:, 2] = 0.0
            flat_tips = np.array([tips[i] for i in leaves]).reshape(-1, 3)
            flat_tips[:, 2] = 0.0
            spx, _ = self._to_pixels(flat)
            stip, _ = self._to_pixels(flat_tips)
            shadow_r = 0.7 * self._link_r
            for i, p in enumerate(self._parents):
                if i > 0:
                    segment(image, spx[p], spx[i], shadow_r, SHADOW_COLOR)
            for k, i in enumerate(leaves):
                segment(image, spx[i], stip[k], shadow_r, SHADOW_COLOR)

        # Base square, links (far to near), then joints and tips (far to near).
        u0, v0 = px[0]
        h = self._base_half
        r0, r1 = max(0, round(v0) - h), min(self.height, round(v0) + h + 1)
        c0, c1 = max(0, round(u0) - h), min(self.width, round(u0) + h + 1)
        if r0 < r1 and c0 < c1:
            image[r0:r1, c0:c1] = BASE_COLOR
        for _, a, b in links:
            segment(image, a, b, self._link_r, LINK_COLOR)
        discs = [(depth[i], px[i], self._joint_r, JOINT_COLOR) for i in range(1, len(pts))]
        discs += [(tip_depth[k], tip_px[k], self._tip_r, TIP_COLOR) for k in range(len(leaves))]
        discs.sort(key=lambda item: item[0])
        for _, c, r, color in discs:
            disc(image, c, r, color)
