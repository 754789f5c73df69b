"""`benchmarks.tube_certificate --start-fraction`: the 2-link tube designed for a task that starts closer."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import tube_certificate
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.robots import load_robot

#: A run that designs and prints the bound "if proven" of the design's own rate, on a budget of one cell.
TINY = ["--gamma", "0.01", "--steps", "1", "--estimate", "0", "1", "--max-cells", "1", "--max-seconds", "1"]


@pytest.mark.parametrize("fraction", [0.25, 0.5, 1.0])
def test_moved_start_is_the_start_the_environment_carries(fraction: float) -> None:
    robot = load_robot("two_link")
    moved = tube_certificate.moved_start(robot, fraction)
    env = ManipulatorEnv(robot="two_link", start_fraction=fraction)
    np.testing.assert_allclose(moved.x_start, env.robot.x_start, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(moved.x_goal, robot.x_goal)
    assert (moved is robot) == (fraction == 1.0)


@pytest.mark.parametrize("fraction", [0.0, -0.5, 1.5, float("nan"), True, "0.5"])
def test_moved_start_rejects_fractions_outside_the_unit_interval(fraction: object) -> None:
    with pytest.raises(ValueError, match="start fraction"):
        tube_certificate.moved_start(load_robot("two_link"), fraction)  # type: ignore[arg-type]


@pytest.mark.parametrize("value", ["0", "1.5", "-1"])
def test_the_command_line_rejects_a_start_fraction_outside_the_unit_interval(value: str, capsys) -> None:
    with pytest.raises(SystemExit):
        tube_certificate.main([*TINY, "--start-fraction", value])
    assert "--start-fraction must be in (0, 1]" in capsys.readouterr().err


def test_a_halfway_start_shrinks_the_designed_region(capsys) -> None:
    full = tube_certificate.main(TINY)[0.01]
    half = tube_certificate.main([*TINY, "--start-fraction", "0.5"])[0.01]
    out = capsys.readouterr().out
    assert "start fraction 0.5," in out and "start fraction 1," in out
    goal = load_robot("two_link").x_goal
    # The positions span start and goal: the shoulder's upper end moves with the start, by half the travel.
    travel = np.pi / 2
    assert full["x_hi"][0] - half["x_hi"][0] == pytest.approx(travel / 2, abs=1e-9)
    np.testing.assert_array_equal(half["x_lo"][:2], full["x_lo"][:2])  # the goal's side is unchanged
    assert np.all(half["x_lo"][:2] < goal[:2]) and np.all(goal[:2] < half["x_hi"][:2])
    # The shoulder's velocity box is the travel floor, |q_goal - q_start| / (N dt) up to a factor: halved.
    assert half["x_hi"][2] == pytest.approx(full["x_hi"][2] / 2, rel=1e-9)
    assert half["x_lo"][2] == pytest.approx(full["x_lo"][2] / 2, rel=1e-9)
    width = lambda row: row["x_hi"] - row["x_lo"]  # noqa: E731
    assert np.all(width(half) <= width(full) + 1e-12)
    # The bound "if proven" is redone on the shorter task's design: its own rate, spreads 5 % larger.
    assert half["targets"][0]["target"] == pytest.approx(half["falsified"])
    assert 0 < half["targets"][0]["bound_if_proven"] <= half["bound_falsified"] * (1 + 1e-9)
    assert half["bound_falsified"] < full["bound_falsified"]  # the elbow's velocity box shrinks too


def test_the_halfway_region_holds_periodic_nmpc_from_the_halfway_start(capsys) -> None:
    args = [*TINY, "--region", "halfway", "--start-fraction", "0.5", "--closed-loop", "1"]
    args += ["--loop-steps", "8"]
    row = tube_certificate.main(args)[0.01]
    loop = row["closed_loop"]
    assert loop["steps"] == 8 and loop["failed_solves"] == 0
    assert loop["u_r_exits"] == 0 and loop["x_r_exits"] == 0
    # The first plan accelerates the shoulder with the box's lower torque, and the inputs lie in U_R.
    assert np.all(row["u_lo"] - 1e-6 <= loop["u_low"]) and np.all(loop["u_high"] <= row["u_hi"] + 1e-6)
    assert loop["u_low"][0] < row["u_lo"][0] + 1.0
    assert row["x_hi"][0] < load_robot("two_link").x_start[0]  # the region stops short of the full start
    assert "0 failed solves" in capsys.readouterr().out
