"""The trigger vector environment: the single environment for B = 1, its lanes, the hold steps as arrays."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401  (registers the ids)
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.vector.trigger import TriggerVectorEnv

TOL = 1e-9
DISTURBED = {"disturbance": "uniform", "disturbance_bound": 0.01, "reset_noise_scale": 0.05}
pytestmark = pytest.mark.filterwarnings("ignore::etmpc_gym.errors.GuaranteeWarning")


def _vec(env_id: str, num_envs: int = 1, **kwargs):
    kwargs.setdefault("report_timing", False)
    return gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", compile=False, **kwargs
    )


def _assert_obs(vobs: np.ndarray, obs: np.ndarray, slices: dict, rules: bool) -> None:
    """Observations agree; with `rules=False` the rules' ratios are left out (see the nominal test)."""
    if rules:
        np.testing.assert_allclose(vobs, obs, rtol=1e-7, atol=TOL)
        return
    keep = np.ones(len(obs), dtype=bool)
    keep[[slices[k] for k in ("ratio_24a", "ratio_24b", "ratio_19", "ratio_19_printed")]] = False
    np.testing.assert_allclose(vobs[keep], obs[keep], rtol=TOL, atol=1e-11)


def _compare(
    env_id: str, steps: int, p: float, rules: bool = True, sources: dict | None = None, **kwargs
) -> int:
    """Same seed, same actions: the B = 1 vector environment steps as the single one; the solves done.

    `sources`: if given, filled with the count of every `hold_source` seen.
    """
    kwargs.setdefault("report_timing", False)
    single, vec = gym.make(env_id, **kwargs), _vec(env_id, **kwargs)
    slices = single.unwrapped.obs_slices
    rng = np.random.default_rng(7)
    obs, _ = single.reset(seed=11)
    vobs, _ = vec.reset(seed=11)
    _assert_obs(vobs[0], obs, slices, rules)
    solves = 0
    for _ in range(steps):
        action = int(rng.uniform() < p)
        obs, reward, terminated, truncated, info = single.step(action)
        vobs, vreward, vterm, vtrunc, vinfo = vec.step(np.array([action]))
        _assert_obs(vobs[0], obs, slices, rules)
        assert vreward[0] == pytest.approx(reward, rel=1e-9, abs=1e-12)
        assert (vterm[0], vtrunc[0]) == (terminated, truncated)
        assert set(info) <= set(vinfo), set(info) - set(vinfo)  # every key of the single env
        for key in ("solved", "forced", "solve_failed", "recovered", "hold_source", "plan_age", "n_solves"):
            assert vinfo[key][0] == info[key], key
        np.testing.assert_allclose(vinfo["applied_input"][0], info["applied_input"], rtol=1e-7, atol=1e-8)
        solves += info["solved"]
        if sources is not None:
            sources[info["hold_source"]] = sources.get(info["hold_source"], 0) + 1
        if terminated or truncated:
            obs, _ = single.reset()
            vobs, _, _, _, _ = vec.step(np.array([action]))
            _assert_obs(vobs[0], obs, slices, rules)
    return solves


def _array_holds(env_id: str, **kwargs) -> Any:
    """The `HoldArrays` of a B = 1 batch of `kwargs` (asserted to exist: its holds run as arrays)."""
    arrays = _vec(env_id, **kwargs).unwrapped.hold_arrays
    assert arrays is not None
    return arrays


def test_two_link_default_settings_with_a_disturbance_equal_the_single_env() -> None:
    # The default settings design the feedback tube at this bound: every hold is the plan's feedback,
    # taken on arrays, and the tube's hold limit forces solves before the plan's end.
    arrays = _array_holds("etmpc_gym/TwoLinkArmTrigger-v0", **DISTURBED)
    assert arrays.feedback and arrays.max_hold < arrays.horizon
    sources: dict = {}
    assert _compare("etmpc_gym/TwoLinkArmTrigger-v0", 230, 0.05, sources=sources, **DISTURBED) > 15
    assert sources["feedback"] > 150 and "plan" not in sources


