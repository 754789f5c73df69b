"""The ancillary feedback's disk cache (`etmpc_gym.mpc.ancillary`): entries, integrity, keys."""

from __future__ import annotations

import numpy as np
import pytest

from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.mpc.tube_feedback import design_ancillary
from etmpc_gym.robots import load_robot


def _design_args(robot, F) -> tuple:
    # A state region with a quarter of the velocity box: over all of X the feedback does not contract
    # at the velocity and input corners.
    nq = robot.nq
    x_lo, x_hi = robot.x_min.copy(), robot.x_max.copy()
    x_lo[nq:], x_hi[nq:] = x_lo[nq:] / 4, x_hi[nq:] / 4
    return (F, nq, 0.05, x_lo, x_hi, robot.u_min, robot.u_max, np.arange(2, 4))


TUBE_KW = {"omega": 15.0, "zeta": 1.0, "input_fraction": (1.0, 0.3), "tube_radius": 0.05, "samples": 200}


def test_the_design_is_cached_on_disk_and_checked(mpc: RobustNMPC, tmp_path, monkeypatch) -> None:
    from etmpc_gym.errors import CacheWarning
    from etmpc_gym.mpc.ancillary import ancillary_cache_path

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    args = _design_args(mpc.robot, mpc.F)
    fresh = design_ancillary(*args, **TUBE_KW, centre=mpc.cost.u_goal, cache=True)
    entries = sorted((tmp_path / "ancillary").glob("*.json"))
    assert len(entries) == 1 and entries[0].with_name(entries[0].name + ".integrity").exists()
    loaded = design_ancillary(*args, **TUBE_KW, centre=mpc.cost.u_goal, cache=True)
    for name in ("P", "A_star", "state_spread", "input_spread", "u_lo", "u_hi"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(fresh, name))
    assert (loaded.rho, loaded.rho_sampled, loaded.disturbance_gain) == (
        fresh.rho,
        fresh.rho_sampled,
        fresh.disturbance_gain,
    )
    z, v = np.tile(mpc.cost.x_goal, (3, 1)) + 0.1, np.tile(mpc.cost.u_goal, (3, 1))
    np.testing.assert_array_equal(loaded.gains(z, v), fresh.gains(z, v))
    # Another argument, another entry; the uncached design equals the cached one.
    other = design_ancillary(*args, **TUBE_KW, cache=True)  # U_R about U's centre
    assert len(list((tmp_path / "ancillary").glob("*.json"))) == 2
    assert not np.array_equal(other.u_lo, fresh.u_lo)
    assert design_ancillary(*args, **TUBE_KW, centre=mpc.cost.u_goal).rho == fresh.rho
    # A damaged entry is deleted with a CacheWarning and recomputed.
    entries[0].write_text(entries[0].read_text().replace('"rho"', '"rhx"'))
    with pytest.warns(CacheWarning, match="ancillary design"):
        again = design_ancillary(*args, **TUBE_KW, centre=mpc.cost.u_goal, cache=True)
    assert again.rho == fresh.rho
    path = ancillary_cache_path({"F": b"x"})
    assert path.parent == tmp_path / "ancillary"


def test_the_cache_key_holds_the_model(tmp_path, monkeypatch) -> None:
    """Another mass, another RK4 map: the design is not shared."""
    import pinocchio as pin

    from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    robot = load_robot("two_link")
    heavier = robot.model.copy()
    inertia = heavier.inertias[2]
    heavier.inertias[2] = pin.Inertia(inertia.mass * 1.5, inertia.lever, inertia.inertia)
    for model in (robot.model, heavier):
        F = rk4_step(continuous_dynamics(model), 0.05)
        design_ancillary(*_design_args(robot, F), **TUBE_KW, cache=True)
    assert len(list((tmp_path / "ancillary").glob("*.json"))) == 2


def test_the_gains_along_a_plan_equal_the_symbolic_gain_and_survive_the_next_call(mpc: RobustNMPC) -> None:
    robot = mpc.robot
    anc = design_ancillary(*_design_args(robot, mpc.F), **TUBE_KW, centre=mpc.cost.u_goal)
    rng = np.random.default_rng(0)
    z = rng.uniform(robot.x_min / 8, robot.x_max / 8, (5, robot.nx))
    v = rng.uniform(robot.u_min / 8, robot.u_max / 8, (5, robot.nu))
    first = anc.gains(z, v)
    for i in range(5):
        np.testing.assert_array_equal(first[i], np.array(anc._gain(z[i], v[i])))
    kept = first.copy()
    anc.gains(z[::-1].copy(), v[::-1].copy())  # the same compiled map, other points
    np.testing.assert_array_equal(first, kept)  # a result is not a view of the map's buffers
