from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import etmpc_gym
from etmpc_gym.cost import QuadraticCost
from etmpc_gym.disturbances import BallUniform, ConstantBias, Sinusoidal
from etmpc_gym.robots import load_robot

# Every registered id, with the arguments it needs (Manipulator-v0 takes any compatible arm).
ENV_CASES = [
    ("etmpc_gym/TwoLinkArm-v0", {}),
    ("etmpc_gym/UR5-v0", {}),
    ("etmpc_gym/Panda-v0", {}),
    ("etmpc_gym/Manipulator-v0", {"robot": "z1"}),
    ("etmpc_gym/TwoLinkArmReach-v0", {}),
    ("etmpc_gym/UR5Reach-v0", {"goal_period": 1.0}),
    ("etmpc_gym/PandaReach-v0", {"task": "track"}),
    ("etmpc_gym/ManipulatorReach-v0", {"robot": "z1"}),
]


def test_every_registered_id_is_covered() -> None:
    assert {case[0] for case in ENV_CASES} == {i for i in etmpc_gym.ENV_IDS if "Trigger" not in i}


@pytest.mark.parametrize(("env_id", "kwargs"), ENV_CASES)
def test_gymnasium_env_checker(env_id: str, kwargs: dict) -> None:
    env = gym.make(env_id, disturbance="uniform", disturbance_bound=0.01, **kwargs)
    gym_check_env(env.unwrapped, skip_render_check=False)


@pytest.mark.parametrize(("env_id", "kwargs"), ENV_CASES)
def test_sb3_env_checker(env_id: str, kwargs: dict) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gym.make(env_id, **kwargs)
    with pytest.warns(UserWarning, match="symmetric and normalized"):  # torques are in N·m, not [-1, 1]
        sb3_checker.check_env(env.unwrapped, warn=True)


def test_one_call_form_and_make_vec() -> None:
    env = gym.make("etmpc_gym:etmpc_gym/TwoLinkArm-v0")
    assert env.spec.max_episode_steps == 200
    vec = gym.make_vec("etmpc_gym/TwoLinkArm-v0", num_envs=2, vectorization_mode="sync")
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, 4)
    obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 2)))
    assert reward.shape == (2,) and "distance" in info


def test_spaces_and_start() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float64
    np.testing.assert_allclose(env.action_space.high, [150.0, 150.0])
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs, [math.pi / 2, 0, 0, 0])
    assert math.isclose(info["distance"], math.pi / 2)


@pytest.mark.parametrize("fraction", [0.0, 0.25, 1.0])
def test_start_fraction_moves_the_start_towards_the_goal(fraction: float) -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0", start_fraction=fraction)
    robot = env.unwrapped.robot
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs, [fraction * math.pi / 2, 0, 0, 0], atol=1e-15)
    np.testing.assert_array_equal(robot.x_start, obs)  # what an NMPC built for the env designs over
    assert math.isclose(info["distance"], fraction * math.pi / 2, abs_tol=1e-15)
    np.testing.assert_array_equal(load_robot("two_link").x_start, [math.pi / 2, 0, 0, 0])  # not changed


def test_start_fraction_reaches_the_nmpc_design() -> None:
    from etmpc_gym.mpc import RobustNMPC

    env = gym.make("etmpc_gym/TwoLinkArm-v0", start_fraction=0.5)
    mpc = RobustNMPC.for_env(env, horizon=5, tightening="lipschitz", compile=False)
    np.testing.assert_array_equal(mpc.robot.x_start, [math.pi / 4, 0, 0, 0])


def _rollout(seed: int, steps: int = 30, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    env = gym.make("etmpc_gym/TwoLinkArm-v0", **kwargs)
    obs, _ = env.reset(seed=seed)
    states, disturbances = [obs], []
    u_goal = env.unwrapped.cost.u_goal
    for _ in range(steps):
        obs, *_, info = env.step(u_goal)
        states.append(obs)
        disturbances.append(info["disturbance"])
    return np.array(states), np.array(disturbances)


@pytest.mark.parametrize("name", ["uniform", "box", "sinusoidal", "bias", "impulse", "gaussian", "corners"])
def test_same_seed_same_trajectory(name: str) -> None:
    a = _rollout(3, disturbance=name, disturbance_bound=0.05)
    b = _rollout(3, disturbance=name, disturbance_bound=0.05)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    if name != "impulse":
        c = _rollout(4, disturbance=name, disturbance_bound=0.05)
        assert not np.array_equal(a[0], c[0])


def test_disturbance_is_added_on_the_velocities_within_the_bound() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance="uniform", disturbance_bound=0.02)
    base = env.unwrapped
    assert base.disturbance_bound == 0.02
    obs, _ = env.reset(seed=1)
    u = base.cost.u_goal
    for _ in range(20):
        predicted = base.plant.nominal_step(obs, u)
        obs, *_, info = env.step(u)
        w = info["disturbance"]
        np.testing.assert_array_equal(w[:2], 0.0)
        assert 0 < np.linalg.norm(w) <= 0.02
        np.testing.assert_allclose(obs, predicted + w, atol=1e-14)


