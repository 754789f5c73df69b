"""Bounded additive disturbances `w` with a known bound.

Every disturbance has a `bound`: the supremum of the Euclidean norm of any `w` it can produce. A robust
controller reads it (the paper's `gamma_d` in discrete time, `gamma_sup` in continuous time). A disturbance
draws random numbers only from the `numpy.random.Generator` it is handed (the environment passes
`env.np_random`), so the same seed gives the same disturbance sequence.

The environment calls `reset(rng, dim)` at the start of every episode, then `sample(rng, t)` once per
control step (discrete time) or once per plant sub-step (continuous time; `w` is held over the sub-step).
`dim` is the number of components the disturbance acts on: the joint velocities (`target="velocity"`, a
torque-like disturbance, the default) or the whole state (`target="state"`).

A user disturbance only needs the `Disturbance` protocol: a `bound` attribute and the two methods. The
environments check every `w` it returns (`check_sample`): a wrong shape (a scalar, `(1,)`, `None`), a
non-finite entry or a norm above `bound` (beyond round-off) raises `ValueError` naming the disturbance and
what it returned; nothing is clipped silently. The built-in disturbances hold their bound by construction
(up to `bound = 1e300`: norms are computed without overflow).

A disturbance that wants to see the plant (`state_aware = True`) follows the protocol of
`etmpc_gym.disturbance_context`; `etmpc_gym.adversary.Adversarial` (`"adversarial"`) is the built-in worst
case of this kind.
"""

from __future__ import annotations

import importlib
import math
import numbers
from collections.abc import Iterator, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from etmpc_gym._validation import ArgumentTypeError

__all__ = [
    "DISTURBANCES",
    "BallUniform",
    "BoxCorners",
    "BoxUniform",
    "ClippedGaussian",
    "ConstantBias",
    "Disturbance",
    "Impulses",
    "NoDisturbance",
    "Sinusoidal",
    "check_sample",
    "make_disturbance",
    "safe_norm",
]


@runtime_checkable
class Disturbance(Protocol):
    """What the environments need of a disturbance."""

    @property
    def bound(self) -> float:
        """Supremum of `||w||` over every sample."""
        ...

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        """Start an episode: fix the dimension and draw any per-episode parameters from `rng`."""
        ...

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Return `w` at time `t` (seconds since reset), shape `(dim,)`, with `||w|| <= bound`."""
        ...


def check_sample(disturbance: Any, w: Any, dim: int, t: float) -> np.ndarray:
    """`w` as a float array, checked against what `disturbance.sample(rng, t)` promises.

    Args:
        disturbance: The disturbance that returned `w` (named in the message).
        w: What its `sample` returned.
        dim: The number of components it acts on.
        t: The time it was sampled at.

    Returns:
        `w` as a float array of shape `(dim,)`, of its own: a disturbance may write every sample into
        one buffer, and the environment hands `w` out in `info["disturbance"]`.

    Raises:
        ValueError: `w` is not a finite array of shape `(dim,)`, or its norm exceeds `disturbance.bound`.
    """
    where = f"disturbance {disturbance!r} returned {w!r:.120} from sample(rng, t={t:g})"
    try:
        array = np.array(w, dtype=float)
    except (TypeError, ValueError):
        array = None
    if array is None or array.shape != (dim,):
        shape = "no array" if array is None else f"shape {array.shape}"
        raise ValueError(f"{where}: {shape}, expected a finite array of shape ({dim},)")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{where}: non-finite entries, expected a finite array of shape ({dim},)")
    bound = float(disturbance.bound)
    norm = safe_norm(array)
    if norm > bound * (1 + 1e-9) + 1e-300:
        raise ValueError(f"{where}: ||w|| = {norm:.6g} exceeds its declared bound {bound:.6g}")
    return array


def _check_bound(bound: float, name: str = "disturbance bound") -> float:
    if isinstance(bound, bool | np.bool_) or not isinstance(bound, numbers.Real):
        raise ArgumentTypeError(
            f"{name} must be a real number >= 0 (not a bool), got {bound!r:.60} of type "
            f"{type(bound).__name__}"
        )
    value = float(bound)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be finite and >= 0, got {bound!r}")
    return value


def _ball(rng: np.random.Generator, dim: int, radius: float) -> np.ndarray:
    """A point uniformly distributed in the Euclidean ball of `radius` (direction, then radius)."""
    direction = rng.standard_normal(dim)
    norm = float(np.linalg.norm(direction))
    if norm == 0.0:
        return np.zeros(dim)
    return direction * (radius * rng.uniform() ** (1.0 / dim) / norm)


def safe_norm(w: np.ndarray) -> float:
    """`||w||` without overflow for huge finite entries (`np.linalg.norm` squares them: 1e300 -> inf)."""
    scale = float(np.max(np.abs(w))) if np.size(w) else 0.0
    if scale == 0.0 or not math.isfinite(scale):
        return scale
    return scale * float(np.linalg.norm(w / scale))


def _into_ball(w: np.ndarray, radius: float) -> np.ndarray:
    """Scale `w` onto the ball of `radius` if it lies outside (guards round-off too)."""
    norm = safe_norm(w)
    return w * (radius / norm) if norm > radius else w


class _Base:
    """Shared state of the built-in disturbances: the bound and the dimension."""

    def __init__(self, bound: float) -> None:
        self._bound = _check_bound(bound)
        self.dim = 0

    @property
    def bound(self) -> float:
        """Supremum of `||w||` over every sample."""
        return self._bound

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        """Start an episode with `dim` components."""
        if dim < 1:
            raise ValueError(f"disturbance dimension must be >= 1, got {dim}")
        self.dim = int(dim)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(bound={self._bound:g})"


class NoDisturbance(_Base):
    """`w = 0` (the nominal plant)."""

    def __init__(self) -> None:
        super().__init__(0.0)

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Return zeros."""
        return np.zeros(self.dim)


