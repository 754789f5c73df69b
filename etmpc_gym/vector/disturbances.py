"""`BatchDisturbance`: the disturbances of `B` environments, drawn in one array operation per sample.

Every environment of a vector environment keeps its own copy of the configured disturbance (its
per-episode state: phases, bias), reset with the vector environment's generator. The samples of the
built-in disturbances of `etmpc_gym.disturbances` are drawn for the whole batch at once, from the same
generator and with the same formulas: for `B = 1` the draws come in the order a single environment makes
them (the direction's normals, then the radius's uniform, ...), so a vector environment of one reproduces
the single environment's disturbance sequence for the same seed. For `B > 1` each sample draws its numbers
for all the environments that need one, in environment order.

- `none`: zeros, no draw.
- `uniform`/`ball`, `box`, `gaussian`, `impulse`: one draw per sample for the batch.
- `bias`: the episode's constant (its `sample` after each reset), no draw.
- `sinusoidal`: deterministic given the phases drawn at reset; evaluated per environment through its own
  `sample` (no draw), as are
- user objects (the `Disturbance` protocol), whose every sample is checked (`check_sample`) as in the
  single environment.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etmpc_gym.disturbances import (
    BallUniform,
    BoxUniform,
    ClippedGaussian,
    ConstantBias,
    Impulses,
    NoDisturbance,
    check_sample,
)

__all__ = ["BatchDisturbance"]

_BATCHED = (NoDisturbance, BallUniform, BoxUniform, ClippedGaussian, Impulses, ConstantBias)


class BatchDisturbance:
    """The disturbances of a batch of environments.

    Args:
        disturbances: One disturbance per environment (each environment's own copy).
        dim: The number of components each acts on (`nv` for `target="velocity"`, `nx` for `"state"`).
        nx: The state dimension (a velocity disturbance `w_v` fills the last `nv` of `[0, w_v]`).
    """

    def __init__(self, disturbances: list[Any], dim: int, nx: int) -> None:
        self.disturbances = disturbances
        self.dim, self.nx = int(dim), int(nx)
        first = disturbances[0]
        kind = type(first)
        #: Whether the batch is drawn in one operation (every environment holds the same built-in class
        #: with the same parameters, as copies of one configured object are).
        self.batched = kind in _BATCHED and all(
            type(d) is kind and repr(d) == repr(first) and _params(d) == _params(first) for d in disturbances
        )
        self.nominal = self.batched and kind is NoDisturbance
        self._kind = kind
        self._bias = np.zeros((len(disturbances), self.dim))
        builtins = _builtin_classes()
        self._checked = [type(d) not in builtins for d in disturbances]

    def reset(self, rng: np.random.Generator, index: int) -> None:
        """Start an episode of environment `index` (its disturbance draws its episode's parameters)."""
        disturbance = self.disturbances[index]
        disturbance.reset(rng, self.dim)
        if self._kind is ConstantBias and self.batched:
            self._bias[index] = disturbance.sample(rng, 0.0)

    def sample(
        self, rng: np.random.Generator, times: np.ndarray, out: np.ndarray, rows: np.ndarray | None = None
    ) -> None:
        """Write the disturbances on the state of the environments `rows` at their times into `out`.

        Args:
            rng: The vector environment's generator.
            times: The environments' times since their resets, `(len(rows),)`.
            out: `(len(rows), nx)`: the full-state disturbances (`[0, w_v]` for a velocity disturbance).
            rows: The environments sampled, in order (`None`: all).
        """
        w = out[:, self.nx - self.dim :]
        if self.dim != self.nx:
            out[:, : self.nx - self.dim] = 0.0
        indices = range(len(self.disturbances)) if rows is None else rows.tolist()
        if not self.batched:
            for j, i in enumerate(indices):
                disturbance, t = self.disturbances[i], float(times[j])
                sample = disturbance.sample(rng, t)
                w[j] = check_sample(disturbance, sample, self.dim, t) if self._checked[i] else sample
            return
        kind, first, n, dim = self._kind, self.disturbances[0], len(out), self.dim
        bound = float(first.bound)
        if kind is NoDisturbance:
            w[:] = 0.0
        elif kind is ConstantBias:
            w[:] = self._bias if rows is None else self._bias[rows]
        elif kind is BallUniform:
            direction = rng.standard_normal((n, dim))
            radius = rng.uniform(size=n)
            norm = np.sqrt(np.einsum("ij,ij->i", direction, direction))
            scale = np.divide(bound * radius ** (1.0 / dim), norm, out=np.zeros(n), where=norm != 0.0)
            w[:] = _into_ball(direction * scale[:, None], bound)
        elif kind is BoxUniform:
            half = bound / math.sqrt(dim)
            w[:] = _into_ball(rng.uniform(-half, half, (n, dim)), bound)
        elif kind is ClippedGaussian:
            std = first.std if first.std is not None else bound / (2 * math.sqrt(dim))
            w[:] = _into_ball(rng.normal(0.0, std, (n, dim)), bound)
        else:  # Impulses
            kick = rng.uniform(size=n) < first.rate
            w[:] = 0.0
            count = int(kick.sum())
            if count:
                direction = rng.standard_normal((count, dim))
                w[kick] = _into_ball(direction * (bound / _safe_norms(direction))[:, None], bound)


def _builtin_classes() -> tuple[type, ...]:
    """The built-in classes (their samples are not checked: they hold their bound by construction)."""
    from etmpc_gym.disturbances import DISTURBANCES

    return tuple(DISTURBANCES.values())


def _params(disturbance: Any) -> tuple:
    """The public parameters that decide a built-in's samples (besides its bound)."""
    return tuple(getattr(disturbance, name, None) for name in ("bound", "std", "rate", "frequency"))


def _safe_norms(w: np.ndarray) -> np.ndarray:
    """Row norms without overflow (`etmpc_gym.disturbances.safe_norm` of every row)."""
    scale = np.max(np.abs(w), axis=1)
    safe = np.where((scale == 0.0) | ~np.isfinite(scale), 1.0, scale)
    norms = scale * np.sqrt(np.einsum("ij,ij->i", w / safe[:, None], w / safe[:, None]))
    return np.where((scale == 0.0) | ~np.isfinite(scale), scale, norms)


def _into_ball(w: np.ndarray, radius: float) -> np.ndarray:
    """Every row of `w` scaled onto the ball of `radius` if it lies outside (as the single sampler does)."""
    norms = _safe_norms(w)
    outside = norms > radius
    if outside.any():
        w = w.copy()
        w[outside] *= (radius / norms[outside])[:, None]
    return w
