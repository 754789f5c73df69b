"""`etmpc video`: one episode per agent as a GIF or MP4, with the solve instants on a timeline under the arm.

Every agent runs the same episode (the paper's example by default: the 2-link arm from hanging to
horizontal under a uniform disturbance of 0.01, seed 0), and every step is drawn: the arm with its own
meshes (or the stick figure, `--renderer stick`), the goal's ghost and end-effector position, the plan's
predicted end-effector path (red), and under it a timeline of the episode: a tick at every step that solved
the NMPC (orange where the solve was forced), the distance to the goal (grey, log scale) and a cursor at
the current step, so that one sees when each trigger recomputes and what the arm does in between. One file
per agent, and one with all of them side by side (`comparison.gif`).

    etmpc video --out results/video                                   # periodic and the cost check
    etmpc video --agent periodic:1 --agent learned:runs/X/ppo_p0.001 --out results/video

`episode_videos` is the function behind it (and behind the `--video` options of other commands).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.video_frames import FORMATS, Recording, compose, side_by_side, used_rows, write_video

__all__ = [
    "DEFAULT_AGENTS",
    "draw_scenes",
    "episode_videos",
    "main",
    "playable",
    "record_episode",
]

_LOG = logging.getLogger(__name__)

#: The agents of the default video: periodic NMPC and the certified cost check.
DEFAULT_AGENTS = ("periodic:1", "cost:2,0.1@feedback+dual")


def _paper_env(spec: Any, config: Any) -> Any:
    """The perturbed run's trigger environment of `config` with the agent's own options."""
    return config.env(True, **spec.env_kwargs)


def playable(specs: list[str] | tuple[str, ...]) -> list[str]:
    """The specs of `specs` a video can show: agent specs (not factories), not self-triggered ones."""
    from agents.specs import SELF_TRIGGER_KINDS, parse_agent_spec

    kept = []
    for text in specs:
        try:
            spec = parse_agent_spec(text)
        except ValueError:  # a factory `package.module:factory`, which only its own command builds
            continue
        if spec.kind not in SELF_TRIGGER_KINDS:
            kept.append(text)
    return kept


def _check_drawing(renderer: object, size: object) -> None:
    if renderer not in ("mesh", "stick"):
        raise ValueError(f"renderer must be 'mesh' or 'stick', got {renderer!r}")
    if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= 2048:
        raise ValueError(f"size must be an int in [16, 2048], got {size!r}")


def record_episode(
    text: str,
    config: Any = None,
    *,
    renderer: str = "mesh",
    size: int = 320,
    env: Any = None,
    fit: np.ndarray | None = None,
    draw: bool = True,
) -> Recording:
    """Run one episode of agent `text`, then draw every step.

    The scene of every step (the arm, the goal, the plan's predicted end-effector path) is recorded while
    the episode runs; the frames are drawn afterwards, with the view fitted to the episode's
    configurations (or to `fit`), so that the arm fills the frame and the frames do not jump.

    Args:
        text: An agent spec (`agents.specs`; not a self-triggered one, whose steps are several periods).
        config: A `benchmarks.paper_config.PaperExample` (default: the paper's example); its `seed` is
            the episode's.
        renderer: `"mesh"` (the robot's own meshes) or `"stick"` (the stick figure, with the same paths).
        size: The arm frame's side in pixels.
        env: A trigger environment to use instead of the paper's (it must have the spec's environment
            options).
        fit: Configurations `(n, nq)` to fit the mesh view to (several agents' videos then share one view).
        draw: False: record the scenes only (`Recording.scenes`; `draw_scenes` draws them).

    Raises:
        ValueError: A bad spec, a self-triggered spec, or a bad renderer or size.
    """
    from agents.specs import SELF_TRIGGER_KINDS, parse_agent_spec
    from benchmarks.paper_config import PaperExample
    from etmpc_gym.viewer.scene import EndEffector, follow_plan, scene_of

    _check_drawing(renderer, size)
    spec = parse_agent_spec(text)
    if spec.kind in SELF_TRIGGER_KINDS:
        raise ValueError(f"agent {text!r}: a video shows one plant step per frame, not self-triggered agents")
    config = PaperExample() if config is None else config
    own = env is None
    env = _paper_env(spec, config) if own else env
    try:
        agent = spec.build(env, config.seed)
        follow_plan(env)
        base = env.unwrapped.torque_env
        tip = EndEffector(base.robot.model)
        obs, _ = env.reset(seed=config.seed)
        scenes = [scene_of(base, tip)]
        solved, forced, distance = [], [], []
        for _ in range(config.steps):
            action, _ = agent.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            solved.append(bool(info["solved"]))
            forced.append(bool(info["forced"]))
            distance.append(float(info["distance"]))
            scenes.append(scene_of(base, tip))
            if terminated or truncated:
                break
        robot = base.robot
    finally:
        if own:
            env.close()
    recording = Recording(text, [], np.array(solved), np.array(forced), np.array(distance))
    recording.scenes, recording.robot = scenes, robot
    if draw:
        start = time.perf_counter()
        recording.frames = draw_scenes(robot, scenes, renderer, size, fit)
        recording.render_seconds = time.perf_counter() - start
    return recording


def draw_scenes(
    robot: Any, scenes: list[Any], renderer: str, size: int, fit: np.ndarray | None = None
) -> list[np.ndarray]:
    """The frames of recorded scenes (`etmpc_gym.viewer.scene.Scene`), the view fitted to them."""
    from etmpc_gym.viewer.scene import draw_overlay

    if renderer == "mesh":
        from etmpc_gym.viewer.mesh_renderer import MeshRenderer

        qs = np.array([s.q for s in scenes] + [s.q_goal for s in scenes if s.q_goal is not None])
        mesh = MeshRenderer(robot, size, size, fit=qs if fit is None else fit)
        return [mesh.render(s.q, s.q_goal, s) for s in scenes]
    from etmpc_gym.rendering import StickFigureRenderer

    stick = StickFigureRenderer(robot.model, size, size)
    frames = []
    for s in scenes:
        frame = stick.render(s.q, s.q_goal)
        draw_overlay(frame, stick.project, s, size)
        frames.append(frame)
    return frames


def episode_videos(
    specs: list[str] | tuple[str, ...] = DEFAULT_AGENTS,
    out: str | Path = "results/video",
    *,
    config: Any = None,
    renderer: str = "mesh",
    size: int = 320,
    fmt: str = "gif",
    every: int = 1,
) -> dict[str, Path]:
    """One video per agent of the same episode, and all of them side by side.

    Args:
        specs: Agent specs (`agents.specs`), each run on the same seed.
        out: The folder written.
        config: A `benchmarks.paper_config.PaperExample` (default the paper's example; `steps` and `seed`
            set the episode).
        renderer: `"mesh"` or `"stick"`.
        size: The arm frame's side in pixels.
        fmt: `"gif"` or `"mp4"`.
        every: Keep every `every`-th frame (the video then plays `every` times faster per frame; its
            frame rate stays real time).

    Returns:
        The files written: by agent spec, and `"comparison"` for the side-by-side video.

    Raises:
        ValueError: Bad arguments (no agents, a repeated agent, a bad format or `every`).
    """
    if not specs:
        raise ValueError("specs must name at least one agent")
    if len(set(specs)) != len(specs):
        raise ValueError(f"specs must not repeat an agent: {list(specs)}")
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {FORMATS}, got {fmt!r}")
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be an int >= 1, got {every!r}")
    _check_drawing(renderer, size)
    from benchmarks.paper_config import PaperExample

    config = PaperExample() if config is None else config
    out = Path(out)
    fps = 1.0 / (config.dt * every)
    written: dict[str, Path] = {}
    videos = []
    recordings = [record_episode(text, config, draw=False) for text in specs]
    # One view for every agent, fitted to all their configurations, so that the videos compare.
    fit = np.array([s.q for r in recordings for s in r.scenes] + [r.scenes[0].q_goal for r in recordings])
    for recording in recordings:
        recording.frames = draw_scenes(recording.robot, recording.scenes, renderer, size, fit)
    rows = used_rows([f for r in recordings for f in r.frames])
    for text, recording in zip(specs, recordings):
        recording.frames = [f[rows] for f in recording.frames]
        frames = compose(recording, config.steps)[::every]
        videos.append(frames)
        name = "".join(c if c.isalnum() or c in "-_." else "_" for c in text)
        written[text] = write_video(frames, out / f"{name}.{fmt}", fps)
        _LOG.info("%s: %d solves in %d steps", text, int(recording.solved.sum()), len(recording.solved))
    if len(videos) > 1:
        written["comparison"] = write_video(side_by_side(videos), out / f"comparison.{fmt}", fps)
    return written


def main(argv: list[str] | None = None) -> dict[str, Path]:
    """The `etmpc video` command."""
    from benchmarks.paper_config import PaperExample

    parser = argparse.ArgumentParser(
        prog="etmpc video", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--agent",
        action="append",
        help=f"an agent spec, repeatable (default: {' and '.join(DEFAULT_AGENTS)})",
    )
    parser.add_argument("--learned", metavar="PATH", help="add the learned trigger of this model folder")
    parser.add_argument("--out", default="results/video", help="output folder (default results/video)")
    parser.add_argument("--seed", type=int, default=PaperExample.seed, help="the episode's seed (default 0)")
    parser.add_argument(
        "--steps", type=int, default=None, help=f"default {PaperExample.steps}, 30 with --quick"
    )
    parser.add_argument("--renderer", choices=("mesh", "stick"), default="mesh", help="how the arm is drawn")
    parser.add_argument("--size", type=int, default=320, help="the arm frame's side in pixels (default 320)")
    parser.add_argument("--format", choices=FORMATS, default="gif", help="gif (default) or mp4")
    parser.add_argument("--every", type=int, default=1, help="keep every K-th frame (default 1)")
    parser.add_argument("--quick", action="store_true", help="30 steps, 160-pixel frames (a smoke test)")
    args = parser.parse_args(argv)
    steps = args.steps if args.steps is not None else (30 if args.quick else PaperExample.steps)
    if steps < 1:
        parser.error(f"--steps must be >= 1, got {steps}")
    if not 16 <= args.size <= 2048:
        parser.error(f"--size must be in [16, 2048], got {args.size}")
    if args.every < 1:
        parser.error(f"--every must be >= 1, got {args.every}")
    specs = list(args.agent or DEFAULT_AGENTS)
    if args.learned:
        specs.append(f"learned:{args.learned}")
    config = dataclasses.replace(PaperExample(), steps=steps, seed=args.seed)
    start = time.perf_counter()
    written = episode_videos(
        specs,
        args.out,
        config=config,
        renderer=args.renderer,
        size=160 if args.quick else args.size,
        fmt=args.format,
        every=args.every,
    )
    for path in written.values():
        print(f"wrote {path}")
    print(f"{len(specs)} agents, {steps} steps, {time.perf_counter() - start:.1f} s")
    return written


if __name__ == "__main__":  # pragma: no cover
    main()
