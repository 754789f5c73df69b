"""The rules' bookkeeping (`RuleMonitor`) and the trigger environment without it (`observe_rules=False`)."""

from __future__ import annotations

import math
import types

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import etmpc_gym  # noqa: F401
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.rules import RATIO_CAP, RULE_INFO_KEYS, RuleMonitor, distance, ratio

SMALL = MPCSettings(horizon=15)


def test_ratio_conventions() -> None:
    assert ratio(0.0, 0.0) == 0.0
    assert ratio(1.0, 0.0) == RATIO_CAP
    assert ratio(-1.0, 0.0) == -RATIO_CAP
    assert ratio(3.0, 2.0) == 1.5
    assert ratio(math.nan, 2.0) == RATIO_CAP  # undefined: violated, never NaN in an observation
    assert ratio(math.inf, math.inf) == RATIO_CAP
    assert ratio(1e300, 1e-300) == RATIO_CAP and ratio(4e13, 1.0) == RATIO_CAP


@given(st.floats(), st.floats())
def test_ratio_is_the_quotient_saturated(numerator: float, denominator: float) -> None:
    r = ratio(numerator, denominator)
    assert math.isfinite(r) and abs(r) <= RATIO_CAP
    if denominator > 0 and math.isfinite(numerator) and abs(numerator / denominator) <= RATIO_CAP:
        assert r == numerator / denominator
    elif not denominator > 0 and numerator == 0:
        assert r == 0.0


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-1e308, 1e308), min_size=4, max_size=4),
    st.lists(st.floats(-1e308, 1e308), min_size=4, max_size=4),
    st.floats(0, 1e308),
    st.floats(0, 1e308),
    st.sampled_from([1.0, 2.0, 3.0]),
    st.booleans(),
)
def test_the_rules_saturate_for_extreme_states_and_bounds(x, xhat, e, bound, omega, continuous) -> None:
    # No OverflowError and no inf or NaN ratio, however far the state and however large the bound.
    monitor = RuleMonitor(_constants(omega), bound, 1.0, np.zeros(4), 0.05, continuous)
    monitor.restart(_LinearBounds())
    for m in (1, 2, 3):
        if continuous:
            monitor._last_19 = monitor._rule_19(e, xhat, m * 0.05)
        monitor.after_step(m, x, xhat, e)
        for value in (monitor.ratio_a, monitor.ratio_b, monitor.ratio_19, monitor.ratio_19_printed):
            assert math.isfinite(value) and abs(value) <= RATIO_CAP


class _LinearBounds:
    """A stand-in for `PlanBounds`: `L_Zj e = (m + 1) e`, and (19)'s left side `e`."""

    def tail_cost_change(self, m: int, e: float) -> float:
        return (m + 1) * e

    def continuous_lhs(self, t: float, e: float, xhat: np.ndarray) -> float:
        return e


def _constants(omega: float = 2.0) -> types.SimpleNamespace:
    return types.SimpleNamespace(
        omega=omega,
        alpha_cost=0.5,
        lambda_min_Q=1.0,
        L_F=1.0,
        L_E=1.0,
        mu=lambda s, g: g * s,
        gamma=lambda s, g: g,
    )


def test_the_discrete_rules_by_hand() -> None:
    goal = np.zeros(2)
    monitor = RuleMonitor(_constants(), 0.0, 1.0, goal, 0.1, continuous=False)
    monitor.restart(_LinearBounds())
    states = [np.array([3.0, 4.0]), np.array([0.0, 2.0])]  # ||x||^2 = 25, then 4
    errors = [0.1, 0.3]
    monitor.after_step(1, states[0], states[0], errors[0])
    assert monitor.ratio_a == pytest.approx(2 * 0.1 / (0.5 * 25))
    assert monitor.ratio_b == 0.0  # (24b) does not apply at j = 0
    monitor.after_step(2, states[1], states[1], errors[1])
    assert monitor.ratio_a == pytest.approx(3 * 0.3 / (0.5 * 29))
    assert monitor.ratio_b == pytest.approx((3 * 0.3 - 2 * 0.1) / (0.5 * 25))
    assert monitor.info["S_j_over_sigma"] == pytest.approx(0.5 * 29)
    monitor.clear()
    assert (monitor.ratio_a, monitor.ratio_b) == (0.0, 0.0)
    assert set(monitor.info) == set(RULE_INFO_KEYS) and not any(monitor.info.values())


def test_restart_forgets_the_sums() -> None:
    monitor = RuleMonitor(_constants(), 0.0, 1.0, np.zeros(2), 0.1, continuous=False)
    monitor.restart(_LinearBounds())
    x, xhat = np.ones(2), np.full(2, 0.9)
    monitor.after_step(1, x, xhat, 0.2)
    first = (monitor.ratio_a, monitor.ratio_19)
    monitor.after_step(2, x, xhat, 0.2)
    assert monitor.ratio_19 > 0
    monitor.restart(_LinearBounds())
    assert (monitor.ratio_a, monitor.ratio_19) == (0.0, 0.0)
    monitor.after_step(1, x, xhat, 0.2)
    assert (monitor.ratio_a, monitor.ratio_19) == first


def _rollout(observe_rules: bool) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    env = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0",
        mpc_settings=SMALL,
        disturbance="uniform",
        disturbance_bound=0.005,
        report_timing=False,
        observe_rules=observe_rules,
    )
    obs, _ = env.reset(seed=3)
    observations, infos = [obs], []
    for k in range(12):
        obs, _, _, _, info = env.step(int(k % 4 == 0))
        observations.append(obs)
        infos.append(info)
    return np.array(observations), np.array([i["applied_input"] for i in infos]), infos


def test_without_the_rules_the_trajectory_is_the_same_and_the_ratios_read_zero() -> None:
    with_rules, inputs, _ = _rollout(True)
    without, inputs_without, infos = _rollout(False)
    env = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL).unwrapped
    s = env.obs_slices
    ratios = [s["ratio_24a"], s["ratio_24b"], s["ratio_19"], s["ratio_19_printed"]]
    np.testing.assert_array_equal(inputs, inputs_without)
    others = np.setdiff1d(np.arange(with_rules.shape[1]), ratios)
    np.testing.assert_array_equal(with_rules[:, others], without[:, others])
    assert np.any(with_rules[:, ratios] != 0) and not np.any(without[:, ratios])
    assert all(info[key] == 0.0 for info in infos for key in RULE_INFO_KEYS)


def test_without_the_rules_no_plan_analysis_is_built_unless_the_hold_needs_gains() -> None:
    plain = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL, observe_rules=False).unwrapped
    feedback = gym.make(
        "etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=SMALL, observe_rules=False, hold="feedback"
    ).unwrapped
    assert plain.analyzer is None and feedback.analyzer is not None


@given(
    st.lists(st.floats(-1e300, 1e300), min_size=1, max_size=14).flatmap(
        lambda a: st.tuples(st.just(a), st.lists(st.floats(-1e300, 1e300), min_size=len(a), max_size=len(a)))
    )
)
def test_distance_is_the_euclidean_norm_and_never_overflows(pair: tuple[list[float], list[float]]) -> None:
    a, b = (np.array(v) for v in pair)
    d = distance(a, b)
    assert math.isfinite(d)
    with np.errstate(over="ignore"):
        difference = a - b
    size = np.abs(difference)
    if np.all((size < 1e150) & ((size > 1e-150) | (size == 0))):  # where numpy's norm neither over- nor
        # underflows
        assert d == pytest.approx(float(np.linalg.norm(difference)), rel=1e-12, abs=1e-300)
