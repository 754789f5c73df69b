from __future__ import annotations

import pytest
from two_link_problem import N_TEST

from etmpc_gym.mpc.nmpc import RobustNMPC
from etmpc_gym.robots import load_robot


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Keep the on-disk cache of the NMPC constants inside the test session."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ETMPC_GYM_CACHE", str(tmp_path_factory.mktemp("etmpc_cache")))
    yield
    mp.undo()


# The 2-link arm and its robust NMPC at the tests' short horizon (modules that need another define their own).


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def mpc(two_link) -> RobustNMPC:
    """One NMPC per test module (modules that need another one define their own `mpc`)."""
    return RobustNMPC(two_link, horizon=N_TEST)