def test_state_target_and_user_object() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance=BallUniform(0.01), disturbance_target="state")
    env.reset(seed=0)
    *_, info = env.step(np.zeros(2))
    assert np.all(info["disturbance"] != 0) and env.unwrapped.disturbance_bound == 0.01


@pytest.mark.parametrize("make", [lambda: Sinusoidal(0.01), lambda: ConstantBias(0.01)])
def test_one_disturbance_object_configures_independent_environments(make) -> None:
    # gym.make_vec passes the same keyword arguments to every environment: a disturbance with
    # per-episode state (phases, the bias) must not be reset by the other environments' resets.
    vec = gym.make_vec("etmpc_gym/TwoLinkArm-v0", num_envs=2, vectorization_mode="sync", disturbance=make())
    vec.reset(seed=[0, 1])
    alone = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance=make())
    alone.reset(seed=0)
    for _ in range(3):
        *_, infos = vec.step(np.zeros((2, 2)))
        *_, info = alone.step(np.zeros(2))
        np.testing.assert_array_equal(infos["disturbance"][0], info["disturbance"])


def test_continuous_time_model() -> None:
    env = gym.make(
        "etmpc_gym/TwoLinkArm-v0",
        time_model="continuous",
        substeps=8,
        disturbance="sinusoidal",
        disturbance_bound=0.1,
    )
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert info["disturbance"].shape == (8, 4)
    assert np.all(np.linalg.norm(info["disturbance"], axis=1) <= 0.1 + 1e-12)


def test_reward_is_minus_the_stage_cost_times_dt() -> None:
    env = gym.make("etmpc_gym/UR5-v0")
    base = env.unwrapped
    obs, _ = env.reset(seed=0)
    u = np.linspace(-5.0, 5.0, 6)
    cost: QuadraticCost = base.cost
    _, reward, _, _, info = env.step(u)
    assert math.isclose(reward, -cost(obs, u) * base.dt, rel_tol=1e-12)
    assert math.isclose(reward, info["reward_state"] + info["reward_control"], rel_tol=1e-12)
    np.testing.assert_allclose(np.diag(cost.Q), [1.0] * 6 + [0.1] * 6)
    np.testing.assert_allclose(np.diag(cost.R), 0.1 / base.robot.tau_max**2)


def test_holding_the_goal_costs_nothing() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    base = env.unwrapped
    env.reset(seed=0, options={"state": base.cost.x_goal})
    obs, reward, *_, info = env.step(base.cost.u_goal)
    assert reward == 0.0
    assert info["distance"] < 1e-9  # the goal torque holds the arm still


def test_action_saturates_like_an_actuator() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    env.reset(seed=0)
    *_, info = env.step(np.array([500.0, 0.0]))
    assert info["action_clipped"] is True
    env.reset(seed=0)
    clipped_obs, *_ = env.step(np.array([500.0, 0.0]))
    env.reset(seed=0)
    limit_obs, *_, info = env.step(np.array([150.0, 0.0]))
    np.testing.assert_array_equal(clipped_obs, limit_obs)
    assert info["action_clipped"] is False


@pytest.mark.parametrize("action", [np.zeros(3), np.zeros((2, 1)), np.zeros(0)])
def test_wrong_action_shape(action: np.ndarray) -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.unwrapped.step(action)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_action(bad: float) -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.unwrapped.step(np.array([bad, 0.0]))


def test_constraint_violation_and_divergence() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    base = env.unwrapped
    env.reset(seed=0, options={"state": [0.0, 0.0, 4.0, 0.0]})  # |v1| > 3.15: outside X
    *_, info = env.step(base.cost.u_goal)
    assert info["constraint_violation"] > 0.5 and not info["diverged"]
    env.reset(seed=0, options={"state": [0.0, 0.0, 40.0, 0.0]})  # beyond the safety envelope
    _, _, terminated, _, info = env.step(base.cost.u_goal)
    assert terminated and info["diverged"]
    env.reset(seed=0)
    *_, info = env.step(base.cost.u_goal)
    assert info["constraint_violation"] == 0.0


