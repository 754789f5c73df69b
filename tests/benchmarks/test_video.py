"""Tests for `etmpc video`: episodes drawn per agent, the solve timeline, and the files written."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from benchmarks import video, video_frames
from benchmarks.cli import main as cli_main
from benchmarks.paper_example import PaperExample

PIL = pytest.importorskip("PIL.Image", reason="videos need Pillow")


def _short(steps: int = 6) -> PaperExample:
    return dataclasses.replace(PaperExample(), steps=steps)


def _recording(solved: list[bool], forced: list[bool] | None = None) -> video_frames.Recording:
    n = len(solved)
    frames = [np.zeros((8, 8, 3), np.uint8)] * (n + 1)
    return video_frames.Recording(
        "periodic:2",
        frames,
        np.array(solved),
        np.array(forced if forced is not None else [False] * n),
        np.linspace(1.0, 0.01, n),
    )


def _tick_columns(strip: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    band = strip[-10:-8]  # just above the axis, where only ticks are drawn
    hit = np.all(band == np.array(color, np.uint8), axis=-1).any(axis=0)
    return np.flatnonzero(hit)


def test_timeline_marks_each_solve_where_it_happened() -> None:
    solved = [True, False, False, True, False, False, False, False, True, False]
    forced = [True] + [False] * 9
    rec = _recording(solved, forced)
    width = 8 + 8 + 10 * 30  # 30 pixels per step
    strip = video_frames.timeline(rec, 10, width)
    blue = _tick_columns(strip, video_frames._SOLVE)
    orange = _tick_columns(strip, video_frames._FORCED)
    centres = 8 + 30 * (np.array([3, 8]) + 0.5)  # the unforced solves
    assert all(np.min(np.abs(blue - c)) <= 8 for c in centres)
    assert len(orange) and np.all(np.abs(orange - (8 + 15)) <= 8)  # the forced first solve
    assert not any(np.min(np.abs(blue - (8 + 30 * (k + 0.5)))) <= 3 for k in (1, 5, 6))
    # only what has happened is shown: at step 4 the solve of step 8 has no tick yet
    early = video_frames.timeline(rec, 4, width)
    assert np.min(np.abs(_tick_columns(early, video_frames._SOLVE) - centres[0])) <= 8
    assert not (np.abs(_tick_columns(early, video_frames._SOLVE) - centres[1]) <= 8).any()


def test_gif_round_trip(tmp_path: Path) -> None:
    frames = [np.full((20, 30, 3), k * 20, np.uint8) for k in range(5)]
    path = video_frames.write_video(frames, tmp_path / "a.gif", fps=20)
    image = PIL.open(path)
    assert image.size == (30, 20) and image.n_frames == 5
    assert image.info["duration"] == 50


@pytest.mark.parametrize(
    ("name", "frames", "fps", "match"),
    [("a.avi", 1, 20, "must end in"), ("a.gif", 0, 20, "no frames"), ("a.gif", 1, 0, "fps")],
)
def test_write_video_refuses_bad_input(
    tmp_path: Path, name: str, frames: int, fps: float, match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        video_frames.write_video([np.zeros((4, 4, 3), np.uint8)] * frames, tmp_path / name, fps)


def test_record_episode_logs_what_the_env_reported() -> None:
    rec = video.record_episode("periodic:3", _short(7), renderer="stick", size=48)
    assert len(rec.frames) == 8 and rec.frames[0].shape == (48, 48, 3)
    np.testing.assert_array_equal(rec.solved, [k % 3 == 0 for k in range(7)])
    assert rec.forced[0] and not rec.forced[1:].any()
    assert (rec.distance > 0).all()


def test_playable_keeps_the_specs_a_video_can_show() -> None:
    specs = ["periodic:1", "every:2", "self:tube", "mytrigger:make_agent", "cost:2,0.1@feedback+dual"]
    assert video.playable(specs) == ["periodic:1", "cost:2,0.1@feedback+dual"]


def test_self_triggered_specs_are_refused() -> None:
    with pytest.raises(ValueError, match="self-triggered"):
        video.record_episode("every:2", _short())


def test_episode_videos_writes_one_per_agent_and_the_comparison(tmp_path: Path) -> None:
    written = video.episode_videos(
        ["periodic:1", "periodic:2"], tmp_path, config=_short(4), renderer="stick", size=40
    )
    assert set(written) == {"periodic:1", "periodic:2", "comparison"}
    single = PIL.open(written["periodic:1"])
    both = PIL.open(written["comparison"])
    assert single.n_frames == 5 and both.n_frames == 5
    assert both.size[0] == 2 * single.size[0] + 4 and both.size[1] == single.size[1]
    assert 84 < single.size[1] <= 40 + 84  # the arm's rows (unused ones cropped) over the timeline


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"specs": []}, "at least one"), ({"specs": ["periodic:1"] * 2}, "repeat"), ({"fmt": "avi"}, "fmt")],
)
def test_episode_videos_refuses_bad_arguments(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        video.episode_videos(out=tmp_path, **kwargs)


def test_cli_video_quick_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli_main(["video", "--quick", "--steps", "3", "--renderer", "stick", "--agent", "periodic:1",
                     "--out", str(tmp_path)]) == 0  # fmt: skip
    assert (tmp_path / "periodic_1.gif").is_file()
    assert cli_main(["video", "--steps", "0", "--out", str(tmp_path)]) == 2
    assert "--steps" in capsys.readouterr().err


def test_mp4_round_trip(tmp_path: Path) -> None:
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio-ffmpeg (the viewer extra)")
    import imageio.v2 as imageio

    frames = [np.full((32, 48, 3), k * 40, np.uint8) for k in range(6)]
    path = video_frames.write_video(frames, tmp_path / "a.mp4", fps=20)
    with imageio.get_reader(path) as reader:
        back = [frame for frame in reader]
        assert reader.get_meta_data()["fps"] == 20
    assert len(back) == 6 and back[0].shape == (32, 48, 3)
    assert abs(int(back[-1].mean()) - 200) < 8  # the last frame's grey, through the codec
