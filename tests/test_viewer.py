"""Tests for the 3-D views: the robot's meshes, the off-screen mesh renderer, the scene and the env modes."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import etmpc_gym  # noqa: F401  (registers the ids)
from etmpc_gym.rendering import BACKGROUND_COLOR
from etmpc_gym.robots import load_robot
from etmpc_gym.viewer.mesh_renderer import MeshRenderer, rasterize
from etmpc_gym.viewer.meshes import _cluster, link_meshes, robot_geometry
from etmpc_gym.viewer.scene import GOAL_COLOR, PLAN_COLOR, EndEffector, Scene, follow_plan, plan_states


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def renderer(two_link) -> MeshRenderer:
    return MeshRenderer(two_link, 160, 160)


def _mask(image: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return np.all(image == np.array(color, np.uint8), axis=-1)


def test_geometry_is_reduced_to_the_robots_joints(two_link) -> None:
    model, geometry = robot_geometry(two_link)
    assert list(model.names) == list(two_link.model.names)
    assert geometry.ngeoms == 7  # the UR5's seven visual meshes, the locked links on their new joints
    meshes = link_meshes(two_link)
    assert {m.joint for m in meshes} == {0, 1, 2}
    for mesh in meshes:
        assert mesh.triangles.max() < len(mesh.vertices)
        assert mesh.triangles.min() >= 0


def test_primitives_become_meshes() -> None:
    meshes = link_meshes(load_robot("double_pendulum"))  # a URDF of boxes and cylinders
    assert meshes and all(len(m.triangles) > 0 for m in meshes)


def test_cluster_merges_close_vertices_and_drops_collapsed_faces() -> None:
    vertices = np.array([[0.0, 0, 0], [0.001, 0, 0], [1, 0, 0], [0, 1, 0]])
    triangles = np.array([[0, 1, 2], [0, 2, 3], [1, 2, 3]])
    merged, tris = _cluster(vertices, triangles, 0.1)
    assert len(merged) == 3
    assert len(tris) == 1  # [0, 1, 2] collapsed; the other two became the same face


def _covered(width: int, height: int, tri: np.ndarray) -> set[int]:
    """Pixel centres inside the triangle (brute force, strict interior plus edges)."""
    a, b, c = tri
    area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    out = set()
    for row in range(height):
        for col in range(width):
            p = np.array([col, row], float)
            w0 = ((b[0] - p[0]) * (c[1] - p[1]) - (b[1] - p[1]) * (c[0] - p[0])) / area
            w1 = ((c[0] - p[0]) * (a[1] - p[1]) - (c[1] - p[1]) * (a[0] - p[0])) / area
            if min(w0, w1, 1 - w0 - w1) > 1e-9:
                out.add(row * width + col)
    return out


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-5, 37), min_size=6, max_size=6))
def test_rasterize_covers_the_triangles_interior(coords: list[float]) -> None:
    tri = np.array(coords).reshape(3, 2)
    (ux, uy), (vx, vy) = tri[1] - tri[0], tri[2] - tri[0]
    area = ux * vy - uy * vx
    if abs(area) < 1.0:
        return
    pix, which = rasterize(32, 32, tri, np.zeros(3), np.array([[0, 1, 2]]))
    inside = _covered(32, 32, tri)
    assert inside <= set(pix.tolist())  # every interior pixel centre is drawn
    assert (which == 0).all()
    # and nothing far outside: a drawn pixel centre lies within one pixel of the triangle's box
    rows, cols = pix // 32, pix % 32
    assert (cols >= tri[:, 0].min() - 1).all() and (cols <= tri[:, 0].max() + 1).all()
    assert (rows >= tri[:, 1].min() - 1).all() and (rows <= tri[:, 1].max() + 1).all()


def test_rasterize_keeps_the_nearest_triangle() -> None:
    square = np.array([[0.0, 0], [20, 0], [20, 20], [0, 20]])
    pixels = np.vstack([square, square])
    depth = np.array([0.0] * 4 + [1.0] * 4)  # the second pair is nearer
    triangles = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    pix, which = rasterize(24, 24, pixels, depth, triangles)
    assert len(pix) == len(set(pix.tolist()))
    assert set(which.tolist()) <= {2, 3}


def test_mesh_frame_shape_content_and_motion(renderer: MeshRenderer, two_link) -> None:
    q = two_link.x_start[:2]
    image = renderer.render(q)
    assert image.shape == (160, 160, 3) and image.dtype == np.uint8
    background = _mask(image, BACKGROUND_COLOR)
    assert 0.02 < 1 - background.mean() < 0.8
    moved = renderer.render(q + np.array([0.8, -0.5]))
    assert (moved != image).any(axis=-1).sum() > 100
    again = renderer.render(q)
    np.testing.assert_array_equal(again, image)  # deterministic, and the returned arrays are fresh


def test_goal_ghost_and_overlay(renderer: MeshRenderer, two_link) -> None:
    q, goal = two_link.x_start[:2], two_link.x_goal[:2]
    plain = renderer.render(q)
    ghosted = renderer.render(q, goal)
    assert (plain != ghosted).any(axis=-1).sum() > 50
    ee = EndEffector(two_link.model)
    path = ee.positions(np.linspace(q, goal, 8))
    scene = Scene(q, goal, ee.positions(goal)[0], None, path)
    drawn = renderer.render(q, goal, scene)
    assert _mask(drawn, PLAN_COLOR).sum() > 20
    assert _mask(drawn, GOAL_COLOR).sum() > 5
    # the plan's pixels lie on the projected path
    ends = renderer.project(path[[0, -1]])
    rows, cols = np.nonzero(_mask(drawn, PLAN_COLOR))
    assert cols.min() >= min(ends[:, 0]) - 5 and cols.max() <= max(ends[:, 0]) + 5


def test_end_effector_is_the_tool_frame(two_link) -> None:
    import pinocchio as pin

    model = two_link.model
    data = model.createData()
    q = np.array([0.3, -0.4])
    pin.framesForwardKinematics(model, data, q)
    tool = data.oMf[model.getFrameId("tool0")].translation
    np.testing.assert_allclose(EndEffector(model).positions(q)[0], tool, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "error"), [({"renderer": "opengl"}, ValueError), ({"renderer": 3}, TypeError)]
)
def test_bad_renderer_is_refused(kwargs: dict, error: type) -> None:
    with pytest.raises(error, match="renderer"):
        gym.make("etmpc_gym/TwoLinkArm-v0", render_mode="rgb_array", **kwargs)


def test_bad_q_is_refused(renderer: MeshRenderer) -> None:
    with pytest.raises(ValueError, match="q must be 2 finite"):
        renderer.render(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="q_goal"):
        renderer.render(np.zeros(2), np.zeros(3))


def test_stick_default_is_unchanged() -> None:
    from etmpc_gym.rendering import StickFigureRenderer

    env = gym.make("etmpc_gym/TwoLinkArm-v0", render_mode="rgb_array", width=96, height=96)
    env.reset(seed=0)
    robot = env.unwrapped.robot
    expected = StickFigureRenderer(robot.model, 96, 96).render(robot.x_start[:2], robot.x_goal[:2])
    np.testing.assert_array_equal(env.render(), expected)


def test_trigger_env_draws_its_plan_in_mesh_mode() -> None:
    env = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0", render_mode="rgb_array", renderer="mesh", width=128, height=128
    )
    follow_plan(env)
    env.reset(seed=0)
    before = env.render()
    assert not _mask(before, PLAN_COLOR).any()  # no plan before the first solve
    env.step(1)
    states = plan_states(env.unwrapped)
    assert states is not None and states.shape[1] == 4 and len(states) == env.unwrapped.horizon
    assert _mask(env.render(), PLAN_COLOR).sum() > 10
    env.close()


def test_tracking_task_draws_its_reference() -> None:
    from etmpc_gym.viewer.scene import scene_of

    env = gym.make("etmpc_gym/TwoLinkArmReach-v0", task="track")
    env.reset(seed=0)
    base = env.unwrapped
    scene = scene_of(base, EndEffector(base.robot.model))
    assert scene.reference is not None and scene.reference.shape[1] == 3 and len(scene.reference) > 10
    assert scene.plan is None


def test_human_mode_without_meshcat_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "meshcat", None)  # an import of it now fails
    env = gym.make("etmpc_gym/TwoLinkArm-v0", render_mode="human")
    with pytest.raises(gym.error.DependencyNotInstalled, match=r"etmpc_gym\[viewer\]"):
        env.reset(seed=0)


def test_human_mode_is_the_envs_own_not_gymnasiums_pygame_wrapper() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", render_mode="human")
    assert "HumanRendering" not in str(env)
    assert env.unwrapped.render_mode == "human"


def test_human_mode_sends_the_scene_to_meshcat() -> None:
    pytest.importorskip("meshcat", reason="the viewer extra (meshcat) is not installed")
    from etmpc_gym.viewer.human import MeshcatViewer

    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", render_mode="human", max_episode_steps=5)
    follow_plan(env)
    base = env.unwrapped.torque_env
    try:
        env.reset(seed=0)  # starts the viewer (a MeshCat server on this machine)
        viewer = base._renderer.viewer
        assert isinstance(viewer, MeshcatViewer)
        assert viewer.url.startswith("http://127.0.0.1:")
        sent: list[dict] = []
        window = viewer.viewer.window
        original = window.send

        def record(command):
            sent.append(command.lower())
            return original(command)

        window.send = record
        assert env.render() is None  # human mode draws, it returns nothing
        env.step(1)
        paths = [c["path"] for c in sent]
        assert any(c["type"] == "set_object" and c["path"].endswith("etmpc/plan") for c in sent)
        assert any(c["type"] == "set_transform" and "etmpc/robot" in c["path"] for c in sent)
        plan = next(c for c in sent if c["path"].endswith("etmpc/plan"))
        array = plan["object"]["geometries"][0]["data"]["attributes"]["position"]["array"]
        points = np.frombuffer(array.data, np.float32)  # a msgpack extension holding the float32 bytes
        assert len(points) == 3 * (env.unwrapped.horizon + 1), paths  # now, then the plan to its end
        proc = viewer.viewer.window.server_proc
    finally:
        env.close()
    assert proc is not None and proc.poll() is not None  # the server it started is stopped


def test_viewer_package_imports_light() -> None:
    code = (
        "import sys, etmpc_gym.viewer, etmpc_gym.envs.manipulator; "
        "bad = [m for m in ('meshcat', 'PIL', 'matplotlib', 'etmpc_gym.viewer.meshes') if m in sys.modules]; "
        "assert not bad, bad"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
