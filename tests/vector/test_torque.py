"""The native torque vector environments: the single environment for B = 1, and Gymnasium's vector API."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import etmpc_gym  # noqa: F401  (registers the ids)
from etmpc_gym.vector.torque import ManipulatorVectorEnv, TwoLinkArmVectorEnv

TOL = 1e-9  # the twin's forward dynamics against pin.aba, over whole episodes (etmpc_gym.vector.plant)


def _make_vec(env_id: str, num_envs: int = 1, **kwargs):
    return gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", compile=False, **kwargs
    )


def _compare(env_id: str, steps: int, seed: int = 3, scale: float = 1.2, **kwargs) -> None:
    """Same seed, same actions: the B = 1 vector environment reproduces the single one (autoreset too)."""
    single, vec = gym.make(env_id, **kwargs), _make_vec(env_id, **kwargs)
    rng = np.random.default_rng(1)
    obs, _ = single.reset(seed=seed)
    vobs, vinfo = vec.reset(seed=seed)
    np.testing.assert_allclose(vobs[0], obs, rtol=TOL, atol=TOL)
    space = single.action_space
    ends = 0
    for _ in range(steps):
        action = rng.uniform(space.low, space.high) * scale
        obs, reward, terminated, truncated, info = single.step(action)
        vobs, vreward, vterm, vtrunc, vinfo = vec.step(action[None])
        np.testing.assert_allclose(vobs[0], obs, rtol=TOL, atol=TOL)
        assert vreward[0] == pytest.approx(reward, rel=TOL, abs=TOL)
        assert (vterm[0], vtrunc[0]) == (terminated, truncated)
        for key in ("distance", "constraint_violation", "reward_state", "reward_control", "time"):
            assert vinfo[key][0] == pytest.approx(info[key], rel=TOL, abs=TOL), key
        assert vinfo["action_clipped"][0] == info["action_clipped"]
        np.testing.assert_allclose(vinfo["disturbance"][0], info["disturbance"], rtol=TOL, atol=1e-12)
        if terminated or truncated:  # NEXT_STEP: the following step resets, whatever the action
            ends += 1
            obs, _ = single.reset()
            vobs, vreward, vterm, vtrunc, _ = vec.step(action[None])
            np.testing.assert_allclose(vobs[0], obs, rtol=TOL, atol=TOL)
            assert (vreward[0], vterm[0], vtrunc[0]) == (0.0, False, False)
    assert ends >= 1 or steps < 200


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("etmpc_gym/TwoLinkArm-v0", {}),
        ("etmpc_gym/UR5-v0", {"disturbance": "uniform", "disturbance_bound": 0.05}),
        ("etmpc_gym/Panda-v0", {"disturbance": "box", "disturbance_bound": 0.05, "reset_noise_scale": 0.05}),
        ("etmpc_gym/Panda-v0", {"start_fraction": 0.5, "reset_noise_scale": 0.01}),
        ("etmpc_gym/Manipulator-v0", {"robot": "z1", "disturbance": "gaussian", "disturbance_bound": 0.02}),
    ],
)
def test_one_env_equals_the_single_env(env_id: str, kwargs: dict) -> None:
    _compare(env_id, 210, scale=0.3, **kwargs)  # through the 200-step truncation and its autoreset


def test_divergence_and_its_autoreset_match() -> None:
    _compare("etmpc_gym/TwoLinkArm-v0", 150, scale=3.0, safety_factor=1.0, reset_noise_scale=0.1)


@pytest.mark.parametrize("name", ["uniform", "box", "sinusoidal", "bias", "impulse", "gaussian"])
@pytest.mark.parametrize("target", ["velocity", "state"])
def test_every_disturbance_draws_as_the_single_env(name: str, target: str) -> None:
    _compare(
        "etmpc_gym/TwoLinkArm-v0",
        25,
        disturbance=name,
        disturbance_bound=0.05,
        disturbance_target=target,
        reset_noise_scale=0.01,
    )


def test_continuous_time_with_a_disturbance_matches() -> None:
    _compare(
        "etmpc_gym/TwoLinkArm-v0",
        20,
        time_model="continuous",
        substeps=4,
        disturbance="box",
        disturbance_bound=0.05,
    )


class _Kick:
    """A user disturbance (the protocol only): sampled per environment, every sample checked."""

    bound = 0.1

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        self.dim = dim

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        return np.full(self.dim, 0.05 / np.sqrt(self.dim)) * rng.choice([-1.0, 1.0])


def test_a_user_disturbance_is_sampled_per_env_and_checked() -> None:
    _compare("etmpc_gym/TwoLinkArm-v0", 20, disturbance=_Kick())

    class Bad(_Kick):
        def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
            return np.ones(self.dim)  # norm above the bound

    vec = _make_vec("etmpc_gym/TwoLinkArm-v0", 2, disturbance=Bad())
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="exceeds its declared bound"):
        vec.step(np.zeros((2, 2)))


def test_a_batch_is_seeded_by_one_generator() -> None:
    kwargs = {"disturbance": "uniform", "disturbance_bound": 0.05, "reset_noise_scale": 0.1}
    runs = []
    for seed in (5, 5, 6):
        vec = _make_vec("etmpc_gym/UR5-v0", 3, **kwargs)
        obs, _ = vec.reset(seed=seed)
        rows = [obs]
        for _ in range(5):
            rows.append(vec.step(np.zeros((3, 6)))[0])
        runs.append(np.array(rows))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])
    assert not np.allclose(runs[0][:, 0], runs[0][:, 1])  # the environments draw different noise


def test_spaces_metadata_and_info_masks() -> None:
    vec = _make_vec("etmpc_gym/TwoLinkArm-v0", 4)
    assert vec.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert vec.single_observation_space.shape == (4,) and vec.observation_space.shape == (4, 4)
    obs, info = vec.reset(seed=0)
    assert obs in vec.observation_space and info["_distance"].all()
    actions = vec.action_space.sample()
    obs, reward, terminated, truncated, info = vec.step(actions)
    assert obs in vec.observation_space and reward.shape == (4,) and info["_disturbance"].all()
    assert info["disturbance"].shape == (4, 4)
    assert vec.spec.id == "etmpc_gym/TwoLinkArm-v0"


def test_same_step_autoreset_returns_the_final_observation() -> None:
    vec = _make_vec("etmpc_gym/TwoLinkArm-v0", 2, max_episode_steps=3, autoreset_mode="SameStep")
    start, _ = vec.reset(seed=0)
    for _ in range(2):
        vec.step(np.zeros((2, 2)))
    obs, _, terminated, truncated, info = vec.step(np.zeros((2, 2)))
    assert truncated.all() and not terminated.any()
    np.testing.assert_array_equal(obs, start)  # already reset
    assert info["_final_obs"].all() and info["final_obs"][0].shape == (4,)
    assert info["final_info"]["_distance"].all()
    assert not np.allclose(info["final_obs"][0], start[0])


def test_disabled_autoreset_needs_a_masked_reset() -> None:
    vec = _make_vec("etmpc_gym/TwoLinkArm-v0", 2, max_episode_steps=2, autoreset_mode=AutoresetMode.DISABLED)
    vec.reset(seed=0)
    vec.step(np.zeros((2, 2)))
    _, _, _, truncated, _ = vec.step(np.zeros((2, 2)))
    assert truncated.all()
    with pytest.raises(RuntimeError, match="reset_mask"):
        vec.step(np.zeros((2, 2)))
    moved = vec.unwrapped.state
    obs, info = vec.reset(options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(obs[1], moved[1])
    assert info["_distance"].tolist() == [True, False]
    with pytest.raises(RuntimeError, match="reset_mask"):
        vec.step(np.zeros((2, 2)))


def test_reset_options_state() -> None:
    vec = _make_vec("etmpc_gym/TwoLinkArm-v0", 2)
    obs, _ = vec.reset(seed=0, options={"state": [0.1, 0.2, 0.0, 0.0]})
    np.testing.assert_array_equal(obs, [[0.1, 0.2, 0.0, 0.0]] * 2)
    with pytest.raises(ValueError, match="options\\['state'\\]"):
        vec.reset(options={"state": [0.1]})


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="num_envs"):
        TwoLinkArmVectorEnv(0, compile=False)
    with pytest.raises(ValueError, match="autoreset_mode"):
        TwoLinkArmVectorEnv(2, autoreset_mode="sometimes", compile=False)
    with pytest.raises(ValueError, match="robot"):
        ManipulatorVectorEnv(2, compile=False)
    with pytest.raises(ValueError, match="render_mode"):
        TwoLinkArmVectorEnv(2, render_mode="rgb_array", compile=False)
    vec = TwoLinkArmVectorEnv(2, compile=False)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((2, 2)))
    with pytest.raises(TypeError, match="seed"):
        vec.reset(seed=[1, 2])
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        vec.step(np.array([[0.0, np.nan], [0.0, 0.0]]))


def test_the_compiled_plant_matches_the_interpreted_one() -> None:
    from etmpc_gym.robots import load_robot
    from etmpc_gym.vector.plant import BatchPlant

    robot = load_robot("two_link")
    rng = np.random.default_rng(0)
    plants = [BatchPlant(robot.model, 0.05, 1, 3, continuous=False, compile=c) for c in (False, True)]
    x, u = rng.uniform(robot.x_min, robot.x_max, (3, 4)), rng.uniform(robot.u_min, robot.u_max, (3, 2))
    out = []
    for plant in plants:
        plant.x[:], plant.u[:] = x, u
        out.append(plant.step().copy())
    np.testing.assert_allclose(out[0], out[1], rtol=1e-12, atol=1e-12)
