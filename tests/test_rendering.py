"""Tests for the pure-numpy stick-figure renderer."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from etmpc_gym.rendering import (
    BACKGROUND_COLOR,
    BASE_COLOR,
    LINK_COLOR,
    VIEWS,
    StickFigureRenderer,
)
from etmpc_gym.robots import load_robot


@pytest.fixture(scope="module")
def pendulum() -> pin.Model:
    return load_robot("double_pendulum").model


@pytest.fixture(scope="module")
def twodof() -> pin.Model:
    return load_robot("asr_twodof").model


@pytest.fixture(scope="module")
def ur5() -> pin.Model:
    return load_robot("ur5").model


@pytest.fixture(scope="module")
def panda() -> pin.Model:
    return load_robot("panda").model


def _link_mask(image: np.ndarray) -> np.ndarray:
    return np.all(image == np.array(LINK_COLOR, dtype=np.uint8), axis=-1)


def _centroid(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), rows.mean()])


def _cart_arm(prismatic_axis: np.ndarray) -> pin.Model:
    """A prismatic joint (along `prismatic_axis`) carrying a revolute joint about world y."""
    model = pin.Model()
    j1 = model.addJoint(0, pin.JointModelPrismaticUnaligned(prismatic_axis), pin.SE3.Identity(), "slide")
    model.appendBodyToJoint(j1, pin.Inertia.FromSphere(1.0, 0.05), pin.SE3.Identity())
    placement = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1]))
    j2 = model.addJoint(j1, pin.JointModelRY(), placement, "hinge")
    rod = pin.Inertia(1.0, np.array([0.0, 0.0, 0.25]), np.eye(3) * 1e-3)
    model.appendBodyToJoint(j2, rod, pin.SE3.Identity())
    return model


@pytest.mark.parametrize(("width", "height"), [(480, 480), (320, 200), (97, 203)])
def test_shape_and_dtype(pendulum: pin.Model, width: int, height: int) -> None:
    renderer = StickFigureRenderer(pendulum, width=width, height=height)
    image = renderer.render(np.zeros(pendulum.nq))
    assert image.shape == (height, width, 3)
    assert image.dtype == np.uint8


def test_shape_and_dtype_3d(panda: pin.Model) -> None:
    renderer = StickFigureRenderer(panda, width=200, height=120)
    image = renderer.render(pin.neutral(panda), q_goal=pin.neutral(panda) + 0.3)
    assert image.shape == (120, 200, 3)
    assert image.dtype == np.uint8


@pytest.mark.parametrize("name", ["pendulum", "twodof", "ur5", "panda"])
def test_not_blank_and_changes_with_q(name: str, request: pytest.FixtureRequest) -> None:
    model = request.getfixturevalue(name)
    renderer = StickFigureRenderer(model)
    q0 = pin.neutral(model)
    image0 = renderer.render(q0)
    background = np.all(image0 == np.array(BACKGROUND_COLOR, dtype=np.uint8), axis=-1)
    assert 0.01 < 1.0 - background.mean() < 0.9
    assert _link_mask(image0).sum() > 100
    q1 = q0.copy()
    q1[0] += 1.0
    q1[-1] -= 0.5
    image1 = renderer.render(q1)
    assert (image0 != image1).any(axis=-1).sum() > 100


def test_render_returns_fresh_arrays(pendulum: pin.Model) -> None:
    renderer = StickFigureRenderer(pendulum, 64, 64)
    goal = np.array([0.5, 0.5])
    first = renderer.render(np.zeros(2), goal)
    snapshot = first.copy()
    first[:] = 0
    second = renderer.render(np.zeros(2), goal)
    np.testing.assert_array_equal(second, snapshot)


def test_goal_ghost_is_drawn(pendulum: pin.Model) -> None:
    renderer = StickFigureRenderer(pendulum)
    q = np.zeros(2)
    plain = renderer.render(q)
    with_goal = renderer.render(q, q_goal=np.array([1.2, -0.8]))
    assert (plain != with_goal).any(axis=-1).sum() > 100
    # The robot itself is drawn on top of the ghost: its link pixels are unchanged.
    np.testing.assert_array_equal(_link_mask(plain), _link_mask(with_goal))


def test_planar_detection(pendulum: pin.Model, twodof: pin.Model, ur5: pin.Model, panda: pin.Model) -> None:
    assert StickFigureRenderer(pendulum).planar is True
    assert StickFigureRenderer(twodof).planar is True
    assert StickFigureRenderer(ur5).planar is False
    assert StickFigureRenderer(panda).planar is False


def test_planar_detection_with_prismatic_joint() -> None:
    # Sliding in the plane of the hinge (x, normal to the y axis) is planar; along the hinge axis it is not.
    assert StickFigureRenderer(_cart_arm(np.array([1.0, 0.0, 0.0])), 64, 64).planar is True
    assert StickFigureRenderer(_cart_arm(np.array([0.0, 1.0, 0.0])), 64, 64).planar is False


def test_forced_views(pendulum: pin.Model, ur5: pin.Model) -> None:
    assert StickFigureRenderer(pendulum, view="3d").planar is False
    assert StickFigureRenderer(ur5, view="planar").planar is True
    for model, view in ((pendulum, "3d"), (ur5, "planar")):
        image = StickFigureRenderer(model, 160, 120, view=view).render(pin.neutral(model) + 0.4)
        assert image.shape == (120, 160, 3)
        assert _link_mask(image).sum() > 20


def test_link_pixels_move_sideways(pendulum: pin.Model) -> None:
    renderer = StickFigureRenderer(pendulum)
    up = _centroid(_link_mask(renderer.render(np.array([0.0, 0.0]))))
    turned = _centroid(_link_mask(renderer.render(np.array([np.pi / 2, 0.0]))))
    # At q = 0 the arm points up; a quarter turn about the axis lays it flat. Positive rotations are drawn
    # counter-clockwise, so it goes to the left (and its centroid comes down towards the shoulder).
    assert turned[0] < up[0] - 40
    assert turned[1] > up[1] + 20
    # And back: a quarter turn the other way lays it to the right, symmetric about the shoulder column.
    other = _centroid(_link_mask(renderer.render(np.array([-np.pi / 2, 0.0]))))
    assert other[0] > up[0] + 40
    assert abs((other[0] - up[0]) + (turned[0] - up[0])) < 10


def test_top_view_rotation_is_counter_clockwise(twodof: pin.Model) -> None:
    renderer = StickFigureRenderer(twodof)
    straight = _centroid(_link_mask(renderer.render(np.array([0.0, 0.0]))))
    turned = _centroid(_link_mask(renderer.render(np.array([np.pi / 2, 0.0]))))
    # Seen from above (z towards the viewer), the arm along +x turns towards +y: from right to up.
    assert turned[1] < straight[1] - 40
    assert abs(turned[0] - straight[0]) > 20


def test_scale_is_fixed(pendulum: pin.Model) -> None:
    renderer = StickFigureRenderer(pendulum)
    # Link lengths on screen do not depend on the configuration: the pixel count of the links stays put.
    counts = [_link_mask(renderer.render(np.array([a, 0.0]))).sum() for a in (0.0, 0.7, 2.0)]
    assert max(counts) - min(counts) < 0.15 * max(counts)
    # The base square (with the fixed shoulder link over it) does not move.
    base = np.array(BASE_COLOR, dtype=np.uint8)
    a = np.all(renderer.render(np.array([0.0, 0.0])) == base, axis=-1)
    b = np.all(renderer.render(np.array([2.0, 1.0])) == base, axis=-1)
    assert a.sum() > 20
    np.testing.assert_array_equal(a, b)


def test_whole_robot_stays_in_frame(panda: pin.Model) -> None:
    renderer = StickFigureRenderer(panda, 120, 120)
    rng = np.random.default_rng(1)
    lower, upper = panda.lowerPositionLimit, panda.upperPositionLimit
    for _ in range(20):
        image = renderer.render(rng.uniform(lower, upper))
        border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
        assert not np.all(border == np.array(LINK_COLOR, dtype=np.uint8), axis=-1).any()


@pytest.mark.parametrize("view", ["", "Planar", "2d", "ortho", None])
def test_bad_view_raises(pendulum: pin.Model, view: object) -> None:
    with pytest.raises(ValueError, match="view") as info:
        StickFigureRenderer(pendulum, view=view)  # type: ignore[arg-type]
    for allowed in VIEWS:
        assert repr(allowed) in str(info.value)


@pytest.mark.parametrize(
    ("width", "height"), [(0, 480), (480, 0), (-5, 480), (480.0, 480), (480, "480"), (True, 480)]
)
def test_bad_size_raises(pendulum: pin.Model, width: object, height: object) -> None:
    with pytest.raises(ValueError, match=r"width|height"):
        StickFigureRenderer(pendulum, width=width, height=height)  # type: ignore[arg-type]


def test_bad_configuration_raises(pendulum: pin.Model) -> None:
    renderer = StickFigureRenderer(pendulum, 64, 64)
    with pytest.raises(ValueError, match="q"):
        renderer.render(np.zeros(3))
    with pytest.raises(ValueError, match="q_goal"):
        renderer.render(np.zeros(2), q_goal=np.array([np.nan, 0.0]))


def test_light_import() -> None:
    # Load the module file on its own (not through the package) and check no graphics library came along.
    path = Path(__file__).resolve().parents[1] / "etmpc_gym" / "rendering.py"
    code = (
        "import importlib.util, sys; "
        f"spec = importlib.util.spec_from_file_location('rendering', {str(path)!r}); "
        "module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module); "
        "bad = [m for m in ('matplotlib', 'PIL', 'OpenGL', 'pyglet', 'pygame', 'cv2') if m in sys.modules]; "
        "assert not bad, bad"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr


def test_project_matches_the_drawn_base(pendulum: pin.Model) -> None:
    renderer = StickFigureRenderer(pendulum, 120, 120)
    image = renderer.render(np.zeros(pendulum.nq))
    base = np.all(image == np.array(BASE_COLOR, dtype=np.uint8), axis=-1)
    np.testing.assert_allclose(renderer.project(np.zeros(3))[0], _centroid(base), atol=1.0)
    basis = renderer.basis
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-12)  # an orthonormal camera
    basis[:] = 0  # a copy: the renderer's camera is its own
    assert np.abs(renderer.basis).sum() > 0
