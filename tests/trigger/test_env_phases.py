"""TriggerEnv's public step phases, episode values, lanes and the NMPC's warm-start accessors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import etmpc_gym  # noqa: F401  (registers the ids)
from etmpc_gym.trigger.env import TriggerEnv
from etmpc_gym.trigger.episode import EpisodeState, StepDecision

pytestmark = pytest.mark.filterwarnings("ignore::etmpc_gym.errors.GuaranteeWarning")
DISTURBED = {"disturbance": "uniform", "disturbance_bound": 0.01, "reset_noise_scale": 0.05}


def _env(**kwargs) -> TriggerEnv:
    kwargs.setdefault("report_timing", False)
    return gym.make("etmpc_gym/TwoLinkArmTrigger-v0", **kwargs).unwrapped


def _phased_step(env: TriggerEnv, action: int):
    """`TriggerEnv.step` written with the public phases only, as a user's own loop would."""
    decision = env.begin_step(action)
    if decision.solved:
        env.solve_now(decision)
    u = env.choose_input(decision)
    x_next, reward, terminated, truncated, info = env.torque_env.step(u)
    env.finish_step(decision, x_next, env.torque_env.stage_cost, info.get("substep_states"))
    info.update(env.step_info(decision, reward))
    return env.observe(), reward + info["reward_solve"], terminated, truncated, info


@pytest.mark.parametrize(
    "kwargs",
    [DISTURBED, {**DISTURBED, "hold": "feedback", "cost_check": True}, {**DISTURBED, "dual_mode": True}],
)
def test_the_phases_are_the_step(kwargs: dict) -> None:
    a, b = _env(**kwargs), _env(**kwargs)
    np.testing.assert_array_equal(a.reset(seed=4)[0], b.reset(seed=4)[0])
    rng = np.random.default_rng(1)
    for _ in range(40):
        action = int(rng.uniform() < 0.3)
        oa, ra, *_, ia = a.step(action)
        ob, rb, *_, ib = _phased_step(b, action)
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and list(ia) == list(ib)
        assert {k: repr(v) for k, v in ia.items()} == {k: repr(v) for k, v in ib.items()}


def test_begin_step_decides_and_forces_the_first_solve() -> None:
    env = _env()
    env.reset(seed=0)
    assert env.must_solve and env.plan is None
    decision = env.begin_step(0)
    assert isinstance(decision, StepDecision) and decision.forced and decision.solved
    assert not decision.recompute and decision.status == "held"
    env.solve_now(decision)
    assert decision.status != "held" and env.plan is not None and env.n_solves == 1
    assert env.plan_age == 0 and env.plan_prediction.shape == (env.horizon + 1, env.nx)
    with pytest.raises(ValueError, match="0 \\(hold\\) or 1"):
        env.begin_step(3)


def test_an_exported_episode_replays_bitwise() -> None:
    """Export the episode and the warm start, run on, put both back with the plant's state: the same run."""
    env = _env()  # nominal: the plant is a function of its state and input
    env.reset(seed=2)
    rng = np.random.default_rng(5)
    for _ in range(7):
        env.step(int(rng.uniform() < 0.4))
    state, warm, x = env.export_episode(), env.mpc.warm_start(), env.torque_env.state.copy()
    assert isinstance(state, EpisodeState) and state.age == env.plan_age and state.plan is env.plan
    assert state.rules.bounds is env.rule_bounds is not None
    actions = (rng.uniform(size=25) < 0.3).astype(int).tolist()
    first = [env.step(a)[0] for a in actions]
    env.torque_env.reset(options={"state": x})
    env.load_episode(state)
    env.mpc.set_warm_start(warm)
    again = [env.step(a)[0] for a in actions]
    np.testing.assert_array_equal(np.array(first), np.array(again))


def test_episode_values_move_between_lanes() -> None:
    env = _env(**DISTURBED)
    env.reset(seed=3)
    for a in (1, 0, 0, 1, 0):
        env.step(a)
    lane = env.lane()
    assert lane.mpc is env.mpc and lane.rules is not env.rules and lane.plan is None
    lane.load_episode(env.export_episode())
    np.testing.assert_array_equal(lane.observe(), env.observe())
    assert lane.unclipped_hold_input() is not None
    np.testing.assert_array_equal(lane.unclipped_hold_input(), env.unclipped_hold_input())
    replaced = env.export_episode().replace(age=env.horizon)  # held to the plan's end: the next step solves
    lane.load_episode(replaced)
    assert lane.must_solve and not env.must_solve
    obs = lane.start_episode(np.zeros(env.nx))
    assert lane.plan is None and lane.n_solves == 0 and lane.rule_bounds is None
    np.testing.assert_array_equal(obs[env.obs_slices["x"]], 0.0)
    assert env.plan is not None  # the lane's episode is its own


def test_a_goal_following_env_refuses_lanes() -> None:
    env = gym.make("etmpc_gym/TwoLinkArmReachTrigger-v0", report_timing=False).unwrapped
    with pytest.raises(TypeError, match="lanes would share"):
        env.lane()


def test_solve_now_adopts_a_plan_solved_elsewhere() -> None:
    a, b = _env(**DISTURBED), _env(**DISTURBED)
    a.reset(seed=6)
    b.reset(seed=6)
    for env in (a, b):
        env.step(1)
        env.step(0)
    plan = b.mpc.solve(b.measured_state, shift=b.solve_shift())
    assert b.solve_shift() == 2
    da, db = a.begin_step(1), b.begin_step(1)
    a.solve_now(da)
    b.solve_now(db, plan=plan)
    np.testing.assert_allclose(a.plan.u, b.plan.u, rtol=0, atol=0)
    assert (da.failed, da.status) == (db.failed, db.status)


def test_warm_start_accessors() -> None:
    env = _env()
    env.reset(seed=0)
    mpc = env.mpc
    assert mpc.warm_start() is None
    env.step(1)
    warm = mpc.warm_start()
    assert set(warm) == {"w", "lam_x", "lam_g"}
    warm["w"][:] = np.nan  # a copy: the solver's own is untouched
    assert np.isfinite(mpc.warm_start()["w"]).all()
    mpc.set_warm_start(None)
    assert mpc.warm_start() is None
    with pytest.raises(ValueError, match="shapes"):
        mpc.set_warm_start({"w": np.zeros(3)})


def test_solve_now_between_steps_and_open_loop_holds() -> None:
    env = _env(hold="feedback", **DISTURBED)
    env.reset(seed=1)
    env.step(1)
    env.step(0)
    decision = env.solve_now(force_after_recovery=False)
    assert decision.solved and env.plan_age == 0 and not env.must_solve
    x, xhat = env.measured_state, env.plan_prediction[0]
    np.testing.assert_array_equal(x, xhat)
    env.drop_hold_feedback()
    env.step(0)
    u = env.unclipped_hold_input()
    np.testing.assert_array_equal(u, env.plan.u[env.plan_age])  # no feedback term left