def test_two_link_feedback_hold_law_equals_the_single_env() -> None:
    # The other feedback: hold="feedback" (the plan's LQR gains) under the Lipschitz tightening.
    kwargs = {**DISTURBED, "hold": "feedback", "mpc_settings": {"tightening": "lipschitz"}}
    arrays = _array_holds("etmpc_gym/TwoLinkArmTrigger-v0", **kwargs)
    assert arrays.feedback and arrays.max_hold == arrays.horizon
    sources: dict = {}
    _compare("etmpc_gym/TwoLinkArmTrigger-v0", 120, 0.1, sources=sources, **kwargs)
    assert sources["feedback"] > 60


def test_a_short_max_hold_of_the_open_loop_hold_equals_the_single_env() -> None:
    kwargs = {**DISTURBED, "max_hold": 3, "mpc_settings": {"tightening": "lipschitz"}}
    arrays = _array_holds("etmpc_gym/TwoLinkArmTrigger-v0", **kwargs)
    assert not arrays.feedback and arrays.max_hold == 3
    sources: dict = {}
    solves = _compare("etmpc_gym/TwoLinkArmTrigger-v0", 60, 0.0, sources=sources, **kwargs)
    assert solves == 20 and sources["plan"] == 40  # a solve, two holds, a forced solve at age 3


def test_dual_mode_local_control_holds_equal_the_single_env() -> None:
    # Dual mode under the default settings: inside Phi the local controller's holds, as arrays too.
    kwargs = {**DISTURBED, "dual_mode": True}
    assert _array_holds("etmpc_gym/TwoLinkArmTrigger-v0", **kwargs).dual_mode
    sources: dict = {}
    _compare("etmpc_gym/TwoLinkArmTrigger-v0", 120, 0.1, sources=sources, **kwargs)
    assert sources["local"] > 30 and sources["feedback"] > 5


def test_unobserved_rules_equal_the_single_env() -> None:
    kwargs = {**DISTURBED, "observe_rules": False, "rule_constants": "terminal"}
    assert not _array_holds("etmpc_gym/TwoLinkArmTrigger-v0", **kwargs).observe_rules
    sources: dict = {}
    _compare("etmpc_gym/TwoLinkArmTrigger-v0", 80, 0.1, sources=sources, **kwargs)
    assert sources["feedback"] > 40


def test_two_link_with_a_disturbance_equals_the_single_env() -> None:
    kwargs = {**DISTURBED, "mpc_settings": {"tightening": "lipschitz"}}  # the open-loop hold
    assert _compare("etmpc_gym/TwoLinkArmTrigger-v0", 230, 0.2, **kwargs) > 20  # through the time limit


def test_two_link_nominal_equals_the_single_env_up_to_the_round_off_ratios() -> None:
    # Nominal: e is round-off in both (about 1e-16 in the single environment, whose plant is pin.aba, and
    # exactly 0 here, whose plant is the rollout's own formula), so the rules' ratios are round-off over
    # round-off; everything else agrees.
    _compare("etmpc_gym/TwoLinkArmTrigger-v0", 60, 0.2, rules=False)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"hold": "feedback", "cost_check": True},
        {"dual_mode": True, "rule_constants": "box"},
        {"time_model": "continuous", "substeps": 4, "disturbance": "box", "disturbance_bound": 0.01},
    ],
)
def test_the_other_configurations_take_the_lanes_code_and_agree(kwargs: dict) -> None:
    merged = {**DISTURBED, **kwargs}
    vec = _vec("etmpc_gym/TwoLinkArmTrigger-v0", **merged)
    assert vec.unwrapped.hold_arrays is None  # every step through TriggerEnv's own code
    _compare("etmpc_gym/TwoLinkArmTrigger-v0", 40, 0.2, **merged)


def test_ur5_equals_the_single_env() -> None:
    settings = {"horizon": 4, "constants_samples": 200, "compile": False}  # a short, interpreted NMPC
    _compare("etmpc_gym/UR5Trigger-v0", 30, 0.3, mpc_settings=settings, **DISTURBED)


