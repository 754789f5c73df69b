"""The project's warning classes: one base, none a RuntimeWarning, so filters hide exactly one kind."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from etmpc_gym import errors
from etmpc_gym.robots import load_robot

CLASSES = [
    getattr(errors, name) for name in errors.__all__ if name not in ("EtmpcGymWarning", "breach", "warn")
]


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


def test_a_warning_from_deep_inside_points_at_the_users_line() -> None:
    import gymnasium as gym

    from etmpc_gym.mpc import MPCSettings

    with pytest.warns(errors.GuaranteeWarning) as caught:
        settings = MPCSettings(horizon=5)
        gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0",
            mpc_settings=settings,
            disturbance="uniform",
            disturbance_bound=0.05,
        )
    assert {w.filename for w in caught} == {__file__}


def test_the_breach_is_stated_with_its_size() -> None:
    assert "slightly above the robust-feasibility bound 0.01 (1.2x)" in errors.breach(0.012, 0.01)
    assert "is above" in errors.breach(0.05, 0.01) and "(5x)" in errors.breach(0.05, 0.01)
    assert "far above" in errors.breach(5.0, 0.01) and "(500x)" in errors.breach(5.0, 0.01)
    assert "covers none at all" in errors.breach(0.01, 8e-29)
    assert "covers none at all" in errors.breach(0.01, 0.0)
    assert errors.breach(5.0, 0.01) != errors.breach(0.012, 0.01)
