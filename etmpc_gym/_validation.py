"""Argument checks shared by the package: one place for each rule, one wording for each message."""

from __future__ import annotations

import math
import numbers

import numpy as np

__all__ = ["finite_vector", "positive_seconds", "spd_matrix"]


def positive_seconds(value: object, name: str = "dt") -> float:
    """A duration in seconds: a real number (Python or numpy, e.g. `np.float32`), finite and > 0.

    Raises:
        ValueError: A bool (`True` is not 1 s), a non-number, a non-finite or non-positive value.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise ValueError(
            f"{name} must be a finite number > 0 seconds (int, float or a numpy float; not a bool), "
            f"got {value!r} of type {type(value).__name__}"
        )
    seconds = float(value)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"{name} must be a finite number > 0 seconds, got {value!r}")
    return seconds


def spd_matrix(value: np.ndarray | list, name: str, size: int | None = None) -> np.ndarray:
    """A symmetric positive definite weight, from a matrix or its diagonal.

    Args:
        value: A square matrix, or a vector taken as its diagonal.
        name: The argument's name, for the error message.
        size: The required dimension (`None`: any).

    Returns:
        A new float array, exactly symmetric.

    Raises:
        ValueError: Wrong shape, non-finite, not symmetric or not positive definite.
    """
    array = np.array(value, dtype=float)
    if array.ndim == 1:
        array = np.diag(array)
    if array.ndim != 2 or array.shape[0] != array.shape[1] or (size is not None and array.shape[0] != size):
        wanted = f"({size}, {size}) or a diagonal of length {size}" if size is not None else "square"
        raise ValueError(f"{name} must be {wanted}, got shape {array.shape}")
    if not np.all(np.isfinite(array)) or not np.allclose(array, array.T):
        raise ValueError(f"{name} must be finite and symmetric")
    if np.linalg.eigvalsh(array).min() <= 0:
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue > 0)")
    return (array + array.T) / 2


def finite_vector(value: np.ndarray | list, size: int, name: str) -> np.ndarray:
    """A finite float vector of length `size` (a new array).

    Raises:
        ValueError: Wrong length or a non-finite entry.
    """
    array = np.array(value, dtype=float).reshape(-1)
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array