def test_episode_is_truncated_by_the_registration() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0", max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        *_, truncated, _ = env.step(env.unwrapped.robot.x_goal[:2] * 0 + env.unwrapped.cost.u_goal)
    assert truncated


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"robot": "nope"}, "unknown robot 'nope'.*two_link"),
        ({"robot": "kinova"}, "joint .* is a JointModelRUBZ"),
        ({"robot": "z1", "dt": 0.0}, "dt must be a finite number > 0"),
        ({"robot": "z1", "dt": -0.05}, "dt must be a finite number > 0"),
        ({"robot": "z1", "disturbance": "uniform", "disturbance_bound": -1.0}, "finite and >= 0"),
        ({"robot": "z1", "disturbance": "uniform", "disturbance_bound": math.nan}, "finite and >= 0"),
        ({"robot": "z1", "disturbance": "storm", "disturbance_bound": 0.1}, "unknown disturbance"),
        ({"robot": "z1", "disturbance_target": "q"}, "disturbance_target must be one of"),
        ({"robot": "z1", "time_model": "hybrid"}, "time_model must be one of"),
        ({"robot": "z1", "Q": np.eye(3)}, "Q must be"),
        ({"robot": "z1", "R": -np.eye(6)}, "positive definite"),
        ({"robot": "z1", "render_mode": "ansi"}, "render_mode must be None"),
        ({"robot": "z1", "start_fraction": 1.5}, "start_fraction must be .*1"),
        ({"robot": "z1", "start_fraction": -0.1}, "start_fraction must be"),
    ],
)
def test_bad_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gym.make("etmpc_gym/Manipulator-v0", **kwargs)


def test_bad_reset_state() -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0")
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.reset(options={"state": [0.0, 0.0]})


@pytest.mark.parametrize(("env_id", "kwargs"), ENV_CASES)
def test_render_rgb_array(env_id: str, kwargs: dict) -> None:
    env = gym.make(env_id, render_mode="rgb_array", width=160, height=120, **kwargs)
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (120, 160, 3) and first.dtype == np.uint8
    for _ in range(5):
        env.step(env.unwrapped.cost.u_goal + 0.05 * env.unwrapped.action_space.high)
    assert not np.array_equal(first, env.render())


def test_record_video(tmp_path) -> None:
    pytest.importorskip("moviepy")
    env = gym.make(
        "etmpc_gym/TwoLinkArm-v0", render_mode="rgb_array", width=96, height=96, max_episode_steps=10
    )
    env = gym.wrappers.RecordVideo(env, str(tmp_path), episode_trigger=lambda episode: True)
    env.reset(seed=0)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.unwrapped.cost.u_goal)
        done = terminated or truncated
    env.close()
    assert list(tmp_path.glob("*.mp4"))


def test_import_is_light() -> None:
    heavy = "('torch', 'ray', 'casadi', 'matplotlib', 'stable_baselines3')"
    code = f"import sys, etmpc_gym; print(any(m in sys.modules for m in {heavy}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_every_float_action_form_gives_the_same_step() -> None:
    # float64 and float32 arrays take the fast path; lists, ints, big-endian and strided arrays the
    # generic one: all are the same torque.
    env = gym.make("etmpc_gym/TwoLinkArm-v0").unwrapped
    action = np.array([12.5, -3.0])  # exact in float32
    forms = [
        action,
        action.astype(np.float32),
        action.tolist(),
        action.astype(">f8"),
        np.array([[12.5, 0.0], [-3.0, 0.0]])[:, 0],
        np.array([12, -3]) + np.array([0.5, 0.0]),
    ]
    results = []
    for form in forms:
        env.reset(seed=0)
        obs, reward, *_, info = env.step(form)
        results.append((obs, reward, info["action_clipped"]))
    for obs, reward, clipped in results[1:]:
        np.testing.assert_array_equal(obs, results[0][0])
        assert reward == results[0][1] and clipped is False


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_action_is_refused_in_either_float_width(dtype: type, bad: float) -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, bad], dtype=dtype))


@pytest.mark.parametrize("action", [np.zeros(3, np.float32), np.zeros((1, 2)), np.zeros((2, 1), np.float32)])
def test_wrong_shape_is_refused_on_the_fast_path_too(action: np.ndarray) -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(action)


class _BufferedKick:
    """A user disturbance that writes every sample into one buffer of its own (and returns it)."""

    bound = 0.01

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        self._w = np.zeros(dim)

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        self._w[:] = rng.uniform(-0.004, 0.004, self._w.size)
        return self._w


@pytest.mark.parametrize("target", ["velocity", "state"])
def test_info_disturbance_is_not_a_users_reused_buffer(target: str) -> None:
    env = gym.make("etmpc_gym/TwoLinkArm-v0", disturbance=_BufferedKick(), disturbance_target=target)
    env.reset(seed=0)
    first = env.step(np.zeros(2))[-1]["disturbance"]
    kept = first.copy()
    env.step(np.zeros(2))
    np.testing.assert_array_equal(first, kept)  # the next sample did not overwrite it