def test_ur5_feedback_holds_equal_the_single_env() -> None:
    # The feedback hold on arrays on a 6-joint arm (the stacked product with nu = 6, nx = 12). The default
    # settings' tube needs the full NMPC's design, minutes in the tests' empty cache: the short NMPC with
    # hold="feedback" applies the same law with the plan's LQR gains.
    settings = {"horizon": 4, "constants_samples": 200, "compile": False}
    kwargs = {**DISTURBED, "hold": "feedback", "mpc_settings": settings}
    assert _array_holds("etmpc_gym/UR5Trigger-v0", **kwargs).feedback
    sources: dict = {}
    _compare("etmpc_gym/UR5Trigger-v0", 30, 0.2, sources=sources, **kwargs)
    assert sources["feedback"] > 10


def test_lanes_keep_their_own_plans_and_warm_starts() -> None:
    """Nominal, no noise: each environment of a batch of 3 is the single environment under its actions."""
    actions = (np.random.default_rng(3).uniform(size=(45, 3)) < [0.0, 0.3, 1.0]).astype(np.int64)
    vec = _vec("etmpc_gym/TwoLinkArmTrigger-v0", 3)
    vobs, _ = vec.reset(seed=0)
    rows = [vobs]
    for a in actions:
        rows.append(vec.step(a)[0])
    rows = np.array(rows)
    slices = vec.unwrapped.obs_slices
    for i in range(3):
        single = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", report_timing=False)
        obs, _ = single.reset(seed=0)
        _assert_obs(rows[0, i], obs, slices, rules=False)
        for k, a in enumerate(actions[:, i]):
            obs = single.step(int(a))[0]
            _assert_obs(rows[k + 1, i], obs, slices, rules=False)


@pytest.mark.parametrize(
    ("settings", "held"),
    [
        ({"mpc_settings": {"tightening": "lipschitz"}}, "plan"),  # the open-loop hold
        ({}, "feedback"),  # the default: the tube's feedback hold, and its hold limit
        ({"dual_mode": True}, "local"),  # and the local controller's holds inside Phi
        ({"observe_rules": False, "rule_constants": "box"}, "feedback"),  # no rules: any constants
    ],
    ids=["open_loop", "default_tube", "dual_mode", "no_rules"],
)
def test_hold_arrays_agree_with_the_lanes_code(settings: dict, held: str) -> None:
    """The array hold steps against every step through the lanes, on a batch of 4 with solves and resets."""
    kwargs = {**DISTURBED, "max_episode_steps": 30, **settings}
    fast, slow = (
        _vec("etmpc_gym/TwoLinkArmTrigger-v0", 4, **kwargs),
        _vec("etmpc_gym/TwoLinkArmTrigger-v0", 4, fast_holds=False, **kwargs),
    )
    assert fast.unwrapped.hold_arrays is not None and slow.unwrapped.hold_arrays is None
    a, _ = fast.reset(seed=2)
    b, _ = slow.reset(seed=2)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(0)
    seen = 0
    for _ in range(70):
        actions = (rng.uniform(size=4) < 0.15).astype(np.int64)
        a, ra, ta, tra, ia = fast.step(actions)
        seen += int((ia["hold_source"] == held).sum())
        b, rb, tb, trb, ib = slow.step(actions)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(ra, rb, rtol=1e-12, atol=1e-14)
        for key in ("L_Zj_e_j", "S_j_over_sigma", "rule_24b_lhs", "rule_19_L_Q", "prediction_error"):
            np.testing.assert_allclose(ia[key], ib[key], rtol=1e-12, atol=1e-14, err_msg=key)
        assert (ia["hold_source"] == ib["hold_source"]).all() and (ia["n_solves"] == ib["n_solves"]).all()
    assert seen > 30  # the hold law under test ran on arrays
    fast.unwrapped.sync()  # the lanes then hold what the arrays hold
    for lane_a, lane_b in zip(fast.unwrapped.lanes, slow.unwrapped.lanes, strict=True):
        assert lane_a.plan_age == lane_b.plan_age and lane_a.rules.ratio_a == pytest.approx(
            lane_b.rules.ratio_a
        )


