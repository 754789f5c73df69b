"""Tests for the CasADi articulated-body algorithm in ``etmpc_gym.mpc.symbolic``."""

from __future__ import annotations

import importlib.metadata
from functools import cache
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.mpc.symbolic import continuous_dynamics, forward_dynamics, rk4_step

ROBOTS = Path(
    str(
        importlib.metadata.distribution("example-robot-data").locate_file(
            "cmeel.prefix/share/example-robot-data/robots"
        )
    )
)
URDFS = {
    "double_pendulum": "double_pendulum_description/urdf/double_pendulum.urdf",
    "twodof": "asr_twodof_description/urdf/TwoDofs.urdf",
    "ur5": "ur_description/urdf/ur5_robot.urdf",
    "panda": "panda_description/urdf/panda.urdf",
    "z1": "z1_description/urdf/z1.urdf",
    "so101": "so_arm_description/urdf/so101.urdf",
}
MODEL_NAMES = ["sample_manipulator", *URDFS, "panda_locked", "ur5_two_link"]
UR5_LOCKED = ("shoulder_pan_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")


@cache
def build_model(name: str) -> pin.Model:
    """Build (and cache) one of the test models by name."""
    if name == "sample_manipulator":
        return pin.buildSampleModelManipulator()
    if name == "panda_locked":
        full = build_model("panda")
        locked = [full.getJointId("panda_finger_joint1"), full.getJointId("panda_finger_joint2")]
        return pin.buildReducedModel(full, locked, pin.neutral(full))
    if name == "ur5_two_link":  # the project's planar 2-link arm: UR5 shoulder-lift + elbow
        full = build_model("ur5")
        locked = [full.getJointId(joint) for joint in UR5_LOCKED]
        return pin.buildReducedModel(full, locked, np.zeros(full.nq))
    return pin.buildModelFromUrdf(str(ROBOTS / URDFS[name]))


@cache
def aba_function(name: str) -> ca.Function:
    """Build (and cache) the symbolic forward dynamics of a test model."""
    return forward_dynamics(build_model(name))


def random_state(rng: np.random.Generator, nv: int) -> tuple[np.ndarray, ...]:
    """Draw a random ``(q, v, tau)`` triple."""
    q = rng.uniform(-np.pi, np.pi, nv)
    v = rng.uniform(-3.0, 3.0, nv)
    tau = rng.uniform(-20.0, 20.0, nv)
    return q, v, tau


def numpy_rk4(model: pin.Model, x: np.ndarray, u: np.ndarray, dt: float, substeps: int):
    """Independent numpy RK4 on top of ``pin.aba`` (the plant's formula)."""
    data = model.createData()
    nv = model.nv

    def f(xx: np.ndarray) -> np.ndarray:
        ddq = pin.aba(model, data, xx[:nv], xx[nv:], u)
        return np.concatenate([xx[nv:], ddq])

    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_forward_dynamics_matches_pinocchio_aba(name: str) -> None:
    model = build_model(name)
    data = model.createData()
    f = aba_function(name)
    assert f.name() == "aba"
    assert f.name_in() == ["q", "v", "tau"]
    assert f.size_in(0) == (model.nv, 1)
    assert f.size_out(0) == (model.nv, 1)
    rng = np.random.default_rng(1234)
    for _ in range(25):
        q, v, tau = random_state(rng, model.nv)
        expected = pin.aba(model, data, q, v, tau).copy()
        got = np.asarray(f(q, v, tau)).ravel()
        np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("name", ["double_pendulum", "ur5", "panda_locked"])
def test_forward_dynamics_at_rest_is_gravity_only(name: str) -> None:
    model = build_model(name)
    data = model.createData()
    q = pin.neutral(model)
    zero = np.zeros(model.nv)
    expected = pin.aba(model, data, q, zero, zero)
    got = np.asarray(aba_function(name)(q, zero, zero)).ravel()
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-9)


def test_full_panda_with_prismatic_unaligned_fingers() -> None:
    # The unlocked Panda has a JointModelPY and a JointModelPrismaticUnaligned.
    model = build_model("panda")
    kinds = {model.joints[j].shortname() for j in range(1, model.njoints)}
    assert "JointModelPrismaticUnaligned" in kinds
    data = model.createData()
    f = aba_function("panda")
    rng = np.random.default_rng(7)
    for _ in range(10):
        q, v, tau = random_state(rng, model.nv)
        expected = pin.aba(model, data, q, v, tau).copy()
        np.testing.assert_allclose(np.asarray(f(q, v, tau)).ravel(), expected, rtol=1e-10, atol=1e-9)


def test_revolute_unaligned_and_gravity_direction() -> None:
    # Replace an aligned axis by an unaligned one and tilt gravity.
    model = pin.Model()
    axes = [np.array([1.0, 2.0, -0.5]), np.array([0.0, 0.0, 1.0]), np.array([0.3, -1.0, 0.2])]
    parent = 0
    rng = np.random.default_rng(3)
    for i, axis in enumerate(axes):
        axis = axis / np.linalg.norm(axis)
        joint = pin.JointModelRevoluteUnaligned(axis) if i != 1 else pin.JointModelPrismaticUnaligned(axis)
        placement = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
        parent = model.addJoint(parent, joint, placement, f"j{i}")
        model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
    model.gravity.linear = np.array([1.0, -2.0, -9.0])
    data = model.createData()
    f = forward_dynamics(model)
    for _ in range(10):
        q, v, tau = random_state(rng, model.nv)
        expected = pin.aba(model, data, q, v, tau).copy()
        np.testing.assert_allclose(np.asarray(f(q, v, tau)).ravel(), expected, rtol=1e-10, atol=1e-9)