class BallUniform(_Base):
    """`w` uniformly distributed in the Euclidean ball of radius `bound`, independent per sample."""

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Draw a fresh point of the ball."""
        return _into_ball(_ball(rng, self.dim, self._bound), self._bound)


class BoxUniform(_Base):
    """`w` uniform in the cube `[-a, a]^dim` with `a = bound / sqrt(dim)`, so `||w|| <= bound`."""

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Draw a fresh point of the cube."""
        half = self._bound / math.sqrt(self.dim)
        return _into_ball(rng.uniform(-half, half, self.dim), self._bound)


class Sinusoidal(_Base):
    """`w_i(t) = a sin(2 pi f t + phi_i)` with `a = bound / sqrt(dim)` and phases drawn at reset.

    Args:
        bound: The bound on `||w||`.
        frequency: `f` in Hz (> 0).
    """

    def __init__(self, bound: float, frequency: float = 0.5) -> None:
        super().__init__(bound)
        if not (math.isfinite(frequency) and frequency > 0):
            raise ValueError(f"sinusoidal frequency must be finite and > 0 Hz, got {frequency!r}")
        self.frequency = float(frequency)
        self._phase = np.zeros(0)

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        """Draw one phase per component, uniform in `[0, 2 pi)`."""
        super().reset(rng, dim)
        self._phase = rng.uniform(0.0, 2 * math.pi, self.dim)

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Evaluate the sinusoids at `t` (deterministic given the phases)."""
        amplitude = self._bound / math.sqrt(self.dim)
        return _into_ball(amplitude * np.sin(2 * math.pi * self.frequency * t + self._phase), self._bound)


class ConstantBias(_Base):
    """A constant `w` of norm `bound` for the whole episode (a model error, e.g. a payload).

    Args:
        bound: The norm of the bias.
        direction: The bias direction (normalised; length `dim`). If `None`, a uniformly random unit
            vector is drawn at every reset.
    """

    def __init__(self, bound: float, direction: np.ndarray | list[float] | None = None) -> None:
        super().__init__(bound)
        self._direction = None if direction is None else np.asarray(direction, dtype=float)
        if self._direction is not None:
            norm = float(np.linalg.norm(self._direction))
            if not (np.all(np.isfinite(self._direction)) and norm > 0):
                raise ValueError(f"bias direction must be finite and non-zero, got {direction!r}")
            self._direction = self._direction / norm
        self._w = np.zeros(0)

    def reset(self, rng: np.random.Generator, dim: int) -> None:
        """Fix the bias for this episode."""
        super().reset(rng, dim)
        if self._direction is not None:
            if self._direction.shape != (self.dim,):
                raise ValueError(
                    f"bias direction has shape {self._direction.shape}, the disturbance acts on {self.dim}"
                )
            direction = self._direction
        else:
            direction = rng.standard_normal(self.dim)
            direction /= np.linalg.norm(direction)
        self._w = _into_ball(self._bound * direction, self._bound)

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Return the episode's bias."""
        return self._w.copy()


class Impulses(_Base):
    """Rare kicks: with probability `rate` per sample, `w` of norm `bound` in a random direction, else 0.

    Args:
        bound: The norm of a kick.
        rate: Probability of a kick at each sample, in `(0, 1]`.
    """

    def __init__(self, bound: float, rate: float = 0.05) -> None:
        super().__init__(bound)
        if not (0 < rate <= 1):
            raise ValueError(f"impulse rate must be in (0, 1], got {rate!r}")
        self.rate = float(rate)

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Draw whether a kick happens, then its direction."""
        if rng.uniform() >= self.rate:
            return np.zeros(self.dim)
        direction = rng.standard_normal(self.dim)
        return _into_ball(direction * (self._bound / safe_norm(direction)), self._bound)


class ClippedGaussian(_Base):
    """Gaussian `N(0, std^2 I)` projected radially onto the ball of radius `bound`.

    Args:
        bound: The clipping radius.
        std: Per-component standard deviation (> 0). Default `bound / (2 sqrt(dim))`, so that clipping is
            rare (about 5 % of the samples for `dim = 2`).
    """

    def __init__(self, bound: float, std: float | None = None) -> None:
        super().__init__(bound)
        if std is not None and not (math.isfinite(std) and std > 0):
            raise ValueError(f"gaussian std must be finite and > 0, got {std!r}")
        self.std = std

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Draw a Gaussian sample and clip its norm."""
        std = self.std if self.std is not None else self._bound / (2 * math.sqrt(self.dim))
        return _into_ball(rng.normal(0.0, std, self.dim), self._bound)