def test_info_and_spaces() -> None:
    vec = _vec("etmpc_gym/TwoLinkArmTrigger-v0", 2)
    obs, info = vec.reset(seed=0)
    assert obs.shape == (2, 20) and obs in vec.observation_space and info["_n_solves"].all()
    obs, reward, terminated, truncated, info = vec.step(np.array([1, 0]))
    assert info["solved"].all() and info["forced"].tolist() == [True, True]  # the first step solves
    assert info["applied_input"].shape == (2, 2) and info["hold_source"].tolist() == ["solve", "solve"]
    obs, reward, *_, info = vec.step(np.array([1, 0]))
    assert info["solved"].tolist() == [True, False] and reward[0] < reward[1] + 1e-9
    with pytest.raises(ValueError, match="0 \\(hold\\) or 1"):
        vec.step(np.array([2, 0]))
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.array([1]))


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="env="):
        TriggerVectorEnv(2, env=object())
    with pytest.raises(ValueError, match="robot"):
        TriggerVectorEnv(2)
    with pytest.raises(ValueError, match="hold"):
        TriggerVectorEnv(2, "two_link", hold="sometimes", compile=False)
    with pytest.warns(GuaranteeWarning):
        TriggerVectorEnv(
            1, "two_link", disturbance="uniform", disturbance_bound=5.0, dual_mode=True, compile=False
        )


def test_solves_on_threads_equal_the_solves_in_turn() -> None:
    """Two solve threads (one NMPC each, the warm starts per environment) give the sequential batch's run."""
    kwargs = {**DISTURBED, "max_episode_steps": 25}
    pooled = _vec("etmpc_gym/TwoLinkArmTrigger-v0", 4, solve_threads=2, **kwargs)
    plain = _vec("etmpc_gym/TwoLinkArmTrigger-v0", 4, **kwargs)
    assert len(pooled.unwrapped.solves.solvers) == 2 and len(plain.unwrapped.solves.solvers) == 1
    a, _ = pooled.reset(seed=8)
    b, _ = plain.reset(seed=8)
    rng = np.random.default_rng(2)
    solves = 0
    for _ in range(40):
        actions = (rng.uniform(size=4) < 0.5).astype(np.int64)
        a, ra, *_, ia = pooled.step(actions)
        b, rb, *_, ib = plain.step(actions)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(ra, rb, rtol=1e-9, atol=1e-12)
        assert (ia["solved"] == ib["solved"]).all() and (ia["hold_source"] == ib["hold_source"]).all()
        solves += int(ia["solved"].sum())
    assert solves > 40
    pooled.close()
    with pytest.raises(ValueError, match="solve_threads"):
        TriggerVectorEnv(2, "two_link", solve_threads=0, compile=False)


def test_pulling_several_lanes_at_once_equals_pulling_them_one_by_one() -> None:
    """`HoldArrays.pull_many` (a step, after its solves) writes what single `pull`s write, bit for bit."""
    from etmpc_gym.vector.hold_arrays import HoldArrays

    vec = _vec("etmpc_gym/TwoLinkArmTrigger-v0", 5, **DISTURBED)
    vec.reset(seed=1)
    rng = np.random.default_rng(4)
    for _ in range(12):
        vec.step((rng.uniform(size=5) < 0.4).astype(np.int64))
    env = vec.unwrapped
    env.sync()
    lanes = env.lanes
    assert sum(lane.plan is not None for lane in lanes) >= 3
    together, apart = HoldArrays(env.prototype, 5), HoldArrays(env.prototype, 5)
    together.pull_many([4, 0, 2, 3, 1], [lanes[i] for i in (4, 0, 2, 3, 1)])
    for i, lane in enumerate(lanes):
        apart.pull(i, lane)
    names = [k for k, v in vars(together).items() if isinstance(v, np.ndarray)]
    assert {"plan_u", "xhat", "plan_table", "age", "ratios", "terms"} <= set(names)
    for name in names:
        np.testing.assert_array_equal(getattr(together, name), getattr(apart, name), err_msg=name)
