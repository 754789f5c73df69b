"""Physical checks of a URDF at load time: masses, inertias, axes and limits, naming the link or joint."""

from __future__ import annotations

import pytest

from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.robots import load_robot

INERTIA = 'ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"'


def _urdf(folder, *, mass1="1.0", mass2="1.0", inertia=INERTIA, axis="0 0 1", effort="50", velocity="3",
          inertial=True, lower="-3", upper="3"):  # fmt: skip
    def link(name: str, mass: str) -> str:
        body = f'<inertial><origin xyz="0 0 0.25"/><mass value="{mass}"/><inertia {inertia}/></inertial>'
        return f'<link name="{name}">{body if inertial else ""}</link>'

    limit = f'<limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="{velocity}"/>'
    text = f"""<robot name="arm"><link name="base"/>{link("upper_arm", mass1)}{link("forearm", mass2)}
<joint name="shoulder" type="revolute"><parent link="base"/><child link="upper_arm"/>
  <axis xyz="{axis}"/><origin xyz="0 0 0"/>{limit}</joint>
<joint name="elbow" type="revolute"><parent link="upper_arm"/><child link="forearm"/>
  <axis xyz="0 1 0"/><origin xyz="0 0 0.5"/>{limit}</joint></robot>"""
    path = folder / "arm.urdf"
    path.write_text(text)
    return path


def test_a_valid_urdf_loads_and_runs(tmp_path) -> None:
    robot = load_robot(_urdf(tmp_path))
    env = ManipulatorEnv(robot)
    env.reset(seed=0)
    obs, *_ = env.step(robot.u_goal)
    assert obs.shape == (4,)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"inertial": False}, "link 'upper_arm' \\(moved by joint 'shoulder'\\) has mass 0.0"),
        ({"mass2": "0"}, "link 'forearm' \\(moved by joint 'elbow'\\) has mass 0.0"),
        ({"mass1": "-2"}, "link 'upper_arm' .* has mass -2.0"),
        ({"inertia": INERTIA.replace('ixx="0.01"', 'ixx="-0.01"')}, "an inertia that no body has"),
        ({"inertia": INERTIA.replace('izz="0.01"', 'izz="0.5"')}, "each at most the sum of the other two"),
        ({"axis": "0 0 0"}, "joint 'shoulder' has the axis \\[0.0, 0.0, 0.0\\]"),
        # point masses on the shoulder's axis: nothing turns with it
        ({"inertia": INERTIA.replace("0.01", "0")}, "the mass matrix is singular .* mostly joint 'shoulder'"),
        ({"effort": "1e300"}, "joint 'shoulder' has the effort limit 1e\\+300"),
        ({"velocity": "1e-300"}, "joint 'shoulder' has the velocity limit 1e-300"),
        ({"lower": "-1e9", "upper": "1e9"}, "joint 'shoulder' has the position range 2e\\+09"),
    ],
)
def test_unphysical_urdfs_are_refused_naming_the_link_or_joint(tmp_path, changes, message) -> None:
    with pytest.raises(ValueError, match=message):
        load_robot(_urdf(tmp_path, **changes))


def test_limit_overrides_are_bounded_too(tmp_path) -> None:
    with pytest.raises(ValueError, match="effort limit 1e\\+12"):
        load_robot(_urdf(tmp_path), effort_limit=1e12)
