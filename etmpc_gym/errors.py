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

__all__ = [
    "CacheWarning",
    "CompilerFallbackWarning",
    "DesignWarning",
    "EtmpcGymWarning",
    "GuaranteeWarning",
    "ModelMismatchWarning",
]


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
