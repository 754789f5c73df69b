"""The frames of `etmpc video`: an episode's record, the timeline under the arm, and the files written.

`benchmarks.video` runs the episodes and draws the arm; this module takes it from there. `Recording` holds
one agent's episode (the arm's frames and, per step, whether the NMPC was solved, whether the solve was
forced, and the distance to the goal); `timeline` draws the strip under the arm (a tick per solve, orange
where forced, the distance in grey on a log scale, a cursor at the current step and the agent's name), and
`compose` stacks the arm over its strip for every step. `used_rows` crops the rows no frame draws on,
`side_by_side` puts several agents' videos next to each other, and `write_video` writes a GIF (Pillow, one
palette for the whole video) or an MP4 (imageio with ffmpeg). Nothing here runs an environment.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FORMATS",
    "Recording",
    "compose",
    "side_by_side",
    "timeline",
    "used_rows",
    "write_video",
]

#: The file formats `write_video` writes.
FORMATS = ("gif", "mp4")
_TIMELINE_HEIGHT = 84
_SOLVE = (31, 119, 180)
_FORCED = (255, 127, 14)
_DISTANCE = (120, 120, 120)
_CURSOR = (214, 39, 40)
_AXIS = (200, 200, 200)
_TEXT = (30, 30, 30)


@dataclass
class Recording:
    """One agent's episode: its frames and, per step, whether it solved (forced or not) and the distance.

    Attributes:
        spec: The agent spec.
        frames: The arm's frame after each step (the first: after the reset).
        solved: Per step, whether the NMPC was solved.
        forced: Per step, whether the solve was forced (first step, end of the plan, after a failure).
        distance: Per step, `||x - x_goal||` after the step.
        render_seconds: Wall time spent drawing the frames.
        scenes: What every frame shows (`etmpc_gym.viewer.scene.Scene`).
        robot: The robot drawn.
    """

    spec: str
    frames: list[np.ndarray]
    solved: np.ndarray
    forced: np.ndarray
    distance: np.ndarray
    render_seconds: float = 0.0
    scenes: list[Any] = dataclasses.field(default_factory=list)
    robot: Any = None


def _require_pillow() -> Any:
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError as err:  # pragma: no cover - Pillow comes with the plots and viewer extras
        raise ImportError('videos need Pillow: pip install "etmpc_gym[viewer]"') from err
    return Image, ImageDraw, ImageFont


@functools.lru_cache(maxsize=4)
def _font(size: int) -> Any:
    _, _, font = _require_pillow()
    try:
        return font.load_default(size=size)
    except TypeError:  # pragma: no cover - Pillow < 10.1 has one bitmap font
        return font.load_default()


def timeline(recording: Recording, step: int, width: int, steps: int | None = None) -> np.ndarray:
    """The strip under the arm at `step` (0: after the reset): ticks, distance, cursor and the agent's name.

    Args:
        recording: The episode.
        step: The number of steps shown as done.
        width: The strip's width in pixels.
        steps: The length of the time axis (default the episode's), so that strips of several agents align.
    """
    image_mod, draw_mod, _ = _require_pillow()
    total = max(steps if steps is not None else len(recording.solved), 1)
    image = image_mod.new("RGB", (width, _TIMELINE_HEIGHT), (255, 255, 255))
    draw = draw_mod.Draw(image)
    left, right, top, bottom = 8, width - 8, 24, _TIMELINE_HEIGHT - 8

    def x_of(k: float) -> float:
        return left + (right - left) * k / total

    solves = int(recording.solved[:step].sum())
    font, name, count = _font(12), recording.spec, f"   solves {solves} / {step}"
    while len(name) > 4 and draw.textlength(name + count, font=font) > right - left:
        name = "…" + name[-(len(name) - 2) :].lstrip("…")  # keep the end: a learned model's own folder
    draw.text((left, 4), name + count, fill=_TEXT, font=font)
    draw.line([(left, bottom), (right, bottom)], fill=_AXIS, width=1)
    distance = recording.distance[:step]
    if len(distance) > 1:
        logs = np.log10(np.maximum(recording.distance, 1e-6))
        lo, hi = float(logs.min()), float(logs.max())
        span = max(hi - lo, 1e-9)
        mid = top + (bottom - top) * 0.55
        points = [
            (x_of(k + 0.5), top + (mid - top) * (hi - float(v)) / span)
            for k, v in enumerate(np.log10(np.maximum(distance, 1e-6)))
        ]
        draw.line(points, fill=_DISTANCE, width=1)
    tick_top = top + (bottom - top) * 0.62
    for k in np.flatnonzero(recording.solved[:step]):
        color = _FORCED if recording.forced[k] else _SOLVE
        x = x_of(k + 0.5)
        draw.line([(x, tick_top), (x, bottom)], fill=color, width=max(1, round((right - left) / total / 2)))
    x = x_of(step)
    draw.line([(x, top - 2), (x, bottom + 2)], fill=_CURSOR, width=2)
    return np.asarray(image)


def compose(recording: Recording, steps: int | None = None) -> list[np.ndarray]:
    """The video frames of one agent: the arm over its timeline, one frame per step."""
    frames = []
    for k, arm in enumerate(recording.frames):
        strip = timeline(recording, k, arm.shape[1], steps)
        frames.append(np.concatenate([arm, strip], axis=0))
    return frames


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """Write `frames` as a GIF (Pillow) or an MP4 (imageio with ffmpeg), by `path`'s suffix.

    Raises:
        ValueError: Another suffix, no frames, a non-positive fps.
        ImportError: The writer's package is missing (the message names the `viewer` extra).
    """
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in FORMATS:
        raise ValueError(f"video path must end in one of {FORMATS}, got {path.name!r}")
    if not frames:
        raise ValueError("no frames to write")
    if not (isinstance(fps, int | float) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "gif":
        image_mod, _, _ = _require_pillow()
        # One palette for the whole video, from a montage of frames spread over it (fast octree), and
        # every frame mapped onto it without dithering: a tenth of the time of a palette per frame.
        picks = sorted({round(k * (len(frames) - 1) / 7) for k in range(8)})
        montage = image_mod.fromarray(np.concatenate([frames[k] for k in picks], axis=0))
        palette = montage.quantize(colors=256, method=image_mod.Quantize.FASTOCTREE)
        plain = image_mod.Dither.NONE
        images = [image_mod.fromarray(f).quantize(palette=palette, dither=plain) for f in frames]
        images[0].save(
            path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0, optimize=False
        )
        return path
    try:
        import imageio.v2 as imageio
    except ImportError as err:
        raise ImportError(
            'MP4 videos need imageio and imageio-ffmpeg: pip install "etmpc_gym[viewer]"'
        ) from err
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as writer:
        for frame in frames:
            writer.append_data(frame)
    return path


def used_rows(frames: list[np.ndarray], margin: int = 6) -> slice:
    """The rows any frame draws on (not the background of the first pixel), with a margin.

    A wide, flat motion (the paper's arm swings from hanging to horizontal) then does not leave half of
    every frame empty.
    """
    background = frames[0][0, 0]
    used = np.zeros(frames[0].shape[0], bool)
    for frame in frames:
        used |= np.any(frame != background, axis=(1, 2))
    rows = np.flatnonzero(used)
    if not len(rows):
        return slice(None)
    return slice(max(0, rows[0] - margin), min(len(used), rows[-1] + margin + 1))


def side_by_side(videos: list[list[np.ndarray]]) -> list[np.ndarray]:
    """The videos next to each other, 4 white pixels apart; a shorter one holds its last frame."""
    length = max(len(v) for v in videos)
    frames = []
    for k in range(length):
        row = [v[min(k, len(v) - 1)] for v in videos]
        gap = np.full((row[0].shape[0], 4, 3), 255, np.uint8)
        parts = [row[0]]
        for frame in row[1:]:
            parts += [gap, frame]
        frames.append(np.concatenate(parts, axis=1))
    return frames