def test_continuous_dynamics_layout() -> None:
    model = build_model("ur5")
    f = continuous_dynamics(model, name="ur5_f")
    assert f.name() == "ur5_f"
    assert f.name_in() == ["x", "u"]
    assert f.size_in(0) == (2 * model.nv, 1)
    assert f.size_in(1) == (model.nv, 1)
    rng = np.random.default_rng(5)
    q, v, tau = random_state(rng, model.nv)
    xdot = np.asarray(f(np.concatenate([q, v]), tau)).ravel()
    np.testing.assert_array_equal(xdot[: model.nv], v)
    expected = pin.aba(model, model.createData(), q, v, tau)
    np.testing.assert_allclose(xdot[model.nv :], expected, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize(
    ("name", "dt", "substeps"),
    [
        ("double_pendulum", 0.01, 1),
        ("ur5_two_link", 0.02, 1),
        ("ur5", 0.02, 1),
        ("panda_locked", 0.05, 4),
        ("z1", 0.01, 2),
    ],
)
def test_rk4_step_matches_numpy_rk4(name: str, dt: float, substeps: int) -> None:
    model = build_model(name)
    step = rk4_step(continuous_dynamics(model), dt, substeps=substeps, name="step")
    assert step.name() == "step"
    assert step.name_in() == ["x", "u"]
    rng = np.random.default_rng(99)
    for _ in range(10):
        q, v, tau = random_state(rng, model.nv)
        x = np.concatenate([q, v])
        expected = numpy_rk4(model, x, tau, dt, substeps)
        got = np.asarray(step(x, tau)).ravel()
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_rk4_step_accepts_mx_function() -> None:
    model = build_model("double_pendulum")
    f = continuous_dynamics(model)
    xs, us = ca.MX.sym("x", 2 * model.nv), ca.MX.sym("u", model.nv)
    f_mx = ca.Function("f_mx", [xs, us], [f(xs, us)])
    step_sx = rk4_step(f, 0.01, substeps=2)
    step_mx = rk4_step(f_mx, 0.01, substeps=2)
    assert step_mx.is_a("MXFunction")
    x, u = np.array([0.3, -0.2, 1.0, 0.5]), np.array([0.1, -0.4])
    np.testing.assert_allclose(np.asarray(step_mx(x, u)), np.asarray(step_sx(x, u)), rtol=1e-14)


@pytest.mark.parametrize(("dt", "substeps"), [(0.0, 1), (-0.1, 1), (0.1, 0), (0.1, 1.5)])
def test_rk4_step_rejects_bad_arguments(dt: float, substeps: float) -> None:
    f = continuous_dynamics(build_model("double_pendulum"))
    with pytest.raises(ValueError):
        rk4_step(f, dt, substeps=substeps)  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None, database=None)
@given(
    q=st.lists(st.floats(-10.0, 10.0), min_size=2, max_size=2),
    v=st.lists(st.floats(-20.0, 20.0), min_size=2, max_size=2),
    tau=st.lists(st.floats(-100.0, 100.0), min_size=2, max_size=2),
)
def test_property_two_link_arm_matches_aba(q: list[float], v: list[float], tau: list[float]) -> None:
    model = build_model("twodof")
    expected = pin.aba(model, model.createData(), np.array(q), np.array(v), np.array(tau))
    got = np.asarray(aba_function("twodof")(q, v, tau)).ravel()
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-9)


def test_continuous_joints_are_rejected() -> None:
    path = ROBOTS / "double_pendulum_description/urdf/double_pendulum_continuous.urdf"
    model = pin.buildModelFromUrdf(str(path))
    assert (model.nq, model.nv) == (4, 2)
    first = model.names[1]
    with pytest.raises(ValueError, match=first) as excinfo:
        forward_dynamics(model)
    assert "JointModelRUBX" in str(excinfo.value)
    with pytest.raises(ValueError, match=first):
        continuous_dynamics(model)


@pytest.mark.parametrize(
    "joint",
    [pin.JointModelFreeFlyer(), pin.JointModelSpherical(), pin.JointModelPlanar()],
    ids=["free_flyer", "spherical", "planar"],
)
def test_multi_dof_joints_are_rejected(joint: pin.JointModel) -> None:
    model = pin.Model()
    jid = model.addJoint(0, joint, pin.SE3.Identity(), "bad_joint")
    model.appendBodyToJoint(jid, pin.Inertia.Random(), pin.SE3.Identity())
    with pytest.raises(ValueError, match="bad_joint"):
        forward_dynamics(model)


def test_expression_stays_small() -> None:
    # O(n) ABA: a 7-DoF arm must stay at a few thousand SX nodes.
    assert aba_function("twodof").n_nodes() < 200
    assert aba_function("ur5").n_nodes() < 2500
    assert aba_function("panda_locked").n_nodes() < 4000
