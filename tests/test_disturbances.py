from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.disturbance_context import is_state_aware
from etmpc_gym.disturbances import (
    DISTURBANCES,
    ConstantBias,
    Disturbance,
    NoDisturbance,
    Sinusoidal,
    make_disturbance,
    safe_norm,
)

# The disturbances sampled as `sample(rng, t)`; the state-aware ones (the adversary) have their own tests.
NAMED = [name for name in DISTURBANCES if name != "none" and not is_state_aware(DISTURBANCES[name])]


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(NAMED),
    bound=st.floats(0.0, 100.0, allow_nan=False),
    dim=st.integers(1, 14),
    seed=st.integers(0, 2**32 - 1),
    t=st.floats(0.0, 1e4, allow_nan=False),
)
def test_every_sample_is_within_the_bound(name: str, bound: float, dim: int, seed: int, t: float) -> None:
    disturbance = make_disturbance(name, bound)
    rng = np.random.default_rng(seed)
    disturbance.reset(rng, dim)
    for k in range(20):
        w = disturbance.sample(rng, t + 0.05 * k)
        assert w.shape == (dim,)
        assert np.all(np.isfinite(w))
        # safe_norm: np.linalg.norm squares the entries, which underflow to subnormals below ~1e-154
        assert safe_norm(w) <= disturbance.bound * (1 + 1e-12)


@pytest.mark.parametrize("name", NAMED)
def test_same_generator_same_sequence(name: str) -> None:
    def draw(seed: int) -> np.ndarray:
        d = make_disturbance(name, 0.3)
        rng = np.random.default_rng(seed)
        d.reset(rng, 3)
        return np.array([d.sample(rng, 0.05 * k) for k in range(50)])

    np.testing.assert_array_equal(draw(7), draw(7))
    if name != "impulse":  # impulses may all be zero in a short window
        assert not np.array_equal(draw(7), draw(8))


def test_uniform_fills_the_ball() -> None:
    d = make_disturbance("uniform", 1.0)
    rng = np.random.default_rng(0)
    d.reset(rng, 2)
    norms = np.linalg.norm([d.sample(rng, 0.0) for _ in range(4000)], axis=1)
    # Uniform in the disc: P(||w|| <= r) = r^2.
    assert abs(np.mean(norms <= 0.5) - 0.25) < 0.03
    assert norms.max() > 0.98


def test_bias_is_constant_with_norm_bound() -> None:
    d = ConstantBias(0.2)
    rng = np.random.default_rng(0)
    d.reset(rng, 4)
    samples = np.array([d.sample(rng, t) for t in (0.0, 1.0, 2.0)])
    np.testing.assert_allclose(samples, np.tile(samples[0], (3, 1)))
    assert math.isclose(np.linalg.norm(samples[0]), 0.2)
    fixed = ConstantBias(0.5, direction=[0.0, 2.0])
    fixed.reset(rng, 2)
    np.testing.assert_allclose(fixed.sample(rng, 0.0), [0.0, 0.5])
    with pytest.raises(ValueError, match="direction has shape"):
        fixed.reset(rng, 3)


def test_sinusoid_is_periodic() -> None:
    d = Sinusoidal(1.0, frequency=2.0)
    rng = np.random.default_rng(0)
    d.reset(rng, 3)
    np.testing.assert_allclose(d.sample(rng, 0.1), d.sample(rng, 0.6), atol=1e-12)


def test_none_is_zero() -> None:
    d = make_disturbance("none")
    assert isinstance(d, NoDisturbance) and d.bound == 0.0
    rng = np.random.default_rng(0)
    d.reset(rng, 3)
    np.testing.assert_array_equal(d.sample(rng, 0.0), np.zeros(3))


@pytest.mark.parametrize("bound", [-0.1, math.nan, math.inf])
def test_bad_bound(bound: float) -> None:
    with pytest.raises(ValueError, match="finite and >= 0"):
        make_disturbance("uniform", bound)


def test_missing_bound_and_unknown_name() -> None:
    with pytest.raises(ValueError, match="needs a bound"):
        make_disturbance("uniform")
    with pytest.raises(ValueError, match="unknown disturbance 'wind'.*uniform"):
        make_disturbance("wind", 0.1)
    with pytest.raises(ValueError, match="bad arguments"):
        make_disturbance("uniform", 0.1, colour="red")
    with pytest.raises(ValueError, match="rate"):
        make_disturbance("impulse", 0.1, rate=2.0)


class Step:
    """A user disturbance: zero, then a constant push after t = 1 s."""

    bound = 0.5

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        self.dim = dim

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        return np.full(self.dim, 0.5 / math.sqrt(self.dim) if t >= 1.0 else 0.0)


def test_user_disturbance_protocol() -> None:
    user = Step()
    assert isinstance(user, Disturbance)
    assert make_disturbance(user) is user
    with pytest.raises(TypeError, match="Disturbance protocol"):
        make_disturbance(object())
    with pytest.raises(ValueError, match="only for named"):
        make_disturbance(user, 0.1)
