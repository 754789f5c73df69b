"""Pixel primitives of the stick-figure renderer (`etmpc_gym.rendering`): segments and discs in numpy.

Both paint an RGB `uint8` image in place, in pixel coordinates `(u, v)` (column, row), clipped to the
image; no graphics library is imported.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["disc", "segment"]


def segment(image: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float, color: tuple) -> None:
    """Paints the pixels within `radius` of the segment `a`-`b` (pixel coordinates `(u, v)`)."""
    height, width = image.shape[:2]
    ax, ay = float(a[0]), float(a[1])
    bx, by = float(b[0]), float(b[1])
    c0 = max(0, math.floor(min(ax, bx) - radius))
    c1 = min(width, math.ceil(max(ax, bx) + radius) + 1)
    r0 = max(0, math.floor(min(ay, by) - radius))
    r1 = min(height, math.ceil(max(ay, by) + radius) + 1)
    if c0 >= c1 or r0 >= r1:
        return
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    xs = np.arange(c0, c1, dtype=np.float32)[None, :] - ax
    ys = np.arange(r0, r1, dtype=np.float32)[:, None] - ay
    if length2 < 1e-12:
        dist2 = xs * xs + ys * ys
    else:
        t = np.clip((xs * dx + ys * dy) * (1.0 / length2), 0.0, 1.0)
        ex = xs - t * dx
        ey = ys - t * dy
        dist2 = ex * ex + ey * ey
    image[r0:r1, c0:c1][dist2 <= radius * radius] = color


def disc(image: np.ndarray, c: np.ndarray, radius: float, color: tuple) -> None:
    """Paints a filled disc of `radius` pixels centred at `c` (pixel coordinates `(u, v)`)."""
    segment(image, c, c, radius, color)
