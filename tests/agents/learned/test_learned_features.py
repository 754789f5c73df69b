from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from learned_cases import ENV_KWARGS, make_env, observations

from agents.learned import TriggerFeatures, TriggerFeaturesWrapper
from etmpc_gym.errors import GuaranteeWarning


def test_features_are_finite_and_scaled() -> None:
    env = make_env()
    base = env.unwrapped
    obs = observations(env)
    obs[5, base.obs_slices["ratio_24a"]] = np.inf
    obs[6, base.obs_slices["ratio_24b"]] = -np.inf
    obs[7, base.obs_slices["ratio_19"]] = np.nan
    features = TriggerFeatures()
    out = features.transform(obs, base.obs_slices, base.torque_env.cost.x_goal)
    assert out.shape == (len(obs), TriggerFeatures.size(base.nx)) == (len(obs), 15)
    assert out.dtype == np.float32 and np.isfinite(out).all()
    assert np.abs(out[:, -3:]).max() <= features.ratio_clip
    assert out[5, -3] == features.ratio_clip and out[6, -2] == -features.ratio_clip and out[7, -1] == 0
    single = features.transform(obs[4], base.obs_slices, base.torque_env.cost.x_goal)
    np.testing.assert_array_equal(single, out[4])
    assert len(TriggerFeatures.names(base.nx)) == out.shape[1]
    wrapped = TriggerFeaturesWrapper(make_env())
    assert wrapped.observation_space.shape == (15,)
    assert wrapped.observation_space.contains(wrapped.reset(seed=0)[0])
    with pytest.raises(ValueError, match="ratio_clip"):
        TriggerFeatures(ratio_clip=0)


def test_without_ratios_the_features_keep_their_size_with_zeros() -> None:
    env = make_env()
    base = env.unwrapped
    obs = observations(env, 5)
    with_ratios = TriggerFeatures().transform(obs, base.obs_slices, base.torque_env.cost.x_goal)
    without = TriggerFeatures(ratios=False).transform(obs, base.obs_slices, base.torque_env.cost.x_goal)
    assert without.shape == with_ratios.shape
    np.testing.assert_array_equal(without[:, -3:], 0.0)
    np.testing.assert_array_equal(without[:, :-3], with_ratios[:, :-3])
    with pytest.raises(ValueError, match="floor"):
        TriggerFeatures(floor=0.0)


def test_the_wrapper_refuses_a_torque_environment() -> None:
    import gymnasium as gym

    with pytest.raises(TypeError, match="trigger environment"):
        TriggerFeaturesWrapper(gym.make("etmpc_gym/TwoLinkArm-v0"))


def test_in_a_goal_conditioned_environment_the_goal_comes_from_the_observation() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        env = gym.make("etmpc_gym/TwoLinkArmReachTrigger-v0", goal_period=0.5, **ENV_KWARGS)
    wrapped = TriggerFeaturesWrapper(env)
    base = env.unwrapped
    obs, _ = env.reset(seed=1)
    goals = set()
    for _ in range(25):  # a new goal every 10 steps
        obs, *_ = env.step(1)
        goal = obs[base.obs_slices["goal"]]
        goals.add(tuple(goal))
        features = wrapped.observation(obs)
        np.testing.assert_allclose(features[: base.nx], obs[base.obs_slices["x"]] - goal, rtol=1e-6)
        batch = wrapped.features.transform(obs[None], base.obs_slices, wrapped.x_goal)[0]
        np.testing.assert_array_equal(features.view(np.uint32), batch.view(np.uint32))
    assert len(goals) >= 3
    assert wrapped.observation_space.shape == (TriggerFeatures.size(base.nx),)  # as on the fixed task


def _reference(features: TriggerFeatures, obs: np.ndarray, slices, x_goal) -> np.ndarray:
    """The features as first written, step by step: trained models depend on every bit of them."""
    x, xhat = obs[..., slices["x"]], obs[..., slices["xhat"]]
    e, distance = np.abs(obs[..., slices["e"]]), np.abs(obs[..., slices["distance"]])
    goal = obs[..., slices["goal"]] if "goal" in slices else np.asarray(x_goal, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        parts = [
            x - goal,
            xhat - x,
            np.log10(e + features.floor)[..., None],
            obs[..., slices["plan_age"]][..., None],
            distance[..., None],
            np.log10(distance + features.floor)[..., None],
        ]
        ratios = np.stack([obs[..., slices[k]] for k in ("ratio_24a", "ratio_24b", "ratio_19")], -1)
        scaled = np.zeros_like(ratios)
        if features.ratios:
            scaled = np.sign(ratios) * np.log10(1.0 + np.abs(ratios))
            scaled = np.clip(np.nan_to_num(scaled, nan=0.0), -features.ratio_clip, features.ratio_clip)
        out = np.concatenate([*parts, scaled], axis=-1)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


@pytest.mark.parametrize(
    "features", [TriggerFeatures(), TriggerFeatures(1e-3, 5.0), TriggerFeatures(ratios=False)]
)
def test_the_features_are_bitwise_those_of_the_reference(features) -> None:
    env = make_env()
    base = env.unwrapped
    real = observations(env, 60)
    rng = np.random.default_rng(1)
    wild = rng.standard_normal((3000, real.shape[1])) * 10.0 ** rng.uniform(-12, 30, (3000, real.shape[1]))
    draw = rng.random(wild.shape)
    wild[draw < 0.02], wild[draw > 0.98], wild[(draw > 0.5) & (draw < 0.52)] = np.inf, np.nan, 0.0
    wild[(draw > 0.3) & (draw < 0.32)] = -np.inf
    wild[(draw > 0.6) & (draw < 0.62)] = -0.0
    one = features.single(base.obs_slices, base.torque_env.cost.x_goal)  # the training wrapper's
    for obs in (real, wild):
        expected = _reference(features, obs, base.obs_slices, base.torque_env.cost.x_goal)
        batch = features.transform(obs, base.obs_slices, base.torque_env.cost.x_goal)
        np.testing.assert_array_equal(batch.view(np.uint32), expected.view(np.uint32))
        for row in range(0, len(obs), 37):  # one observation at a time
            single = features.transform(obs[row], base.obs_slices, base.torque_env.cost.x_goal)
            np.testing.assert_array_equal(single.view(np.uint32), expected[row].view(np.uint32))
        fast = np.array([one(row) for row in obs])
        assert fast.dtype == np.float32
        np.testing.assert_array_equal(fast.view(np.uint32), expected.view(np.uint32))
