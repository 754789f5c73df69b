"""An off-screen renderer of the robot's own meshes: a z-buffer rasteriser in numpy, no OpenGL, no display.

`MeshRenderer` draws the visual meshes of `etmpc_gym.viewer.meshes` (simplified by vertex clustering) with
an orthographic camera, flat two-sided shading and a z-buffer, over a ground (a line for an arm that moves
in a vertical plane, else a grid), with the goal as a translucent ghost and, from a `Scene`, the goal's
end-effector position, the reference ahead and the plan's predicted end-effector path. The camera is that
of the stick figure (`etmpc_gym.rendering.StickFigureRenderer`: along the joint axis of a planar arm, an
oblique view otherwise), fitted to the meshes over seeded configurations, so the frames of a video do not
jump.

Rasterising: every triangle is tested at the pixel centres of its bounding box, in batches of triangles of
similar size (a batch is one numpy expression), and the nearest fragment of every pixel wins. A 480 x 480
frame of the UR5 (27 000 triangles after clustering) takes a few tens of milliseconds.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from etmpc_gym.raster import segment
from etmpc_gym.rendering import BACKGROUND_COLOR, GRID_COLOR, GROUND_COLOR, VIEWS, StickFigureRenderer
from etmpc_gym.robots import Robot
from etmpc_gym.skeleton import joint_axes, sample_configurations
from etmpc_gym.viewer.meshes import link_meshes, robot_geometry
from etmpc_gym.viewer.scene import Scene, draw_overlay

__all__ = ["MeshRenderer", "rasterize"]

_LIGHT = np.array([-0.35, 0.55, 0.76]) / np.linalg.norm([-0.35, 0.55, 0.76])  # in camera coordinates
_AMBIENT = 0.35
_GHOST_ALPHA = 0.3
_FIT_SAMPLES = 48


def rasterize(
    width: int, height: int, pixels: np.ndarray, depth: np.ndarray, triangles: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The nearest triangle at every covered pixel (scanlines: each triangle's span on each pixel row).

    Args:
        width: Frame width.
        height: Frame height.
        pixels: `(n, 2)` vertex pixel coordinates (columns, rows; pixel centres at integers).
        depth: `(n,)` vertex depths, larger is nearer.
        triangles: `(m, 3)` vertex indices.

    Returns:
        `(index, triangle)`: the flat indices `row * width + column` of the covered pixels and, for each,
        the index of the nearest triangle there.
    """
    a, b, c = (pixels[triangles[:, k]] for k in range(3))
    za, zb, zc = (depth[triangles[:, k]] for k in range(3))
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    y0 = np.maximum(np.ceil(np.minimum(np.minimum(a[:, 1], b[:, 1]), c[:, 1])), 0).astype(np.int64)
    y1 = np.minimum(np.floor(np.maximum(np.maximum(a[:, 1], b[:, 1]), c[:, 1])), height - 1).astype(np.int64)
    rows = y1 - y0 + 1
    keep = (np.abs(area) > 1e-12) & (rows > 0)
    # The depth plane z = z0 + zx u + zy v of each triangle.
    inv = np.where(keep, 1.0 / np.where(keep, area, 1.0), 0.0)
    zx = ((zb - za) * (c[:, 1] - a[:, 1]) - (zc - za) * (b[:, 1] - a[:, 1])) * inv
    zy = ((zc - za) * (b[:, 0] - a[:, 0]) - (zb - za) * (c[:, 0] - a[:, 0])) * inv
    z0 = za - zx * a[:, 0] - zy * a[:, 1]
    found_pix, found_tri, found_z = [], [], []
    edges = ((a, b), (b, c), (c, a))
    size = 1
    top = int(rows[keep].max()) if keep.any() else 0
    while size // 2 < top:
        chosen = np.flatnonzero(keep & (rows > size // 2) & (rows <= size))
        size *= 2
        if not len(chosen):
            continue
        n = size // 2
        y = y0[chosen, None] + np.arange(n)[None, :]  # (t, n) rows
        valid_row = y <= y1[chosen, None]
        left = np.full(y.shape, np.inf)
        right = np.full(y.shape, -np.inf)
        for p, q in edges:
            py, qy, px, qx = p[chosen, 1, None], q[chosen, 1, None], p[chosen, 0, None], q[chosen, 0, None]
            lo, hi = np.minimum(py, qy), np.maximum(py, qy)
            on = (y >= lo) & (y <= hi)
            dy = qy - py
            flat = np.abs(dy) < 1e-12
            x = px + (y - py) * np.where(flat, 0.0, (qx - px) / np.where(flat, 1.0, dy))
            left = np.where(on, np.minimum(left, np.where(flat, np.minimum(px, qx), x)), left)
            right = np.where(on, np.maximum(right, np.where(flat, np.maximum(px, qx), x)), right)
        xl = np.maximum(np.ceil(np.where(np.isfinite(left), left, 0.0)), 0)
        xr = np.minimum(np.floor(right), width - 1)
        count = np.where(valid_row & (xr >= xl), xr - xl + 1, 0).astype(np.int64).ravel()
        total = int(count.sum())
        if not total:
            continue
        tri = np.repeat(np.repeat(chosen, n), count)
        row = np.repeat(y.ravel(), count)
        start = np.repeat(np.cumsum(count) - count, count)
        col = np.repeat(xl.ravel().astype(np.int64), count) + (np.arange(total) - start)
        found_pix.append(row * width + col)
        found_tri.append(tri)
        found_z.append(z0[tri] + zx[tri] * col + zy[tri] * row)
    if not found_pix:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pix, z, tri = np.concatenate(found_pix), np.concatenate(found_z), np.concatenate(found_tri)
    near, far = float(z.max()), float(z.min())
    order = np.argsort(pix + 0.999 * (near - z) / max(near - far, 1e-300))  # per pixel, nearest first
    pix, tri = pix[order], tri[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    return pix[first], tri[first]


class MeshRenderer:
    """Draws a robot with its own meshes into RGB arrays, off screen.

    Args:
        robot: The robot (its URDF's visual meshes are loaded, reduced to its joints).
        width: Frame width in pixels.
        height: Frame height in pixels.
        view: `"auto"`, `"planar"` or `"3d"`, as the stick figure's (`etmpc_gym.rendering.VIEWS`).
        fit: Configurations `(n, nq)` the view is fitted to (e.g. an episode's, for a video); default
            the robot's workspace (seeded configurations within its position limits).

    Raises:
        ValueError: A bad size or view, or meshes that cannot be loaded (`etmpc_gym.viewer.meshes`).
    """

    def __init__(
        self,
        robot: Robot,
        width: int = 480,
        height: int = 480,
        view: str = "auto",
        fit: np.ndarray | None = None,
    ) -> None:
        stick = StickFigureRenderer(robot.model, width, height, view)  # checks the arguments
        if view not in VIEWS:  # pragma: no cover - the stick figure refused it
            raise ValueError(f"view must be one of {VIEWS}")
        self.robot, self.width, self.height = robot, int(width), int(height)
        self.planar = stick.planar
        self._basis = stick.basis
        self.model, _ = robot_geometry(robot)
        self.data = self.model.createData()
        self.meshes = link_meshes(robot)
        self._offsets = np.cumsum([0] + [len(m.vertices) for m in self.meshes])
        self._triangles = np.concatenate(
            [m.triangles + off for m, off in zip(self.meshes, self._offsets[:-1])]
        )
        self._colors = np.concatenate(
            [np.tile(np.asarray(m.color) * 255.0, (len(m.triangles), 1)) for m in self.meshes]
        )
        self._fit(fit)
        self._background = self._draw_background()
        self._ghost_key: bytes | None = None
        self._ghost: np.ndarray | None = None

    # -- camera ----------------------------------------------------------------------------------------
    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates `(n, 2)` of world points `(n, 3)`."""
        cam = np.asarray(points, dtype=float).reshape(-1, 3) @ self._basis.T
        return self._pixels(cam)

    def _pixels(self, cam: np.ndarray) -> np.ndarray:
        u = (self.width - 1) / 2 + self._scale * (cam[:, 0] - self._centre[0])
        v = (self.height - 1) / 2 - self._scale * (cam[:, 1] - self._centre[1])
        return np.stack([u, v], axis=1)

    def _world(self, q: np.ndarray) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, q)
        parts = []
        for mesh in self.meshes:
            placement = self.data.oMi[mesh.joint]
            parts.append(mesh.vertices @ np.asarray(placement.rotation).T + np.asarray(placement.translation))
        return np.concatenate(parts)

    def _fit(self, fit: np.ndarray | None) -> None:
        explicit = fit
        if fit is None:
            kinds = [kind for kind, _ in joint_axes(self.model, self.data, pin.neutral(self.model))]
            fit = sample_configurations(self.model, kinds, _FIT_SAMPLES)
        else:
            fit = np.asarray(fit, dtype=float).reshape(-1, self.model.nq)
            if not len(fit) or not np.isfinite(fit).all():
                raise ValueError(f"fit must be finite configurations (n, {self.model.nq}), got {fit.shape}")
            fit = fit[:: max(1, len(fit) // _FIT_SAMPLES)]
        clouds = [self._world(q) for q in fit]
        cloud = np.concatenate(clouds)
        cam = cloud @ self._basis[:2].T
        lo, hi = cam.min(axis=0), cam.max(axis=0)
        half = np.maximum(0.5 * (hi - lo) * (1.05 if explicit is None else 1.15), 1e-3)
        self._centre = 0.5 * (lo + hi)
        self._scale = min((0.5 * self.width - 2) / half[0], (0.5 * self.height - 2) / half[1])
        self._xy_box = (cloud[:, :2].min(axis=0), cloud[:, :2].max(axis=0))

    # -- drawing ---------------------------------------------------------------------------------------
    def _draw_background(self) -> np.ndarray:
        image = np.empty((self.height, self.width, 3), np.uint8)
        image[:] = BACKGROUND_COLOR
        r = max(0.5, 0.0025 * min(self.width, self.height))
        ground = 0.0
        if self.planar and abs(float(self._basis[2, 2])) < 0.99:
            v0 = self.project(np.array([[0.0, 0.0, ground]]))[0, 1]
            segment(image, (-10.0, v0), (self.width + 10.0, v0), 1.2 * r + 0.5, GROUND_COLOR)
            return image
        (x0, y0), (x1, y1) = self._xy_box
        step = 10 ** math.floor(math.log10(max(x1 - x0, y1 - y0, 1e-3) / 6.0))
        xs = np.arange(math.floor(x0 / step) - 1, math.ceil(x1 / step) + 2) * step
        ys = np.arange(math.floor(y0 / step) - 1, math.ceil(y1 / step) + 2) * step
        for x in xs:
            (a, b) = self.project(np.array([[x, ys[0], ground], [x, ys[-1], ground]]))
            segment(image, a, b, r, GRID_COLOR)
        for y in ys:
            (a, b) = self.project(np.array([[xs[0], y, ground], [xs[-1], y, ground]]))
            segment(image, a, b, r, GRID_COLOR)
        return image

    def _shade(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Covered pixels and their colours for the robot at `q`."""
        cam = self._world(q) @ self._basis.T
        pixels = self._pixels(cam)
        pix, tri = rasterize(self.width, self.height, pixels, cam[:, 2], self._triangles)
        t = self._triangles[tri]
        normal = np.cross(cam[t[:, 1]] - cam[t[:, 0]], cam[t[:, 2]] - cam[t[:, 0]])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
        light = _AMBIENT + (1 - _AMBIENT) * np.abs(normal @ _LIGHT)
        return pix, self._colors[tri] * light[:, None]

    def _check(self, q: np.ndarray, name: str) -> np.ndarray:
        arr = np.asarray(q, dtype=float).reshape(-1)
        if arr.shape != (self.model.nq,) or not np.isfinite(arr).all():
            raise ValueError(f"{name} must be {self.model.nq} finite numbers, got {np.asarray(q)!r:.80}")
        return arr

    def render(
        self, q: np.ndarray, q_goal: np.ndarray | None = None, scene: Scene | None = None
    ) -> np.ndarray:
        """A new `(height, width, 3)` `uint8` frame of the robot at `q`.

        Args:
            q: The configuration `(nq,)`.
            q_goal: The goal configuration, drawn as a translucent ghost, or None.
            scene: The goal, reference and plan paths to draw over the arm (`etmpc_gym.viewer.scene`).

        Raises:
            ValueError: `q` or `q_goal` of the wrong size or not finite.
        """
        q = self._check(q, "q")
        if q_goal is None:
            image = self._background.copy()
        else:
            q_goal = self._check(q_goal, "q_goal")
            if q_goal.tobytes() != self._ghost_key or self._ghost is None:
                ghost = self._background.copy()
                flat = ghost.reshape(-1, 3)
                pix, colors = self._shade(q_goal)
                flat[pix] = (1 - _GHOST_ALPHA) * flat[pix] + _GHOST_ALPHA * colors
                self._ghost_key, self._ghost = q_goal.tobytes(), ghost
            image = self._ghost.copy()
        pix, colors = self._shade(q)
        image.reshape(-1, 3)[pix] = np.clip(colors, 0, 255)
        if scene is not None:
            draw_overlay(image, self.project, scene, min(self.width, self.height))
        return image
