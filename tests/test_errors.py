"""The project's warning classes: one base, none a RuntimeWarning, so filters hide exactly one kind."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from etmpc_gym import errors
from etmpc_gym.robots import load_robot

CLASSES = [getattr(errors, name) for name in errors.__all__ if name != "EtmpcGymWarning"]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_warning_is_the_projects_and_not_a_runtime_warning(cls) -> None:
    assert issubclass(cls, errors.EtmpcGymWarning)
    assert not issubclass(cls, RuntimeWarning)


def test_filtering_guarantee_warnings_keeps_the_others_and_numpys() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.simplefilter("ignore", errors.GuaranteeWarning)
        warnings.warn("void", errors.GuaranteeWarning, stacklevel=1)
        warnings.warn("cache", errors.CacheWarning, stacklevel=1)
        with np.errstate(over="warn"):
            np.float64(1e300) * np.float64(1e300)
    assert [w.category for w in caught] == [errors.CacheWarning, RuntimeWarning]


def test_the_robust_nmpc_above_its_bound_warns_with_a_guarantee_warning() -> None:
    from etmpc_gym.mpc import MPCSettings, RobustNMPC

    with pytest.warns(errors.GuaranteeWarning, match="robust-feasibility bound|tightening radius"):
        RobustNMPC(load_robot("two_link"), MPCSettings(horizon=5, disturbance_bound=0.05))