class BoxCorners(_Base):
    """`w` at a uniformly random corner of the cube `[-a, a]^dim`, `a = bound / sqrt(dim)`, each sample.

    Every sample has `||w|| = bound` exactly (up to round-off) and every component at its extreme: the
    vertices of the box that a box-shaped bound allows, the usual candidates of a worst case.
    """

    def sample(self, rng: np.random.Generator, t: float) -> np.ndarray:
        """Draw an independent random sign per component."""
        half = self._bound / math.sqrt(self.dim)
        signs = rng.integers(0, 2, self.dim) * 2.0 - 1.0
        return _into_ball(half * signs, self._bound)


class _Registry(Mapping[str, type]):
    """Disturbance classes by name; a `"module:Class"` entry is imported when first looked up.

    The adversary subclasses `etmpc_gym.disturbance_context.StateAwareDisturbance` (built on this module)
    and needs CasADi: it is named here by its entry point, as Gymnasium names environments, so this module
    neither imports it nor CasADi.
    """

    def __init__(self, entries: dict[str, type | str]) -> None:
        self._entries = entries

    def __getitem__(self, name: str) -> type:
        entry = self._entries[name]
        if isinstance(entry, str):
            module, attribute = entry.split(":")
            entry = self._entries[name] = getattr(importlib.import_module(module), attribute)
        return entry

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)


#: Names accepted by `make_disturbance` (and by the environments' `disturbance=` argument).
DISTURBANCES: Mapping[str, type] = _Registry(
    {
        "none": NoDisturbance,  # takes no bound
        "uniform": BallUniform,
        "ball": BallUniform,
        "box": BoxUniform,
        "sinusoidal": Sinusoidal,
        "bias": ConstantBias,
        "impulse": Impulses,
        "gaussian": ClippedGaussian,
        "corners": BoxCorners,
        "adversarial": "etmpc_gym.adversary:Adversarial",  # the worst case within the bound (CasADi)
    }
)


def make_disturbance(
    spec: str | Disturbance | None, bound: float | None = None, **kwargs: Any
) -> Disturbance:
    """Build a disturbance from a name, or check a user object.

    Args:
        spec: A name of `DISTURBANCES`, a `Disturbance` object (returned as is), or `None` (no disturbance).
        bound: The bound on `||w||` for a named disturbance (required unless `spec` is `"none"`).
        **kwargs: Extra arguments of the named class (e.g. `frequency=` for `"sinusoidal"`).

    Returns:
        The disturbance.

    Raises:
        ValueError: Unknown name, missing, negative or non-finite bound, or a bad extra argument.
        TypeError: An object that does not implement the `Disturbance` protocol.
    """
    if bound is not None:
        _check_bound(bound, "disturbance_bound")
    if spec is None or (isinstance(spec, str) and spec == "none"):
        if bound not in (None, 0, 0.0):
            raise ValueError(f"disturbance 'none' takes no bound, got disturbance_bound={bound!r}")
        return NoDisturbance()
    if isinstance(spec, str):
        if spec not in DISTURBANCES:
            raise ValueError(f"unknown disturbance {spec!r}; choose one of {', '.join(DISTURBANCES)}")
        if bound is None:
            raise ValueError(f"disturbance {spec!r} needs a bound: pass disturbance_bound=<float >= 0>")
        _check_bound(bound, "disturbance_bound")
        try:
            return DISTURBANCES[spec](bound, **kwargs)
        except TypeError as err:
            raise ValueError(f"bad arguments for disturbance {spec!r}: {err}") from err
    if isinstance(spec, type):
        raise ArgumentTypeError(
            f"disturbance must be a Disturbance object, got the class {spec.__name__} itself: pass an "
            f"instance, e.g. disturbance={spec.__name__}(...)"
        )
    if not isinstance(spec, Disturbance):
        raise ArgumentTypeError(
            f"disturbance must be a name ({', '.join(DISTURBANCES)}) or implement the Disturbance "
            f"protocol (bound, reset(rng, dim), sample(rng, t)); got {type(spec).__name__}"
        )
    if bound is not None:
        raise ValueError("disturbance_bound is only for named disturbances; a Disturbance object has its own")
    _check_bound(spec.bound, f"the bound of disturbance {type(spec).__name__}")
    return spec
