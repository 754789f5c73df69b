"""The state-aware disturbance protocol and the worst-case disturbance (`etmpc_gym.adversary`)."""

from __future__ import annotations

import copy
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import etmpc_gym  # noqa: F401  (registers the environments)
from etmpc_gym.adversary import ADVERSARY_OBJECTIVES, Adversarial
from etmpc_gym.disturbance_context import DisturbanceContext, StateAwareDisturbance, is_state_aware
from etmpc_gym.disturbances import BoxCorners, make_disturbance, safe_norm
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.errors import GuaranteeWarning


class Recorder(StateAwareDisturbance):
    """A user's state-aware disturbance: records what it was shown, pushes against the velocity."""

    def __init__(self, bound: float) -> None:
        super().__init__(bound)
        self.seen: list[tuple[float, np.ndarray, np.ndarray]] = []

    def sample(self, rng: np.random.Generator, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self.seen.append((t, x.copy(), u.copy()))
        v = x[self.context.nv :] if self.context.target == "velocity" else x
        norm = safe_norm(v)
        return np.zeros(self.dim) if norm == 0 else -v * (self.bound / norm)


class DuckTyped:
    """A state-aware object without the base class and without `bind`."""

    bound = 0.1
    state_aware = True

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        self.dim = dim

    def sample(self, rng: np.random.Generator, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.full(self.dim, self.bound / math.sqrt(self.dim)) * np.sign(u[0] + 1e-9)


class OldStyle:
    """A disturbance of the original protocol: `sample(rng, t)` only."""

    bound = 0.2

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        self.dim = dim

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        return rng.uniform(-0.1, 0.1, self.dim)


@pytest.mark.parametrize("time_model", ["discrete", "continuous"])
def test_state_aware_user_disturbance_sees_the_state_and_the_saturated_input(time_model: str) -> None:
    env = ManipulatorEnv("two_link", disturbance=Recorder(0.05), time_model=time_model, substeps=None)
    recorder = env.disturbance
    assert isinstance(recorder.context, DisturbanceContext) and recorder.context.time_model == time_model
    x0, _ = env.reset(seed=0)
    action = np.array([500.0, -3.0])  # the first torque saturates at 150
    _, _, _, _, info = env.step(action)
    t, x, u = recorder.seen[0]
    assert t == 0.0
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(u, [150.0, -3.0])
    substeps = env.plant.substeps
    assert len(recorder.seen) == substeps
    if time_model == "continuous":  # the state at the start of every sub-step
        np.testing.assert_array_equal(
            recorder.seen[1][1], env.plant.rk4(x0, u, env.dt / substeps, info["disturbance"][0])
        )
    else:
        np.testing.assert_allclose(env.state, env.plant.nominal_step(x0, u) + info["disturbance"])
        assert np.linalg.norm(info["disturbance"]) == pytest.approx(0.05) or np.all(x0[2:] == 0)


def test_duck_typed_and_old_style_disturbances_keep_working() -> None:
    env = ManipulatorEnv("two_link", disturbance=DuckTyped())
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(info["disturbance"][2:], [0.1 / math.sqrt(2)] * 2)
    old = ManipulatorEnv("two_link", disturbance=OldStyle())
    assert not is_state_aware(old.disturbance)
    old.reset(seed=3)
    _, _, _, _, info = old.step(np.zeros(2))
    rng = np.random.default_rng()
    rng.bit_generator.state = np.random.default_rng(3).bit_generator.state  # what reset(seed=3) draws from
    np.testing.assert_array_equal(info["disturbance"][2:], rng.uniform(-0.1, 0.1, 2))


def test_a_state_aware_sample_is_checked_like_any_user_sample() -> None:
    class TooBig(Recorder):
        def sample(self, rng, t, x, u):
            return np.full(self.dim, 1.0)

    env = ManipulatorEnv("two_link", disturbance=TooBig(0.1))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="exceeds its declared bound"):
        env.step(np.zeros(2))


def test_corners_are_vertices_of_the_box() -> None:
    d = BoxCorners(0.3)
    rng = np.random.default_rng(0)
    d.reset(rng, 3)
    samples = np.array([d.sample(rng, 0.0) for _ in range(200)])
    np.testing.assert_allclose(np.abs(samples), 0.3 / math.sqrt(3))
    np.testing.assert_allclose(np.linalg.norm(samples, axis=1), 0.3)
    assert len({tuple(np.sign(s)) for s in samples}) == 8


# -- the adversary ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bound_adversaries() -> dict[tuple[str, str], Adversarial]:
    """One bound adversary per objective and target on the 2-link arm (the compiled lookahead is cached)."""
    out = {}
    for objective in ADVERSARY_OBJECTIVES:
        for target in ("velocity", "state"):
            env = ManipulatorEnv(
                "two_link",
                disturbance="adversarial",
                disturbance_bound=1.0,
                disturbance_kwargs={"objective": objective},
                disturbance_target=target,
            )
            out[objective, target] = env.disturbance
    return out


finite = st.floats(-1e3, 1e3, allow_nan=False)
huge = st.one_of(finite, st.sampled_from([1e300, -1e300, math.inf, -math.inf, math.nan]))


@settings(max_examples=80, deadline=None)
@given(
    objective=st.sampled_from(ADVERSARY_OBJECTIVES),
    target=st.sampled_from(["velocity", "state"]),
    x=st.lists(huge, min_size=4, max_size=4),
    u=st.lists(finite, min_size=2, max_size=2),
    bound=st.one_of(st.floats(0.0, 1e3, allow_nan=False), st.sampled_from([0.0, 1e-300, 1e300])),
    seed=st.integers(0, 2**32 - 1),
)
def test_the_adversary_never_exceeds_its_bound(
    bound_adversaries, objective, target, x, u, bound, seed
) -> None:
    adversary = bound_adversaries[objective, target]
    adversary._bound = float(bound)  # the compiled lookahead does not depend on the bound
    rng = np.random.default_rng(seed)
    dim = 2 if target == "velocity" else 4
    adversary.reset(rng, dim)
    for _ in range(2):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a diverging state neither raises nor warns
            w = adversary.sample(rng, 0.0, np.array(x), np.array(u))
        assert w.shape == (dim,) and np.all(np.isfinite(w))
        assert safe_norm(w) <= bound * (1 + 1e-12)


@pytest.mark.parametrize("objective", ADVERSARY_OBJECTIVES)
def test_a_huge_bound_is_used_not_dropped(bound_adversaries, objective) -> None:
    adversary = bound_adversaries[objective, "velocity"]
    adversary._bound = 1e300  # the lookahead overflows: the push is still the full bound
    rng = np.random.default_rng(0)
    adversary.reset(rng, 2)
    w = adversary.sample(rng, 0.0, np.array([1.0, -0.5, 0.3, -0.2]), np.zeros(2))
    assert 1e299 < safe_norm(w) <= 1e300 * (1 + 1e-12)


def test_the_adversary_pushes_towards_the_nearest_constraint_harder_than_random(bound_adversaries) -> None:
    adversary = bound_adversaries["constraint", "velocity"]
    adversary._bound = 0.5
    rng = np.random.default_rng(0)
    adversary.reset(rng, 2)
    env = ManipulatorEnv("two_link")
    x = np.array([1.0, -0.5, 1.5, -2.0])
    u = env.cost.u_goal
    lo, hi = env.x_min, env.x_max
    half = (hi - lo) / 2

    def margin(w: np.ndarray) -> float:
        """The smallest margin to X over the lookahead (3 steps, `u` held, `w` persistent)."""
        y, smallest = x, math.inf
        for _ in range(3):
            y = env.plant.nominal_step(y, u) + np.r_[0, 0, w]
            smallest = min(smallest, float(np.min(np.minimum(hi - y, y - lo) / half)))
        return smallest

    w = adversary.sample(rng, 0.0, x, u)
    assert math.isclose(np.linalg.norm(w), 0.5)
    randoms = make_disturbance("uniform", 0.5)
    randoms.reset(rng, 2)
    corners = BoxCorners(0.5)
    corners.reset(rng, 2)
    others = [randoms.sample(rng, 0.0) for _ in range(100)] + [corners.sample(rng, 0.0) for _ in range(20)]
    assert margin(w) <= min(margin(v) for v in others) + 1e-9


@pytest.mark.parametrize("objective", ADVERSARY_OBJECTIVES)
def test_same_seed_same_adversarial_trajectory(objective: str) -> None:
    def run(seed: int) -> np.ndarray:
        env = gym.make(
            "etmpc_gym/TwoLinkArm-v0",
            disturbance="adversarial",
            disturbance_bound=0.2,
            disturbance_kwargs={"objective": objective},
            reset_noise_scale=0.1,
        )
        obs, _ = env.reset(seed=seed)
        states = [obs]
        for _ in range(15):
            obs, _, _, _, info = env.step(env.unwrapped.cost.u_goal)
            assert np.linalg.norm(info["disturbance"]) <= 0.2 * (1 + 1e-12)
            states.append(obs)
        return np.array(states)

    np.testing.assert_array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_the_lyapunov_and_deviation_objectives_do_their_harm(bound_adversaries) -> None:
    env = ManipulatorEnv("two_link")
    x, u = np.array([1.0, -0.5, 0.3, -0.2]), env.cost.u_goal
    rng = np.random.default_rng(1)
    lyapunov = bound_adversaries["lyapunov", "velocity"]
    lyapunov._bound = 0.3
    lyapunov.reset(rng, 2)
    P, xg = lyapunov._weight(), env.cost.x_goal

    def rollout(w: np.ndarray, steps: int = 3) -> np.ndarray:
        y = x
        for _ in range(steps):
            y = env.plant.nominal_step(y, u) + np.r_[0, 0, w]
        return y

    def value(w: np.ndarray) -> float:
        return float((rollout(w) - xg) @ P @ (rollout(w) - xg))

    w = lyapunov.sample(rng, 0.0, x, u)
    directions = [np.array([math.cos(a), math.sin(a)]) * 0.3 for a in np.linspace(0, 2 * math.pi, 73)]
    assert value(w) >= max(value(d) for d in directions) - 1e-6 * abs(value(w))
    deviation = bound_adversaries["deviation", "velocity"]
    deviation._bound = 0.3
    deviation.reset(rng, 2)
    for _ in range(3):  # a power iteration warm-started from the previous sample: it converges
        w = deviation.sample(rng, 0.0, x, u)

    def spread(w: np.ndarray) -> float:
        d = rollout(w) - rollout(np.zeros(2))
        return float(d @ P @ d)

    assert spread(w) >= 0.999 * max(spread(d) for d in directions)


def test_adversary_arguments_copies_and_binding() -> None:
    with pytest.raises(ValueError, match="objective must be one of"):
        make_disturbance("adversarial", 0.1, objective="chaos")
    with pytest.raises(ValueError, match="lookahead must be an integer"):
        make_disturbance("adversarial", 0.1, lookahead=0)
    with pytest.raises(ValueError, match="iterations must be an integer"):
        make_disturbance("adversarial", 0.1, iterations=1.5)
    loose = Adversarial(0.1)
    loose.reset(np.random.default_rng(0), 2)
    with pytest.raises(RuntimeError, match="not bound"):
        loose.sample(np.random.default_rng(0), 0.0, np.zeros(4), np.zeros(2))
    env = ManipulatorEnv("two_link", disturbance=loose)  # the environment binds its own copy
    assert env.disturbance is not loose and env.disturbance.context is not None and loose.context is None
    twin = copy.deepcopy(env.disturbance)
    assert twin.context is None and twin.objective == "constraint"
    with pytest.raises(ValueError, match="bound to 2 components"):
        env.disturbance.reset(np.random.default_rng(0), 4)


def test_the_adversary_runs_in_continuous_time_and_in_a_trigger_environment() -> None:
    env = ManipulatorEnv(
        "two_link", disturbance="adversarial", disturbance_bound=0.1, time_model="continuous", substeps=4
    )
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.cost.u_goal)
    assert info["disturbance"].shape == (4, 4)
    np.testing.assert_allclose(np.linalg.norm(info["disturbance"], axis=1), 0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # the default tightening's bound is void here
        trigger = gym.make(
            "etmpc_gym/TwoLinkArmTrigger-v0",
            disturbance="adversarial",
            disturbance_bound=0.01,
            mpc_settings=None,
            report_timing=False,
        )
    trigger.reset(seed=0)
    for k in range(3):
        _, _, _, _, info = trigger.step(1 if k == 0 else 0)
        assert np.linalg.norm(info["disturbance"]) == pytest.approx(0.01)
