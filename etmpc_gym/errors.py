"""The warnings etmpc_gym issues, one class per kind, so that a caller can filter exactly what it expects.

Every class derives from `EtmpcGymWarning` (a `UserWarning`), never from `RuntimeWarning`: a filter of
NumPy's or CasADi's numerical warnings does not hide the project's own, and a filter of the project's
(say, `GuaranteeWarning` in a benchmark that runs a robust NMPC above its bound on purpose) hides nothing
else.

- `GuaranteeWarning`: a robust guarantee does not hold at the settings asked for (the disturbance bound
  exceeds the robust-feasibility bound, a tightening radius was capped, the terminal region is not
  robustly invariant under the local controller). The controller still runs; its certificate does not.
- `DesignWarning`: a sampled design check (the terminal region's decrease condition) was inconclusive.
- `ModelMismatchWarning`: a learned trigger runs on another robot than it was trained on.
- `CacheWarning`: a cache entry was damaged or unreadable; it is deleted and rebuilt.
- `CompilerFallbackWarning`: compiling a solver failed; the interpreted one is used (same results).
"""

from __future__ import annotations

import os
import sys
import warnings

import gymnasium

__all__ = [
    "CacheWarning",
    "CompilerFallbackWarning",
    "DesignWarning",
    "EtmpcGymWarning",
    "GuaranteeWarning",
    "ModelMismatchWarning",
    "breach",
    "warn",
]

_PACKAGE = os.path.dirname(os.path.abspath(__file__))
# Frames of these folders are not "the caller": etmpc_gym's own, and Gymnasium's `make` machinery.
_SKIPPED = (_PACKAGE + os.sep, os.path.dirname(os.path.abspath(gymnasium.__file__)) + os.sep)


def warn(message: str, category: type[Warning]) -> None:
    """`warnings.warn` attributed to the first frame outside etmpc_gym and Gymnasium: the user's line.

    A warning raised deep inside a design (the NMPC built by a trigger environment built by `gym.make`)
    then points at the `gym.make(...)` or `RobustNMPC(...)` call that asked for it, whatever the depth.
    """
    frame, level = sys._getframe(1), 2
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(_SKIPPED):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level)


def breach(gamma: float, bound: float) -> str:
    """How far a disturbance bound lies beyond a robust bound, in words that scale with the breach.

    The ratio `gamma / bound` is stated, so that a run at 1.2x the bound and one at 500x do not read
    alike: up to 2x "slightly above", up to 10x "above", beyond "far above"; a bound of 0 (or one many
    orders below, as the paper's Lipschitz tightening gives) covers no disturbance at all.
    """
    if not bound > 0 or gamma / bound > 1e6:
        return f"disturbance bound {gamma:g} (the robust-feasibility bound {bound:.3g} covers none at all)"
    ratio = gamma / bound
    words = "slightly above" if ratio <= 2 else "above" if ratio <= 10 else "far above"
    return f"disturbance bound {gamma:g} is {words} the robust-feasibility bound {bound:.3g} ({ratio:.3g}x)"


class EtmpcGymWarning(UserWarning):
    """Base class of every warning etmpc_gym issues."""


class GuaranteeWarning(EtmpcGymWarning):
    """A robust guarantee (recursive feasibility, constraint satisfaction, invariance) does not hold."""


class DesignWarning(EtmpcGymWarning):
    """A sampled check of a design (the terminal region's decrease condition) was inconclusive."""


class ModelMismatchWarning(EtmpcGymWarning):
    """A learned model runs on another robot than the one it was trained on."""


class CacheWarning(EtmpcGymWarning):
    """A cache entry was damaged or unreadable: it was deleted and is rebuilt."""


class CompilerFallbackWarning(EtmpcGymWarning):
    """Compiling failed: the interpreted solver is used (same results, slower)."""
