"""Fixtures of the mpc tests: the 2-link arm and its robust NMPC at the tests' short horizon."""

from __future__ import annotations

import pytest
from two_link_problem import N_TEST

from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.robots import load_robot


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def mpc(two_link) -> RobustNMPC:
    """One NMPC per test module (modules that need another one define their own `mpc`)."""
    return RobustNMPC(two_link, horizon=N_TEST)
